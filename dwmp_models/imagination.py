"""Open-loop imagination over one whole episode: what ``dwmp inspect episode`` shows of a model.

Computed batched over the episode (one posterior pass over all T steps, one prior rollout from
every start at once; no per-frame Python):

- reconstruction: the posterior decoded at every step t (it has observed frames 0..t);
- open-loop: the posterior over frames [0, context), then the prior alone for ``horizon`` steps
  (frames context .. context + horizon - 1), exactly ``model.imagine``: the Koopman latent is
  advanced by K (dwmp) or the logged actions are fed (dreamer); no observation enters;
- rolling: at every step t >= context + horizon - 1, the prediction made ``horizon`` steps earlier:
  the posterior up to s = t - horizon, then ``horizon`` prior steps. At its first frame it equals
  the last open-loop frame (both observed frames [0, context));
- error vs horizon k = 1..horizon, from up to ``error_starts`` evenly spaced starts s of the
  rolling mode: depth MSE per pixel (units of the far clip, as ``openloop_mse@k`` of
  :mod:`dwmp_models.evaluate`) beside copying the last observed frame, and proprioception MSE
  (normalised units, as ``prop_pred_mse@k``).

Depth comes back in [0, 1] of the far clip, proprioception normalised (``Normalizer.prop_to_raw``
gives the wire format's units).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from dwmp_data.episodes import EpisodeData
from dwmp_data.errors import UsageError
from dwmp_data.features import FEATURES
from dwmp_models.batch import Batch, Normalizer


@dataclass
class EpisodeImagination:
    context: int
    horizon: int
    recon_depth: np.ndarray  # (T, H, W)
    recon_prop: np.ndarray | None  # (T, P); None for a model without a proprioception decoder
    can_imagine: bool
    openloop_frames: np.ndarray | None = None  # (horizon,) context .. context + horizon - 1
    openloop_depth: np.ndarray | None = None  # (horizon, H, W)
    openloop_prop: np.ndarray | None = None  # (horizon, P)
    rolling_frames: np.ndarray | None = None  # (S,) context + horizon - 1 .. T - 1
    rolling_depth: np.ndarray | None = None  # (S, H, W): predicted `horizon` steps earlier
    rolling_prop: np.ndarray | None = None  # (S, P)
    error_starts: np.ndarray | None = None  # (n,) start frames s of the error-vs-horizon curves
    depth_mse_k: np.ndarray | None = None  # (horizon,) k = 1 .. horizon
    copy_last_mse_k: np.ndarray | None = None  # (horizon,)
    prop_mse_k: np.ndarray | None = None  # (horizon,)


def episode_batch(ep: EpisodeData, norm: Normalizer, device: str | torch.device = "cpu") -> Batch:
    """The whole episode as one window (B = 1, T = len(ep))."""
    w = {f.key: getattr(ep, f.field)[None] for f in FEATURES if f.model_input}
    return Batch.from_windows(w, norm, device)


def check_span(length: int, context: int, horizon: int) -> None:
    if context < 1 or horizon < 1:
        raise UsageError(f"--context and --horizon must be >= 1 (got {context}, {horizon})")
    if context + horizon > length:
        raise UsageError(f"the episode has {length} steps: --context {context} + --horizon {horizon} must fit in it")


def _np(x: torch.Tensor) -> np.ndarray:
    return x.detach().cpu().numpy()


def _select(state: dict, idx) -> dict:
    return {k: v[idx] for k, v in state.items()}


def imagine_episode(
    model, batch: Batch, context: int, horizon: int, error_starts: int = 64, chunk: int = 512, threads: int | None = 1
) -> EpisodeImagination:
    """Reconstruction, open-loop and rolling imagination of one episode ``batch`` (B = 1).

    ``chunk`` bounds how many rolling starts are imagined at once (memory: chunk x horizon
    states). ``threads``: torch threads while it runs (restored after; None keeps torch's). The
    rollouts are many small sequential ops: one thread measured as fast as two on this 2-core
    machine and immune to oversubscription (two threads beside another busy process once took
    24 s instead of 0.5 s for the posterior pass).
    """
    B, T = batch.shape
    assert B == 1, f"one episode at a time, got a batch of {B}"
    check_span(T, context, horizon)
    was_training, was_threads = model.training, torch.get_num_threads()
    model.eval()
    if threads:
        torch.set_num_threads(threads)
    try:
        return _imagine(model, batch, context, horizon, error_starts, chunk)
    finally:
        model.train(was_training)
        torch.set_num_threads(was_threads)


@torch.inference_mode()
def _imagine(model, batch: Batch, context: int, horizon: int, error_starts: int, chunk: int) -> EpisodeImagination:
    T = batch.shape[1]
    if not model.can_imagine:
        rec = model.reconstruct(batch)
        prop = rec.get("prop")
        return EpisodeImagination(context, horizon, _np(rec["depth"][0]), None if prop is None else _np(prop[0]), False)
    post = _select(model.posterior(batch), 0)  # (T, ...) states after each step
    rec = model.decode(post)
    ol = model.imagine(batch, context, horizon)

    starts = torch.arange(context - 1, T - horizon)  # s: observed up to s, predicts s + 1 .. s + horizon
    offsets = torch.arange(horizon)
    n_err = min(error_starts, len(starts))
    err_pos = set(np.unique(np.linspace(0, len(starts) - 1, n_err).round().astype(int)).tolist())
    roll_depth, roll_prop = [], []
    err_depth, err_prop, err_s = [], [], []
    for c0 in range(0, len(starts), chunk):
        s = starts[c0 : c0 + chunk]
        actions = batch.action[0][s[:, None] + offsets]  # a_s .. a_{s+K-1}: the dreamer's inputs
        im = model.rollout(_select(post, s), horizon, actions)  # (n, K, ...)
        last = model.decode(_select(im, (slice(None), horizon - 1)))
        roll_depth.append(last["depth"])
        roll_prop.append(last["prop"])
        pick = [i for i in range(len(s)) if c0 + i in err_pos]
        if pick:
            full = model.decode(_select(im, pick))
            err_depth.append(full["depth"])
            err_prop.append(full["prop"])
            err_s.append(s[pick])
    es = torch.cat(err_s)
    future = es[:, None] + 1 + offsets  # the frames the k = 1 .. K predictions are of
    truth_d, truth_p = batch.depth[0][future], batch.prop[0][future]
    copy = batch.depth[0][es][:, None].expand_as(truth_d)
    return EpisodeImagination(
        context,
        horizon,
        _np(rec["depth"]),
        _np(rec["prop"]),
        True,
        openloop_frames=np.arange(context, context + horizon),
        openloop_depth=_np(ol["depth"][0]),
        openloop_prop=_np(ol["prop"][0]),
        rolling_frames=_np(starts + horizon),
        rolling_depth=_np(torch.cat(roll_depth)),
        rolling_prop=_np(torch.cat(roll_prop)),
        error_starts=_np(es),
        depth_mse_k=_np((torch.cat(err_depth) - truth_d).square().mean((0, 2, 3))),
        copy_last_mse_k=_np((copy - truth_d).square().mean((0, 2, 3))),
        prop_mse_k=_np((torch.cat(err_prop) - truth_p).square().mean((0, 2))),
    )
