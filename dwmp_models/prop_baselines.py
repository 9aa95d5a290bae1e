"""The simplest proprioception predictors, the yardstick for the Koopman k-step errors.

Scored by :mod:`dwmp_models.evaluate` on exactly the windows, anchors and mask of
``KoopmanModel.predict_error`` (every anchor t of a window with both t and t+k valid), in the
same normalised units (``Batch.prop``, z-scored with the checkpoint's :class:`Normalizer`):

- copy-last: o_{t+k} = o_t (:func:`copy_last_error`);
- DMD: o_{t+1} = A o_t + c, iterated k times;
- DMDc (DMD with control): o_{t+1} = A o_t + B a_t + c with the logged normalised actions
  (``Batch.action``: a_t is the action taken at step t), fed a_t .. a_{t+k-1} over k steps, the
  fair linear baseline for a Koopman model with control.

DMD / DMDc are linear least squares over every pair (t, t+1) inside one training episode,
streamed from the :class:`FrameStore` memory maps: the normal equations are accumulated in
float64 and solved with a tiny ridge (``ridge * trace / n``) so slots constant in training
(normalised to one value) stay solvable.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from dwmp_data.errors import DatasetError
from dwmp_data.features import ACTION_KEY, STATE_KEY, TARGET_KEY
from dwmp_data.sampler import FrameStore, WindowFilter, WindowSampler
from dwmp_models.batch import ACTION_DIM, PROP_DIM, Normalizer
from dwmp_models.checkpoint import dataset_identity
from dwmp_models.layers import masked_mean

RIDGE = 1e-6
#: What each fitted baseline is called in the metrics (``<name>_mse@k``).
FITTED = ("dmd", "dmdc")


def training_episodes(
    store: FrameStore, val_fraction: float, families: tuple[str, ...] | None = None, splits: tuple[str, ...] | None = None
) -> list[dict]:
    """The episode rows a run with this ``val_fraction`` (and filter) trained on: the sampler's own split."""
    filt = WindowFilter(families=tuple(families) if families else None, splits=tuple(splits) if splits else None)
    keys = (STATE_KEY, TARGET_KEY, ACTION_KEY)
    return WindowSampler(store, seq_len=1, keys=keys, filter=filt, part="train", val_fraction=val_fraction).episodes


def moments(store: FrameStore, episodes: list[dict], norm: Normalizer, chunk: int = 65536) -> tuple[np.ndarray, np.ndarray, int]:
    """Normal-equation sums over the pairs (t, t+1) of each episode, regressors z_t = [o_t, a_t, 1]:
    (G = sum z z^T (n_z, n_z), C = sum z o_{t+1}^T (n_z, P), number of pairs), in float64."""
    nz = PROP_DIM + ACTION_DIM + 1
    G, C, n = np.zeros((nz, nz)), np.zeros((nz, PROP_DIM)), 0
    st, tg, ac = store.arrays[STATE_KEY], store.arrays[TARGET_KEY], store.arrays[ACTION_KEY]
    for row in episodes:
        # chunk s..e (e exclusive) holds the pairs (s, s+1) .. (e-2, e-1); the next one starts at e-1
        for s in range(row["from"], row["to"] - 1, chunk):
            e = min(s + chunk + 1, row["to"])
            x = norm.prop(st[s:e], tg[s:e]).astype(np.float64)
            z = np.concatenate([x[:-1], norm.action(ac[s : e - 1]).astype(np.float64), np.ones((e - 1 - s, 1))], 1)
            G += z.T @ z
            C += z.T @ x[1:]
            n += e - 1 - s
    return G, C, n


def solve_ridge(G: np.ndarray, C: np.ndarray, ridge: float = RIDGE) -> np.ndarray:
    """W minimising sum ||y - W^T z||^2 + lam ||W||^2 given G = sum z z^T, C = sum z y^T, lam = ridge * tr(G) / n_z."""
    lam = ridge * np.trace(G) / len(G)
    return np.linalg.solve(G + lam * np.eye(len(G)), C)


@dataclass(frozen=True)
class LinearDynamics:
    """o_{t+1} = A o_t + B a_t + c in normalised units (``B`` is None without control)."""

    A: np.ndarray  # (P, P)
    B: np.ndarray | None  # (P, U)
    c: np.ndarray  # (P,)
    pairs: int  # (t, t+1) pairs it was fitted on

    @property
    def control(self) -> bool:
        return self.B is not None

    @classmethod
    def from_moments(cls, G: np.ndarray, C: np.ndarray, pairs: int, control: bool, ridge: float = RIDGE) -> LinearDynamics:
        """Least squares from :func:`moments`' sums; without control the action rows are dropped."""
        if pairs == 0:
            raise DatasetError("no consecutive frame pairs to fit a linear dynamics on")
        P = C.shape[1]
        keep = np.arange(len(G)) if control else np.r_[np.arange(P), len(G) - 1]
        W = solve_ridge(G[np.ix_(keep, keep)], C[keep], ridge)
        return cls(A=W[:P].T.copy(), B=W[P:-1].T.copy() if control else None, c=W[-1].copy(), pairs=pairs)

    @classmethod
    def fit(
        cls, store: FrameStore, episodes: list[dict], norm: Normalizer, control: bool, ridge: float = RIDGE
    ) -> LinearDynamics:
        """DMD (``control=False``) or DMDc on the given episodes of ``store``, normalised with ``norm``."""
        return cls.from_moments(*moments(store, episodes, norm), control=control, ridge=ridge)

    def predict_error(
        self, prop: torch.Tensor, action: torch.Tensor, mask: torch.Tensor, horizons: tuple[int, ...]
    ) -> dict[int, float]:
        """MSE of the k-times iterated prediction from every anchor t against o_{t+k}, per horizon k,
        over the anchors with t and t+k valid (``KoopmanModel.predict_error``'s anchoring).
        ``prop`` (B, T, P), ``action`` (B, T, U) (a_t taken at step t), ``mask`` (B, T)."""
        T = prop.shape[1]
        t = lambda a: torch.as_tensor(a, dtype=prop.dtype, device=prop.device)
        A, c = t(self.A), t(self.c)
        Bm = t(self.B) if self.control else None
        out, pred = {}, prop
        for j in range(1, max((k for k in horizons if k < T), default=0) + 1):
            # pred[:, t] predicts o_{t+j} from anchor t, t = 0 .. T-j-1
            pred = pred[:, : T - j] @ A.T + c
            if Bm is not None:
                pred = pred + action[:, j - 1 : T - 1] @ Bm.T
            if j in horizons:
                out[j] = float(masked_mean((prop[:, j:] - pred).square(), mask[:, : T - j] * mask[:, j:]))
        return out


def copy_last_error(prop: torch.Tensor, mask: torch.Tensor, horizons: tuple[int, ...]) -> dict[int, float]:
    """MSE of o_{t+k} = o_t over the same anchors as :meth:`LinearDynamics.predict_error`."""
    T, out = prop.shape[1], {}
    for k in horizons:
        if k < T:
            out[k] = float(masked_mean((prop[:, k:] - prop[:, : T - k]).square(), mask[:, : T - k] * mask[:, k:]))
    return out


def fit_baselines(store: FrameStore, episodes: list[dict], norm: Normalizer) -> dict[str, LinearDynamics]:
    """``{"dmd": ..., "dmdc": ...}`` from one pass over the episodes' frames."""
    G, C, n = moments(store, episodes, norm)
    return {name: LinearDynamics.from_moments(G, C, n, control=name == "dmdc") for name in FITTED}


def fit_for_checkpoint(ck: dict, store: FrameStore, norm: Normalizer, log=print) -> tuple[dict[str, LinearDynamics], dict]:
    """The baselines of a world-model checkpoint: fitted on its own training episodes (the
    checkpoint's dataset, ``val_fraction``, families and splits) when that dataset is still at
    its path, else (with one line to ``log``) on the train part of ``store``, the evaluated data.
    Returns the baselines and a record of what they were fitted on."""
    tc = ck["train_config"]
    path = Path(ck["dataset"]["path"])
    if (path / "meta" / "info.json").exists():
        train_store = store if path.resolve() == Path(store.path).resolve() else FrameStore.open(path, log=log)
        episodes = training_episodes(train_store, tc["val_fraction"], tc.get("families"), tc.get("splits"))
        source = "checkpoint training episodes"
        if dataset_identity(path, train_store.episodes) != ck["dataset"].get("identity"):
            log(f"note: {path} has changed since the checkpoint was trained; DMD baselines fitted on its current train part")
            source = "checkpoint dataset (changed since training), train part"
    else:
        log(f"checkpoint's training dataset {path} is not here: DMD baselines fitted on the train part of {store.path}")
        train_store, source = store, "evaluated dataset, train part"
        episodes = training_episodes(store, tc["val_fraction"])
    baselines = fit_baselines(train_store, episodes, norm)
    info = {"dataset": str(train_store.path), "source": source, "episodes": len(episodes), "pairs": baselines["dmd"].pairs}
    return baselines, info
