"""Held camera frames encoded once: training and feature encoding with and without it, in one process.

The depth camera runs at 10 Hz and the control loop at 50 Hz, so a dataset window holds each camera
frame for 5 steps and ~80 % of its frames repeat the one before. ``ConvEncoder`` encodes each run of
repeated frames once (the same embeddings, the gradient summed over the steps that read them).
Baseline: every frame through the convs, as the encoder did before (patched back in here). Timed on
real windows of a dataset, interleaved blocks (best of ``--blocks``), one CPU thread (what a
finetune-student run beside another gets):
- a world model's training step (forward, backward, Adam) for every model kind: ``dwmp pretrain``'s
  step and finetune-student's line 5;
- the student's policy-pool encoding (``window_features`` without gradients, finetune-student's line 6).

    .venv/bin/python benchmarks/held_frames_speed.py --dataset datasets/local/teacher_explore
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import _record
import torch

from dwmp_data.sampler import FrameStore, WindowSampler
from dwmp_models.batch import WINDOW_KEYS, Batch, Normalizer
from dwmp_models.config import MODEL_KINDS, WorldModelConfig
from dwmp_models.factory import build_world_model
from dwmp_models.layers import ConvEncoder

HELD = ConvEncoder.forward


def every_frame(self: ConvEncoder, depth: torch.Tensor) -> torch.Tensor:
    """The baseline: each frame through the convs, repeated or not."""
    return self.net(depth.reshape(-1, 1, *self.depth_shape)).reshape(*depth.shape[:-2], self.out_dim)


def timed(fn, blocks: int, steps: int) -> dict[str, float]:
    """Best seconds per call of each variant over interleaved blocks of ``steps`` calls."""
    best = {"every frame": float("inf"), "held once": float("inf")}
    for _ in range(blocks):
        for name, forward in (("every frame", every_frame), ("held once", HELD)):
            ConvEncoder.forward = forward
            fn()  # warm
            t0 = time.perf_counter()
            for _ in range(steps):
                fn()
            best[name] = min(best[name], (time.perf_counter() - t0) / steps)
    ConvEncoder.forward = HELD
    return best


def model_rows(kind: str, b: Batch, blocks: int, steps: int) -> dict:
    model = build_world_model(WorldModelConfig(kind=kind))
    opt = torch.optim.Adam(model.parameters(), 3e-4)

    def train_step():
        loss, _ = model(b)
        opt.zero_grad()
        loss.backward()
        opt.step()

    @torch.no_grad()
    def features():
        model.window_features(b)

    out = {"train_step": timed(train_step, blocks, steps), "features": timed(features, blocks, steps)}
    for what, t in out.items():
        print(
            f"{kind:8s} {what:10s}: every frame {t['every frame']:.3f} s, held once {t['held once']:.3f} s "
            f"({t['every frame'] / t['held once']:.2f}x)"
        )
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dataset", type=Path, default=Path("datasets/local/demo_teacher"))
    ap.add_argument("--batch", type=int, default=32, help="windows per step (finetune-student's --batch)")
    ap.add_argument("--seq-len", type=int, default=32)
    ap.add_argument("--blocks", type=int, default=3)
    ap.add_argument("--steps", type=int, default=3, help="calls per block")
    _record.add_results_arg(ap, "held_frames_speed")
    args = ap.parse_args()
    clock = _record.start()
    torch.set_num_threads(1)
    torch.manual_seed(0)
    store = FrameStore.open(args.dataset)
    s = WindowSampler(store, seq_len=args.seq_len, keys=WINDOW_KEYS, part="all", seed=0)
    norm = Normalizer.fit(store, s.episodes)
    b = Batch.from_windows(s.sample(args.batch), norm)
    repeats = float((b.depth[:, 1:] == b.depth[:, :-1]).flatten(2).all(-1).float().mean())
    rows = {kind: model_rows(kind, b, args.blocks, args.steps) for kind in MODEL_KINDS}
    res = {
        "rows": rows,
        "batch": args.batch,
        "seq_len": args.seq_len,
        "repeat_share": repeats,
        "threads": 1,
        "dataset": str(args.dataset),
    }
    _record.write(args.results, "held_frames_speed", args, res, clock)


if __name__ == "__main__":
    main()
