"""World-model checkpoints: written atomically, self-describing, and refused when they don't fit.

A checkpoint carries the model config, the training config, the normalisation statistics, the
wire-format signature, the dataset identity, the optimiser and every RNG state (so ``--resume``
continues to the same result as an uninterrupted run). It is written to a temporary file in the
same directory, fsynced and renamed over ``last.pt``: a run killed mid-save keeps the previous one.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

import torch

from dwmp_data.errors import DwmpError
from dwmp_data.lerobot_io import read_info
from dwmp_data.spec import wire_signature
from dwmp_models.batch import Normalizer
from dwmp_models.config import WorldModelConfig
from dwmp_models.factory import build_world_model

FORMAT = "dwmp-world-model-v1"
LAST = "last.pt"


class CheckpointError(DwmpError, ValueError):
    """A checkpoint is missing, damaged, or does not fit the data / code it is used with."""


def dataset_identity(path: Path, episodes: list[dict]) -> str:
    """Stable across copies and moves: the dataset's schema, size and episode table."""
    info = read_info(path)
    keep = {k: info.get(k) for k in ("total_frames", "total_episodes", "fps", "features")}
    text = json.dumps([keep, episodes], sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def checkpoint_file(path: Path | str) -> Path:
    path = Path(path)
    return path / LAST if path.is_dir() else path


def save_checkpoint(path: Path, payload: dict) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with open(tmp, "wb") as f:
            torch.save(payload, f)
            f.flush()
            os.fsync(f.fileno())
        tmp.replace(path)
    except BaseException as e:
        tmp.unlink(missing_ok=True)  # a full disk must not stay full of a half checkpoint; the old one is intact
        if isinstance(e, OSError):
            raise CheckpointError(f"cannot write {path} ({e.strerror or e}); the previous checkpoint is kept") from None
        raise


def read_checkpoint(path: Path | str, fmt: str, what: str, hint: str) -> dict:
    """The payload of a checkpoint file of format ``fmt``; CheckpointError (``what`` it should be,
    ``hint`` how to make one) when it is missing, damaged or of another kind."""
    f = checkpoint_file(path)
    if not f.exists():
        raise CheckpointError(f"no checkpoint at {f} ({hint})")
    if f.is_file() and f.stat().st_size == 0:
        raise CheckpointError(f"{f} is empty, not a checkpoint (a save that never finished?)")
    try:
        ck = torch.load(f, map_location="cpu", weights_only=True)
    except IsADirectoryError:
        raise CheckpointError(f"{f} is a directory, not a checkpoint file") from None
    except Exception as e:  # whatever torch.load trips over in a truncated or foreign file
        first = (str(e).strip().splitlines() or [""])[0][:200]
        raise CheckpointError(f"{f} is damaged or not a checkpoint ({type(e).__name__}{': ' + first if first else ''})") from None
    if not isinstance(ck, dict) or ck.get("format") != fmt:
        found = ck.get("format") if isinstance(ck, dict) else type(ck).__name__
        raise CheckpointError(f"{f} is not a {what} (format {found!r}, expected {fmt!r})")
    return ck


def check_model_recipe(model_config: dict, f: Path | str) -> None:
    """CheckpointError for a model whose architecture changed since the checkpoint was written, so that
    its weights cannot mean what they meant: the Dreamer baseline before its DreamerV3 recipe (Gaussian
    latents, no symlog, reward one step early) has no ``dreamer_classes`` in its config."""
    if model_config.get("kind") == "dreamer" and "dreamer_classes" not in model_config:
        raise CheckpointError(
            f"{f} holds the Dreamer baseline of an older dwmp (Gaussian latents, no symlog, reward predicted one step "
            "early); today's baseline is DreamerV3-style (categorical latents), so its weights do not fit: retrain it "
            "with `dwmp pretrain --model dreamer`"
        )


def load_checkpoint(path: Path | str) -> dict:
    f = checkpoint_file(path)
    ck = read_checkpoint(f, FORMAT, "dwmp world-model checkpoint", f"train one with `dwmp pretrain --out {Path(path)}`")
    check_model_recipe(ck.get("model_config", {}), f)
    cfg = WorldModelConfig.from_dict(ck["model_config"])
    if ck.get("wire") != wire_signature(cfg.depth_shape):
        raise CheckpointError(
            f"{f} was trained on another observation wire format "
            f"({ck.get('wire')} vs this dwmp's {wire_signature(cfg.depth_shape)}); retrain it"
        )
    return ck


def load_world_model(path: Path | str, device: str = "cpu"):
    """(model in eval mode, normaliser, checkpoint dict)."""
    ck = load_checkpoint(path)
    model = build_world_model(WorldModelConfig.from_dict(ck["model_config"]))
    try:
        model.load_state_dict(ck["model"])
    except RuntimeError as e:
        raise CheckpointError(
            f"{checkpoint_file(path)}: weights do not match its config ({str(e).splitlines()[0][:200]})"
        ) from None
    return model.to(device).eval(), Normalizer.from_dict(ck["normalizer"]), ck
