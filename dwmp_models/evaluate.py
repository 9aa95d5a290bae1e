"""World-model metrics on held-out windows, split by scene split (seen / unseen) and family.

Shared by ``dwmp pretrain`` (validation every N steps) and ``dwmp eval-wm``. Depth metrics are
per pixel, depth in units of the far clip, averaged over the *valid* truth pixels only (depth 0 is
a sensor dropout, :func:`valid_depth`; :func:`masked_depth_mse`):
- ``depth_mse``: posterior reconstruction over every evaluated window;
- ``depth_mse_max`` (``depth_mse_max_episode``): the worst episode's reconstruction MSE (over its
  evaluated windows), and which episode that is (its ``episode_index``);
- ``openloop_mse@k``: depth ``k`` steps after the context, imagined open-loop (no observation
  after the context), beside ``copy_last_mse@k``, the error of repeating the last context frame;
- ``prop_pred_mse@k``: proprioception predicted ``k`` steps ahead (normalised units).
Proprioception k-step errors, normalised units, over every anchor t of the window with t and t+k
valid (the same anchors and mask for all of them):
- ``koopman_mse@k`` (dwmp): psi(K^k phi(o_t)) against o_{t+k} (with control: fed a_t .. a_{t+k-1});
- ``copy_last_prop_mse@k``: o_{t+k} = o_t;
- ``dmd_mse@k`` / ``dmdc_mse@k``: the linear least-squares models o_{t+1} = A o_t + c and
  o_{t+1} = A o_t + B a_t + c (logged actions) fitted on training episodes, iterated k times
  (:mod:`dwmp_models.prop_baselines`).
Windows are chosen deterministically (evenly spaced anchors), so numbers are comparable run to run.
"""

from __future__ import annotations

import numpy as np
import torch

from dwmp_data.errors import DatasetError
from dwmp_data.sampler import FrameStore, WindowFilter, WindowSampler
from dwmp_models.batch import WINDOW_KEYS, Batch, Normalizer
from dwmp_models.config import EvalConfig
from dwmp_models.layers import depth_error_sums
from dwmp_models.prop_baselines import LinearDynamics, copy_last_error, fit_baselines, training_episodes

HORIZONS = (1, 2, 4, 8, 16)


def fixed_windows(store: FrameStore, cfg: EvalConfig, filt: WindowFilter) -> WindowSampler | None:
    try:
        s = WindowSampler(
            store, seq_len=cfg.seq_len, keys=WINDOW_KEYS, filter=filt, part=cfg.part, val_fraction=cfg.val_fraction, pad=False
        )
    except ValueError:  # DatasetError: no such windows
        return None
    return s


def groups(store: FrameStore, cfg: EvalConfig) -> dict[str, WindowFilter]:
    """``all`` plus one group per split present (and per family when asked)."""
    out = {"all": WindowFilter()}
    for split in sorted({r.get("split") for r in store.episodes if r.get("split")}):
        out[split] = WindowFilter(splits=(split,))
        if cfg.by_family:
            for fam in sorted({r.get("family") for r in store.episodes if r.get("split") == split}):
                out[f"{split}/{fam}"] = WindowFilter(families=(fam,), splits=(split,))
    return out


def masked_depth_mse(pred: torch.Tensor, truth: torch.Tensor, dim=None) -> torch.Tensor:
    """Per-pixel MSE over the valid pixels of ``truth`` only (over ``dim``, every dim if None);
    0 where there is no valid pixel."""
    dim = tuple(range(truth.dim())) if dim is None else dim
    sse, n = depth_error_sums(pred, truth, dim)
    return sse / n.clamp_min(1.0)


class _Ratio:
    """Running sums of squared error and valid-pixel counts, per key."""

    def __init__(self):
        self.sse: dict[str, float] = {}
        self.n: dict[str, float] = {}

    def add(self, key: str, sse, n) -> None:
        self.sse[key] = self.sse.get(key, 0.0) + float(sse)
        self.n[key] = self.n.get(key, 0.0) + float(n)

    def mean(self, key: str) -> float:
        return self.sse[key] / self.n[key] if self.n[key] > 0 else float("nan")


def _episode_of(store: FrameStore):
    """Global frame index -> ``episode_index`` of the episode holding it."""
    rows = sorted(store.episodes, key=lambda r: r["from"])
    starts = np.array([r["from"] for r in rows])
    ids = np.array([r["episode_index"] for r in rows])
    return lambda idx: ids[np.searchsorted(starts, idx, side="right") - 1]


@torch.no_grad()
def evaluate_sampler(
    model,
    sampler: WindowSampler,
    norm: Normalizer,
    cfg: EvalConfig,
    device="cpu",
    baselines: dict[str, LinearDynamics] | None = None,
) -> dict:
    """Metrics over ``cfg.windows`` evenly spaced windows of ``sampler``; ``baselines`` (name ->
    fitted linear dynamics) add ``<name>_mse@k``."""
    n = min(cfg.windows, len(sampler))
    ids = np.unique(np.linspace(0, len(sampler) - 1, n).round().astype(int))
    episode_of = _episode_of(sampler.store)
    sums: dict[str, float] = {}
    depth, per_episode = _Ratio(), _Ratio()
    count = 0
    c, K = cfg.context, cfg.horizon
    hs = tuple(k for k in HORIZONS if k <= K)
    was_training = model.training
    model.eval()
    for i in range(0, len(ids), cfg.batch):
        w = sampler.windows(ids[i : i + cfg.batch])
        b = Batch.from_windows(w, norm, device)
        B = b.shape[0]
        step = b.mask[:, :, None, None]
        rec = model.reconstruct(b)
        sse, npx = depth_error_sums(rec["depth"], b.depth, (1, 2, 3), step)
        depth.add("depth_mse", sse.sum(), npx.sum())
        for ep, e_sse, e_n in zip(episode_of(w["index"][:, 0]), sse.tolist(), npx.tolist()):
            per_episode.add(str(int(ep)), e_sse, e_n)
        acc = {}
        if rec.get("prop") is not None:
            acc["prop_rec_mse"] = float((rec["prop"] - b.prop).square().mean())
        truth, tstep = b.depth[:, c : c + K], step[:, c : c + K]
        copy = depth_error_sums(b.depth[:, c - 1 : c].expand_as(truth), truth, (0, 2, 3), tstep)
        im = model.imagine(b, c, K) if model.can_imagine else None
        ol = depth_error_sums(im["depth"], truth, (0, 2, 3), tstep) if im is not None else None
        for k in hs:
            depth.add(f"copy_last_mse@{k}", copy[0][k - 1], copy[1][k - 1])
            if ol is not None:
                depth.add(f"openloop_mse@{k}", ol[0][k - 1], ol[1][k - 1])
        if im is not None:
            pp = (im["prop"] - b.prop[:, c : c + K]).square().mean((0, 2))
            for k in hs:
                acc[f"prop_pred_mse@{k}"] = float(pp[k - 1])
        for k, v in model.prop_prediction_error(b.prop, b.mask, hs, action=b.action).items():
            acc[f"koopman_mse@{k}"] = v
        for k, v in copy_last_error(b.prop, b.mask, hs).items():
            acc[f"copy_last_prop_mse@{k}"] = v
        for name, lin in (baselines or {}).items():
            for k, v in lin.predict_error(b.prop, b.action, b.mask, hs).items():
                acc[f"{name}_mse@{k}"] = v
        for key, v in acc.items():
            sums[key] = sums.get(key, 0.0) + v * B
        count += B
    model.train(was_training)
    out = {k: depth.mean(k) for k in depth.sse}
    scored = {ep: per_episode.mean(ep) for ep, n in per_episode.n.items() if n > 0}
    if scored:
        worst = max(scored, key=scored.__getitem__)
        out["depth_mse_max"], out["depth_mse_max_episode"] = scored[worst], int(worst)
    out.update({k: v / count for k, v in sums.items()})
    out["windows"] = count
    return out


def default_baselines(store: FrameStore, norm: Normalizer, cfg: EvalConfig) -> dict[str, LinearDynamics]:
    """DMD / DMDc fitted on the train part of ``store`` (``cfg.val_fraction``); {} if it has none."""
    try:
        return fit_baselines(store, training_episodes(store, cfg.val_fraction), norm)
    except DatasetError:
        return {}


def evaluate(
    model,
    store: FrameStore,
    norm: Normalizer,
    cfg: EvalConfig,
    device="cpu",
    baselines: dict[str, LinearDynamics] | None = None,
) -> dict[str, dict]:
    """Metrics per group; groups without windows of ``context + horizon`` steps are left out.

    ``baselines``: fitted DMD / DMDc (``prop_baselines.fit_baselines``) scored beside the model;
    None fits them once here on the train part of ``store`` (``{}`` scores none)."""
    if baselines is None:
        baselines = default_baselines(store, norm, cfg)
    out = {}
    for name, filt in groups(store, cfg).items():
        s = fixed_windows(store, cfg, filt)
        if s is not None:
            out[name] = evaluate_sampler(model, s, norm, cfg, device, baselines)
    return out


#: Offsets into a window at which :func:`streaming_drift` compares windowed with streamed features.
DRIFT_OFFSETS = (0, 1, 2, 4, 8, 16, 24, 31)


@torch.no_grad()
def streaming_drift(model, episode: Batch, window: int = 32, stride: int = 50) -> dict[int, np.ndarray]:
    """How far windowed features are from streamed ones, per offset j into the window.

    Training and the student's offline batches encode windows from :meth:`initial_state`; a
    deployed policy streams the whole episode. For windows starting every ``stride`` steps of the
    one-episode ``episode`` (1, L, ...), returns offset j -> the relative L2 error
    ||x_window[j] - x_stream[a + j]|| / ||x_stream[a + j]|| of every window (j < ``window``). A
    window starting at the episode's first step is the stream itself (error 0)."""
    assert episode.shape[0] == 1, f"one episode at a time, got a batch of {episode.shape[0]}"
    was_training = model.training
    model.eval()
    stream = model.window_features(episode)[0]
    L = stream.shape[0]
    out: dict[int, list[float]] = {j: [] for j in DRIFT_OFFSETS if j < window}
    for a in range(0, max(L - window, 0) + 1, stride):
        win = model.window_features(episode.slice(a, a + window))[0]
        ref = stream[a : a + window]
        rel = (win - ref).norm(dim=-1) / ref.norm(dim=-1).clamp_min(1e-8)
        for j in out:
            out[j].append(float(rel[j]))
    model.train(was_training)
    return {j: np.asarray(v) for j, v in out.items()}
