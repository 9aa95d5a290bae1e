"""World-model metrics on held-out windows, split by scene split (seen / unseen) and family.

Shared by ``dwmp pretrain`` (validation every N steps) and ``dwmp eval-wm``:
- ``depth_mse``: posterior reconstruction, per pixel, depth in units of the far clip;
- ``openloop_mse@k``: depth ``k`` steps after the context, imagined open-loop (no observation
  after the context), beside ``copy_last_mse@k``, the error of repeating the last context frame;
- ``prop_pred_mse@k``: proprioception predicted ``k`` steps ahead (normalised units);
- ``koopman_mse@k`` (dwmp): psi(K^k phi(o_t)) against o_{t+k} over every anchor t of the window.
Windows are chosen deterministically (evenly spaced anchors), so numbers are comparable run to run.
"""

from __future__ import annotations

import numpy as np
import torch

from dwmp_data.sampler import FrameStore, WindowFilter, WindowSampler
from dwmp_models.batch import WINDOW_KEYS, Batch, Normalizer
from dwmp_models.config import EvalConfig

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


def _masked_frame_mse(pred: torch.Tensor, truth: torch.Tensor) -> torch.Tensor:
    """(B, K, H, W) -> (K,) per-pixel MSE at each step."""
    return (pred - truth).square().mean((0, 2, 3))


@torch.no_grad()
def evaluate_sampler(model, sampler: WindowSampler, norm: Normalizer, cfg: EvalConfig, device="cpu") -> dict:
    n = min(cfg.windows, len(sampler))
    ids = np.unique(np.linspace(0, len(sampler) - 1, n).round().astype(int))
    sums: dict[str, float] = {}
    count = 0
    c, K = cfg.context, cfg.horizon
    hs = [k for k in HORIZONS if k <= K]
    was_training = model.training
    model.eval()
    for i in range(0, len(ids), cfg.batch):
        b = Batch.from_windows(sampler.windows(ids[i : i + cfg.batch]), norm, device)
        B = b.shape[0]
        rec = model.reconstruct(b)
        acc = {"depth_mse": float((rec["depth"] - b.depth).square().mean())}
        if rec.get("prop") is not None:
            acc["prop_rec_mse"] = float((rec["prop"] - b.prop).square().mean())
        truth = b.depth[:, c : c + K]
        copy = _masked_frame_mse(b.depth[:, c - 1 : c].expand_as(truth), truth)
        for k in hs:
            acc[f"copy_last_mse@{k}"] = float(copy[k - 1])
        if model.can_imagine:
            im = model.imagine(b, c, K)
            ol = _masked_frame_mse(im["depth"], truth)
            pp = (im["prop"] - b.prop[:, c : c + K]).square().mean((0, 2))
            for k in hs:
                acc[f"openloop_mse@{k}"] = float(ol[k - 1])
                acc[f"prop_pred_mse@{k}"] = float(pp[k - 1])
        for k, v in model.prop_prediction_error(b.prop, b.mask, tuple(hs)).items():
            acc[f"koopman_mse@{k}"] = v
        for key, v in acc.items():
            sums[key] = sums.get(key, 0.0) + v * B
        count += B
    model.train(was_training)
    out = {k: v / count for k, v in sums.items()}
    out["windows"] = count
    return out


def evaluate(model, store: FrameStore, norm: Normalizer, cfg: EvalConfig, device="cpu") -> dict[str, dict]:
    """Metrics per group; groups without windows of ``context + horizon`` steps are left out."""
    out = {}
    for name, filt in groups(store, cfg).items():
        s = fixed_windows(store, cfg, filt)
        if s is not None:
            out[name] = evaluate_sampler(model, s, norm, cfg, device)
    return out
