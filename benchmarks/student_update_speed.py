"""A student's policy update (finetune-student's line 6), with and without the burn-in's gradient.

The policy loss reads the steps after each window's burn-in (``--burn-in``, 24 of 32). A
representation that the loss trains (``raw``, or a world model with ``--policy-trains-encoders``)
used to be back-propagated through the whole window; now the burn-in is streamed without gradient
(R2D2's burn-in) and only the later steps are. For ``raw``, which has no temporal state, that is the
same gradient; for a world model it drops the gradient that flowed through the burn-in's frames.
Timed on real windows, interleaved blocks (best of ``--blocks``), one CPU thread, beside the
default detached world-model row (its features encoded once per pool without gradient, then
head-only steps: per window of the pool plus per step).

    .venv/bin/python benchmarks/student_update_speed.py --dataset datasets/local/teacher_lead11_label \
        --world-model runs/wm_dwmp
"""

from __future__ import annotations

import argparse
from pathlib import Path

import _record
import torch
from train_step_speed import add_window_args, best_of, window_sampler

from dwmp_models.batch import Batch, Normalizer
from dwmp_models.checkpoint import load_world_model
from dwmp_models.config import StudentConfig, WorldModelConfig
from dwmp_models.factory import build_world_model
from dwmp_models.finetune import after_burn_in, freeze_transitions
from dwmp_models.student import build_student

VARIANTS = ("whole window", "burn-in without gradient")


def update_fn(student, b: Batch, burn_in: int, cut: bool):
    params = [p for p in student.parameters() if p.requires_grad]
    opt = torch.optim.Adam(params, 1e-4)

    def step():
        x = after_burn_in(student.features(b, burn_in if cut else 0), burn_in)
        loss = student.nll(x, after_burn_in(b.action, burn_in), after_burn_in(b.mask, burn_in))
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    return step


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_window_args(ap, steps=5)
    ap.add_argument("--world-model", type=Path, default=None, help="a dwmp pretrain run (default: random weights)")
    ap.add_argument("--burn-in", type=int, default=24)
    _record.add_results_arg(ap, "student_update_speed")
    args = ap.parse_args()
    clock = _record.start()
    store, s = window_sampler(args)
    if args.world_model is not None:
        model, norm, ck = load_world_model(args.world_model)
        channels = tuple(ck["model_config"]["channels"])
    else:
        model = build_world_model(WorldModelConfig())
        norm, channels = Normalizer.fit(store, s.episodes), WorldModelConfig().channels
    b = Batch.from_windows(s.sample(args.batch), norm)
    depth_shape = tuple(b.depth.shape[-2:])
    k = args.burn_in
    rows = {}
    for name, rep, trains in (("raw", "raw", False), ("dwmp --policy-trains-encoders", "dwmp", True)):
        scfg = StudentConfig(representation=rep, policy_trains_encoders=trains)
        student = build_student(scfg, None if rep == "raw" else model, channels, depth_shape)
        freeze_transitions(student)
        fns = {v: update_fn(student, b, k, cut=v == VARIANTS[1]) for v in VARIANTS}
        rows[name] = best_of(fns, args.blocks, args.steps)
        print(f"{name:30s}: " + ", ".join(f"{v} {t * 1e3:.1f} ms" for v, t in rows[name].items()))
    # the default world-model row: the pool's encoding (once per batch of windows), then head-only steps
    student = build_student(StudentConfig(representation="dwmp"), model, channels, depth_shape)
    x = after_burn_in(student.features(b), k)
    opt = torch.optim.Adam(student.head.parameters(), 1e-4)

    def head_step():
        loss = student.nll(x, after_burn_in(b.action, k), after_burn_in(b.mask, k))
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    detached = best_of({"pool encoding": lambda: student.features(b), "head step": head_step}, args.blocks, args.steps)
    print("dwmp (detached): " + ", ".join(f"{v} {t * 1e3:.1f} ms" for v, t in detached.items()))
    res = {
        "rows": rows,
        "variants": list(VARIANTS),
        "detached": detached,
        "batch": args.batch,
        "seq_len": args.seq_len,
        "burn_in": args.burn_in,
        "threads": 1,
        "dataset": str(args.dataset),
        "world_model": str(args.world_model) if args.world_model else None,
    }
    _record.write(args.results, "student_update_speed", args, res, clock)


if __name__ == "__main__":
    main()
