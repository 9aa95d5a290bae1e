"""Issue 11: does the Koopman model predict proprioception better than the simplest baselines?

Trains the Koopman half of dwmp alone, with `dwmp pretrain`'s settings (windows of 32 steps from
the training episodes, batch 32, Adam 3e-4, gradient clip 100 per module). Alone is exact, not an
approximation: in dwmp the Koopman latent is detached from the visual loss and the two modules'
gradients are clipped separately, so the Koopman weights follow the same trajectory inside the
full model. Each variant is trained with several seeds and scored on held-out seen episodes and
on a dataset of unseen layouts, beside copy-last, DMD (o_{t+1} = A o_t + c) and DMDc (+ B a_t),
both least squares on the same training episodes (`dwmp_models/prop_baselines.py`).
Metric: MSE of psi(K^k phi(o_t)) against o_{t+k} in normalised (z-scored) units, every anchor t.

    .venv/bin/python benchmarks/koopman_compare.py --dataset datasets/local/teacher_explore \
        --unseen datasets/local/wm_unseen --steps 2000 --seeds 0,1,2
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace
from pathlib import Path

import _record
import numpy as np
import torch

from dwmp_data.sampler import FrameStore, WindowSampler
from dwmp_models.batch import WINDOW_KEYS, Batch, Normalizer
from dwmp_models.config import PretrainConfig, WorldModelConfig
from dwmp_models.evaluate import HORIZONS
from dwmp_models.koopman import KoopmanModel
from dwmp_models.prop_baselines import copy_last_error, fit_baselines, training_episodes

#: name -> WorldModelConfig overrides. "paper-d16" is the form issue 11 measured (d_k = 16 tied to
#: the stochastic size, free K, plain latent terms, autonomous, phi compresses o); "default" is
#: WorldModelConfig's; the others change one thing at a time from it.
VARIANTS = {
    "paper-d16": dict(
        koopman_dim=16, koopman_stable=False, koopman_scale_invariant=False, koopman_control=False, koopman_state_inclusive=False
    ),
    "default": dict(),
    "d16": dict(koopman_dim=16),
    "d128": dict(koopman_dim=128),
    "autonomous": dict(koopman_control=False),
    "compress": dict(koopman_state_inclusive=False),
    "free-K": dict(koopman_stable=False),
    "plain-scale": dict(koopman_scale_invariant=False),
}


def eval_windows(store: FrameStore, part: str, val_fraction: float, n: int, seq_len: int) -> WindowSampler:
    return WindowSampler(store, seq_len=seq_len, keys=WINDOW_KEYS, part=part, val_fraction=val_fraction, pad=False)


@torch.no_grad()
def score(sampler: WindowSampler, norm: Normalizer, n: int, predictors: dict) -> dict[str, dict[int, float]]:
    """Per predictor name: k -> MSE over n evenly spaced windows (the same windows for every predictor)."""
    ids = np.unique(np.linspace(0, len(sampler) - 1, min(n, len(sampler))).round().astype(int))
    sums: dict[str, dict[int, float]] = {}
    count = 0
    for i in range(0, len(ids), 64):
        b = Batch.from_windows(sampler.windows(ids[i : i + 64]), norm)
        for name, f in predictors.items():
            for k, v in f(b).items():
                sums.setdefault(name, {}).setdefault(k, 0.0)
                sums[name][k] += v * b.shape[0]
        count += b.shape[0]
    return {name: {k: v / count for k, v in d.items()} for name, d in sums.items()}


def train(model: KoopmanModel, sampler: WindowSampler, norm: Normalizer, cfg: PretrainConfig) -> dict:
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    t0 = time.perf_counter()
    for _ in range(cfg.steps):
        b = Batch.from_windows(sampler.sample(cfg.batch), norm)
        loss, terms, _ = model.loss(b.prop, b.mask, b.action if model.controlled else None)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
        opt.step()
    return {"train_s": time.perf_counter() - t0, **{k: float(v.detach()) for k, v in terms.items()}}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dataset", type=Path, required=True, help="teacher dataset (seen layouts) to train on")
    ap.add_argument("--unseen", type=Path, help="a dataset of unseen layouts, scored whole")
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--variants", default=",".join(VARIANTS), help=f"comma-separated, from {', '.join(VARIANTS)}")
    ap.add_argument("--windows", type=int, default=256, help="evaluation windows per split (evenly spaced)")
    ap.add_argument("--threads", type=int, default=2)
    _record.add_results_arg(ap, "koopman_compare")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    clock = _record.start()
    base = PretrainConfig(steps=args.steps)
    seq = max(HORIZONS) + 1
    store = FrameStore.open(args.dataset)
    train_eps = training_episodes(store, base.val_fraction)
    norm = Normalizer.fit(store, train_eps)
    splits = {"seen": eval_windows(store, "val", base.val_fraction, args.windows, seq)}
    if args.unseen:
        splits["unseen"] = eval_windows(FrameStore.open(args.unseen), "all", base.val_fraction, args.windows, seq)
    lin = fit_baselines(store, train_eps, norm)
    fixed = {
        "copy-last": lambda b: copy_last_error(b.prop, b.mask, HORIZONS),
        **{name: (lambda b, m=m: m.predict_error(b.prop, b.action, b.mask, HORIZONS)) for name, m in lin.items()},
    }
    results = {"baselines": {s: score(w, norm, args.windows, fixed) for s, w in splits.items()}, "variants": {}}
    for s, r in results["baselines"].items():
        print(s, {n: {k: round(v, 3) for k, v in d.items()} for n, d in r.items()}, flush=True)
    for name in args.variants.split(","):
        runs = []
        for seed in (int(x) for x in args.seeds.split(",")):
            cfg = replace(base, seed=seed)
            sampler = WindowSampler(
                store, seq_len=cfg.seq_len, keys=WINDOW_KEYS, part="train", val_fraction=cfg.val_fraction, seed=seed
            )
            torch.manual_seed(seed)
            model = KoopmanModel(WorldModelConfig(**VARIANTS[name]).koopman())
            info = train(model, sampler, norm, cfg)
            model.eval()
            f = {"koopman": lambda b, m=model: m.predict_error(b.prop, b.mask, HORIZONS, b.action if m.controlled else None)}
            ev = {s: score(w, norm, args.windows, f)["koopman"] for s, w in splits.items()}
            runs.append({"seed": seed, **info, "spectral_radius": model.spectrum()["spectral_radius"], "eval": ev})
            print(
                name,
                seed,
                f"{info['train_s']:.0f}s rho={runs[-1]['spectral_radius']:.4f}",
                {s: {k: round(v, 3) for k, v in d.items()} for s, d in ev.items()},
                flush=True,
            )
        results["variants"][name] = {"config": VARIANTS[name], "runs": runs}
    _record.write(args.results, "koopman_compare", args, results, clock)


if __name__ == "__main__":
    main()
