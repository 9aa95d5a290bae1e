"""Sampler windows -> model tensors, and the dataset normalisation every checkpoint carries.

The models see proprioception ``o^prop = [observation.state, observation.target]`` (the paper's
joint positions and velocities, gravity, base velocities and target, plus the controller's
internal signals), z-scored with dataset statistics; depth as metres / far clip in [0, 1]
(0 = invalid pixel, as stored); actions z-scored the same way (the Dreamer baseline's input).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from dwmp_data.errors import DatasetError
from dwmp_data.features import ACTION_KEY, DEPTH_KEY, MODEL_KEYS, REWARD_KEY, STATE_KEY, TARGET_KEY
from dwmp_data.sampler import FrameStore
from dwmp_data.spec import ACTION, DEPTH_FAR, STATE, TARGET

PROP_NAMES: tuple[str, ...] = (*STATE.names, *TARGET.names)
PROP_DIM = len(PROP_NAMES)
ACTION_DIM = ACTION.size
WINDOW_KEYS = MODEL_KEYS  # what the sampler reads for the models
#: Normalised inputs are clipped here: a slot constant in the training data (std floored) must
#: not explode when it moves at test time.
NORM_CLIP = 10.0
MIN_STD = 1e-2


@dataclass(frozen=True)
class Normalizer:
    """Per-slot mean/std of proprioception and action over the training episodes."""

    prop_mean: np.ndarray
    prop_std: np.ndarray
    action_mean: np.ndarray
    action_std: np.ndarray

    @classmethod
    def fit(cls, store: FrameStore, episodes: list[dict], chunk: int = 65536) -> Normalizer:
        """Streaming moments over the given episodes (memory-mapped; any dataset size)."""
        acc = {k: [np.zeros(d), np.zeros(d), 0] for k, d in (("prop", PROP_DIM), ("action", ACTION_DIM))}
        for row in episodes:
            for s in range(row["from"], row["to"], chunk):
                e = min(s + chunk, row["to"])
                prop = np.concatenate([store.arrays[STATE_KEY][s:e], store.arrays[TARGET_KEY][s:e]], 1)
                for k, x in (("prop", prop), ("action", store.arrays[ACTION_KEY][s:e])):
                    x = x.astype(np.float64)
                    acc[k][0] += x.sum(0)
                    acc[k][1] += np.square(x).sum(0)
                    acc[k][2] += len(x)
        out = {}
        for k, (s1, s2, n) in acc.items():
            if n == 0:
                raise DatasetError("no frames to compute normalisation statistics from")
            mean = s1 / n
            std = np.sqrt(np.maximum(s2 / n - mean**2, 0.0))
            out[f"{k}_mean"] = mean.astype(np.float32)
            out[f"{k}_std"] = np.maximum(std, MIN_STD).astype(np.float32)
        return cls(**out)

    def to_dict(self) -> dict:
        return {k: getattr(self, k).tolist() for k in ("prop_mean", "prop_std", "action_mean", "action_std")}

    @classmethod
    def from_dict(cls, d: dict) -> Normalizer:
        norm = cls(**{k: np.asarray(v, np.float32) for k, v in d.items()})
        if norm.prop_mean.shape != (PROP_DIM,) or norm.action_mean.shape != (ACTION_DIM,):
            from dwmp_models.checkpoint import CheckpointError  # here: checkpoint imports this module

            raise CheckpointError(
                f"normaliser sizes {norm.prop_mean.shape}/{norm.action_mean.shape} do not match the "
                f"wire format ({PROP_DIM} proprio, {ACTION_DIM} action slots)"
            )
        return norm

    def prop(self, state: np.ndarray, target: np.ndarray) -> np.ndarray:
        x = np.concatenate([state, target], -1)
        return np.clip((x - self.prop_mean) / self.prop_std, -NORM_CLIP, NORM_CLIP).astype(np.float32)

    def prop_to_raw(self, x: np.ndarray) -> np.ndarray:
        return np.asarray(x) * self.prop_std + self.prop_mean

    def action(self, a: np.ndarray) -> np.ndarray:
        return np.clip((a - self.action_mean) / self.action_std, -NORM_CLIP, NORM_CLIP).astype(np.float32)


def depth_unit(depth_mm: np.ndarray) -> np.ndarray:
    """uint16 mm -> float in [0, 1] of the far clip (the decoder's output range)."""
    return np.clip(depth_mm.astype(np.float32) / np.float32(1000.0 * DEPTH_FAR), 0.0, 1.0)


@dataclass
class Batch:
    """Model-ready windows: ``prop`` (B, T, P), ``depth`` (B, T, H, W), ``action`` (B, T, A),
    ``reward`` (B, T), ``mask`` (B, T) = 1 on real (not padded) steps."""

    prop: torch.Tensor
    depth: torch.Tensor
    action: torch.Tensor
    reward: torch.Tensor
    mask: torch.Tensor

    @classmethod
    def from_windows(cls, w: dict[str, np.ndarray], norm: Normalizer, device: str | torch.device = "cpu") -> Batch:
        state, target = w[STATE_KEY], w[TARGET_KEY]
        assert state.ndim == 3 and state.shape[-1] == STATE.size, f"state {state.shape}"
        assert target.shape[:2] == state.shape[:2] and target.shape[-1] == TARGET.size, f"target {target.shape}"
        assert w[DEPTH_KEY].shape[:2] == state.shape[:2], f"depth {w[DEPTH_KEY].shape}"
        is_pad = w.get("is_pad", np.zeros(state.shape[:2], bool))
        t = lambda x: torch.from_numpy(np.ascontiguousarray(x)).to(device)
        return cls(
            prop=t(norm.prop(state, target)),
            depth=t(depth_unit(w[DEPTH_KEY])),
            action=t(norm.action(w[ACTION_KEY])),
            reward=t(np.asarray(w[REWARD_KEY], np.float32).reshape(state.shape[:2])),
            mask=t((~is_pad).astype(np.float32)),
        )

    @property
    def shape(self) -> tuple[int, int]:
        return tuple(self.prop.shape[:2])

    def slice(self, start: int, stop: int) -> Batch:
        return Batch(*(getattr(self, f)[:, start:stop] for f in ("prop", "depth", "action", "reward", "mask")))
