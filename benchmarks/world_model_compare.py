"""Fig. 5 of the paper: depth reconstruction on seen vs unseen obstacle layouts, dwmp vs the
DreamerV3-style RSSM vs a per-frame VAE, trained on the same teacher data with the same budget.

Trains each model with `dwmp pretrain`'s loop on the seen dataset (``--splits seen``), then
evaluates on the seen dataset's held-out episodes and on a dataset of unseen layouts (collected
with ``--split unseen``). Also reports open-loop imagination against copying the last frame.
Writes benchmarks/results/world_model_compare.json (the source of RESULTS.md's table; pass
``--results benchmarks/results/world_model_compare_<tag>.json`` for a run with other settings).

    .venv/bin/python benchmarks/world_model_compare.py --seen datasets/local/wm_seen \
        --unseen datasets/local/wm_unseen --steps 600 --out runs/compare
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import _record

from dwmp_data.sampler import FrameStore
from dwmp_models.checkpoint import load_world_model
from dwmp_models.config import MODEL_KINDS, WorldModelConfig
from dwmp_models.evaluate import EvalConfig, evaluate
from dwmp_models.pretrain import PretrainConfig, pretrain


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seen", type=Path, required=True)
    ap.add_argument("--unseen", type=Path, required=True)
    ap.add_argument("--out", type=Path, default=Path("runs/compare"))
    ap.add_argument("--steps", type=int, default=600)
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--seq-len", type=int, default=32)
    ap.add_argument("--latent-dim", type=int, default=16)
    ap.add_argument("--windows", type=int, default=128)
    ap.add_argument("--models", default=",".join(MODEL_KINDS))
    _record.add_results_arg(ap, "world_model_compare")
    args = ap.parse_args()
    clock = _record.start()
    ecfg = EvalConfig(windows=args.windows)
    res = {}
    for kind in args.models.split(","):
        run = args.out / kind
        t0 = time.perf_counter()
        trained = not (run / "last.pt").exists()
        if trained:
            cfg = PretrainConfig(
                steps=args.steps,
                batch=args.batch,
                seq_len=args.seq_len,
                splits=("seen",),
                val_every=args.steps,
                ckpt_every=max(1, args.steps // 4),
            )
            pretrain(args.seen, run, WorldModelConfig(kind=kind, latent_dim=args.latent_dim), cfg, ecfg, log=print)
        train_s = time.perf_counter() - t0
        model, norm, _ = load_world_model(run)
        seen = evaluate(model, FrameStore.open(args.seen), norm, ecfg)["all"]
        unseen = evaluate(model, FrameStore.open(args.unseen), norm, EvalConfig(windows=args.windows, part="all"))["all"]
        # train_s is None when an earlier run's checkpoint was reused (then it timed nothing).
        res[kind] = {"seen": seen, "unseen": unseen, "train_s": train_s if trained else None}
        print(
            f"{kind:8s} depth MSE seen {seen['depth_mse']:.5f} unseen {unseen['depth_mse']:.5f}"
            + (
                f"  open-loop@16 seen {seen['openloop_mse@16']:.5f} unseen {unseen['openloop_mse@16']:.5f}"
                f" (copy-last {seen['copy_last_mse@16']:.5f} / {unseen['copy_last_mse@16']:.5f})"
                if "openloop_mse@16" in seen
                else ""
            )
        )
    (args.out / "compare.json").write_text(json.dumps(res, indent=2))
    print(f"written {args.out / 'compare.json'}")
    stores = {"seen": FrameStore.open(args.seen), "unseen": FrameStore.open(args.unseen)}
    data = {
        k: {"path": str(v), "frames": int(st.episodes[-1]["to"]), "episodes": len(st.episodes)}
        for (k, st), v in zip(stores.items(), (args.seen, args.unseen))
    }
    _record.write(args.results, "world_model_compare", args, {"datasets": data, "models": res}, clock)


if __name__ == "__main__":
    main()
