"""Tiny synthetic model inputs, deterministic from a seed, for unit tests that need no simulator,
assets or dataset. Slot sizes come from ``dwmp_data.spec`` so a wire-format change is felt here
too, not hidden behind literals."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from dwmp_data.features import DEPTH_KEY
from dwmp_data.spec import ACTION, DEFAULT_JOINT_POS, DEPTH_FAR, DEPTH_SHAPE, PRIVILEGED, STATE, TARGET


def _state(rng: np.random.Generator, n: int) -> np.ndarray:
    """Plausible proprioception: joints near the standing pose, a unit gravity vector."""
    x = rng.normal(0.0, 0.3, (n, STATE.size)).astype(np.float32)
    sl = STATE.slices
    if "joint_pos" in sl:
        x[:, sl["joint_pos"]] += DEFAULT_JOINT_POS.astype(np.float32)
    if "gravity_b" in sl:
        g = x[:, sl["gravity_b"]] * 0.1 + np.array([0.0, 0.0, -1.0], np.float32)
        x[:, sl["gravity_b"]] = g / np.linalg.norm(g, axis=-1, keepdims=True)
    return x


def _depth_mm(rng: np.random.Generator, n: int, depth_shape: tuple[int, int]) -> np.ndarray:
    """uint16 millimetres within the far clip, with ~5% invalid (0) pixels as the camera gives."""
    d = rng.uniform(300.0, 1000.0 * DEPTH_FAR, (n, *depth_shape))
    d[rng.random(d.shape) < 0.05] = 0.0
    return np.rint(d).astype(np.uint16)


def make_windows(
    B: int = 2, T: int = 6, depth_shape: tuple[int, int] = (16, 16), seed: int = 0, pad: int | Sequence[int] = 0
) -> dict[str, np.ndarray]:
    """What ``WindowSampler.windows`` returns: (B, T, ...) arrays, float32 vectors, uint16 depth.

    ``pad``: trailing padded steps per window (an int for all, or one per window); as in the
    sampler, padded steps repeat the window's last real frame and are flagged in ``is_pad``.
    """
    rng = np.random.default_rng(seed)
    pads = np.broadcast_to(np.asarray(pad, int), (B,))
    if (pads < 0).any() or (pads >= T).any():
        raise ValueError(f"pad {pad} must leave at least one real step of {T}")
    n = B * T
    w = {
        "observation.state": _state(rng, n).reshape(B, T, STATE.size),
        "observation.target": rng.normal(0.0, 1.0, (B, T, TARGET.size)).astype(np.float32),
        DEPTH_KEY: _depth_mm(rng, n, depth_shape).reshape(B, T, *depth_shape),
        "action": (rng.normal(0.0, 0.3, (B, T, ACTION.size)) + DEFAULT_JOINT_POS).astype(np.float32),
        "next.reward": rng.normal(0.0, 1.0, (B, T)).astype(np.float32),
    }
    steps = np.arange(T)
    last_real = T - 1 - pads
    src = np.minimum(steps[None, :], last_real[:, None])  # padded steps repeat the last real frame
    rows = np.arange(B)[:, None]
    w = {k: v[rows, src] for k, v in w.items()}
    w["is_pad"] = steps[None, :] > last_real[:, None]
    w["index"] = (rows * T + src).astype(np.int64)
    return w


def make_normalizer(seed: int | None = None):
    """The identity normaliser (mean 0, std 1) so expected values stay easy to compute by hand;
    with a seed, random statistics instead."""
    from dwmp_models.batch import ACTION_DIM, PROP_DIM, Normalizer

    if seed is None:
        z = lambda d: np.zeros(d, np.float32)
        o = lambda d: np.ones(d, np.float32)
        return Normalizer(z(PROP_DIM), o(PROP_DIM), z(ACTION_DIM), o(ACTION_DIM))
    rng = np.random.default_rng(seed)
    stats = lambda d: (rng.normal(0, 1, d).astype(np.float32), rng.uniform(0.5, 2.0, d).astype(np.float32))
    (pm, ps), (am, as_) = stats(PROP_DIM), stats(ACTION_DIM)
    return Normalizer(pm, ps, am, as_)


def make_batch(
    B: int = 2, T: int = 6, depth_shape: tuple[int, int] = (16, 16), seed: int = 0, pad: int | Sequence[int] = 0, norm=None
):
    """``Batch.from_windows`` of ``make_windows`` (identity normaliser unless one is given)."""
    from dwmp_models.batch import Batch

    return Batch.from_windows(make_windows(B, T, depth_shape, seed, pad), norm if norm is not None else make_normalizer())


def make_episode(
    T: int = 8,
    seed: int = 0,
    depth_shape: tuple[int, int] = DEPTH_SHAPE,
    family: str = "ceil",
    split: str = "seen",
    outcome: str = "success",
    phase: str = "teacher",
):
    """A consistent ``EpisodeData``: a real scene record whose primitives and target are in the
    privileged rows, ``done`` on the last frame, ``success`` there iff the outcome says so."""
    from dwmp_data.episodes import EpisodeData, EpisodeMeta
    from dwmp_data.sim.scenes import make_scene

    scene = make_scene(family, split, seed)
    w = make_windows(1, T, depth_shape, seed)
    rng = np.random.default_rng([seed, 1])
    base = np.array([0.0, 0.0, 0.78]) + rng.normal(0, 0.01, (T, 3)) + np.linspace(0, 1, T)[:, None] * [1, 0, 0]
    priv = np.zeros((T, PRIVILEGED.size), np.float32)
    sl = PRIVILEGED.slices
    priv[:, sl["base_pos_w"]] = base
    priv[:, sl["base_quat_w"]] = [1.0, 0.0, 0.0, 0.0]
    priv[:, sl["target_w"]] = scene.target
    table = scene.primitive_table()
    for i, row in enumerate(table):
        priv[:, sl[f"obstacle{i}"]] = row
    reward = w["next.reward"][0]
    done = np.zeros(T, bool)
    done[-1] = True
    success = done & (outcome == "success")
    meta = EpisodeMeta(
        plan_index=seed,
        family=family,
        split=split,
        seed=seed,
        difficulty=0.0,
        scene=scene.to_json(),
        outcome=outcome,
        length=T,
        policy_id="test/synthetic",
        phase=phase,
        exploration=-1,
        contact_steps=0,
        episode_return=float(reward.sum()),
    )
    return EpisodeData(
        state=w["observation.state"][0],
        target=w["observation.target"][0],
        depth_mm=w[DEPTH_KEY][0],
        action=w["action"][0],
        reward=reward,
        done=done,
        success=success,
        privileged=priv,
        meta=meta,
    )
