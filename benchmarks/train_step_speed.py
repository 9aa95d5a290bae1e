"""A world model's training step, before and after each speed-up, in one process.

Two changes, each the same computation (to rounding) in less time:
- **held frames once**: the depth camera runs at 10 Hz and the control loop at 50 Hz, so a window
  holds each camera frame for 5 steps (~80 % of its frames repeat the one before); ``ConvEncoder``
  encodes each run of repeated frames once (the same embeddings, the gradient summed over the steps
  that read them);
- **channels-last decoder**: ``ConvDecoder``'s transposed convs in channels-last memory format.
The baselines are the previous code, patched back in here. Timed on real windows of a dataset,
interleaved blocks (best of ``--blocks``), one CPU thread (what a finetune-student run beside
another gets):
- a world model's training step (forward, backward, Adam) for every model kind: ``dwmp pretrain``'s
  step and finetune-student's line 5;
- the student's policy-pool encoding (``window_features`` without gradients, finetune-student's line 6).

    .venv/bin/python benchmarks/train_step_speed.py --dataset datasets/local/teacher_explore
"""

from __future__ import annotations

import argparse
import contextlib
import time
from pathlib import Path

import _record
import torch
import torch.nn.functional as F

from dwmp_data.sampler import FrameStore, WindowSampler
from dwmp_models.batch import WINDOW_KEYS, Batch, Normalizer
from dwmp_models.config import MODEL_KINDS, WorldModelConfig
from dwmp_models.factory import build_world_model
from dwmp_models.layers import ConvDecoder, ConvEncoder

ENCODE, DECODE = ConvEncoder.forward, ConvDecoder.forward
VARIANTS = ("before", "held frames once", "+ channels-last decoder")


def every_frame(self: ConvEncoder, depth: torch.Tensor) -> torch.Tensor:
    """The encoder before: each frame through the convs, repeated or not."""
    return self.net(depth.reshape(-1, 1, *self.depth_shape)).reshape(*depth.shape[:-2], self.out_dim)


def contiguous_decode(self: ConvDecoder, feat: torch.Tensor) -> torch.Tensor:
    """The decoder before: its convs on contiguous (channels-first) tensors."""
    x = F.silu(self.fc(feat.reshape(-1, feat.shape[-1]))).reshape(-1, *self.grid)
    return torch.sigmoid(self.net(x)).reshape(*feat.shape[:-1], *self.depth_shape)


@contextlib.contextmanager
def variant(model: torch.nn.Module, name: str):
    decoders = [m for m in model.modules() if isinstance(m, ConvDecoder)]
    old_decoder = name != VARIANTS[2]
    ConvEncoder.forward = every_frame if name == VARIANTS[0] else ENCODE
    ConvDecoder.forward = contiguous_decode if old_decoder else DECODE
    for d in decoders:
        d.net.to(memory_format=torch.contiguous_format if old_decoder else torch.channels_last)
    try:
        yield
    finally:
        ConvEncoder.forward, ConvDecoder.forward = ENCODE, DECODE
        for d in decoders:
            d.net.to(memory_format=torch.channels_last)


def best_of(fns: dict, blocks: int, steps: int, context=lambda name: contextlib.nullcontext()) -> dict[str, float]:
    """Best seconds per call of each named function over interleaved blocks of ``steps`` calls, each
    block inside ``context(name)``."""
    best = dict.fromkeys(fns, float("inf"))
    for _ in range(blocks):
        for name, fn in fns.items():
            with context(name):
                fn()  # warm
                t0 = time.perf_counter()
                for _ in range(steps):
                    fn()
                best[name] = min(best[name], (time.perf_counter() - t0) / steps)
    return best


def timed(model, fn, blocks: int, steps: int) -> dict[str, float]:
    """Best seconds per call of each variant over interleaved blocks of ``steps`` calls."""
    return best_of(dict.fromkeys(VARIANTS, fn), blocks, steps, context=lambda name: variant(model, name))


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

    out = {"train_step": timed(model, train_step, blocks, steps), "features": timed(model, features, blocks, steps)}
    for what, t in out.items():
        print(f"{kind:8s} {what:10s}: " + ", ".join(f"{k} {v:.3f} s" for k, v in t.items()))
    return out


def add_window_args(ap: argparse.ArgumentParser, steps: int) -> None:
    """The options of a benchmark timed on one batch of real windows, interleaved blocks."""
    ap.add_argument("--dataset", type=Path, default=Path("datasets/local/demo_teacher"))
    ap.add_argument("--batch", type=int, default=32, help="windows per step (finetune-student's --batch)")
    ap.add_argument("--seq-len", type=int, default=32)
    ap.add_argument("--blocks", type=int, default=3)
    ap.add_argument("--steps", type=int, default=steps, help="calls per block")


def window_sampler(args) -> tuple[FrameStore, WindowSampler]:
    """One thread, seed 0, and the dataset's windows (the sampler that draws the timed batch)."""
    torch.set_num_threads(1)
    torch.manual_seed(0)
    store = FrameStore.open(args.dataset)
    return store, WindowSampler(store, seq_len=args.seq_len, keys=WINDOW_KEYS, part="all", seed=0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_window_args(ap, steps=3)
    _record.add_results_arg(ap, "train_step_speed")
    args = ap.parse_args()
    clock = _record.start()
    store, s = window_sampler(args)
    norm = Normalizer.fit(store, s.episodes)
    b = Batch.from_windows(s.sample(args.batch), norm)
    repeats = float((b.depth[:, 1:] == b.depth[:, :-1]).flatten(2).all(-1).float().mean())
    rows = {kind: model_rows(kind, b, args.blocks, args.steps) for kind in MODEL_KINDS}
    res = {
        "rows": rows,
        "variants": list(VARIANTS),
        "batch": args.batch,
        "seq_len": args.seq_len,
        "repeat_share": repeats,
        "threads": 1,
        "dataset": str(args.dataset),
    }
    _record.write(args.results, "train_step_speed", args, res, clock)


if __name__ == "__main__":
    main()
