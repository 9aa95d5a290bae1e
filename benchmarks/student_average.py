"""A uniform average of a student run's evaluated checkpoints (stochastic weight averaging, Izmailov
et al. 2018), written as a student checkpoint that `student_eval.py` and `dwmp eval` load as any other.

Why: a run's 4-episode training evaluations swing from one evaluated iteration to the next (a ceil
cell at 1.00, then 0.00 five iterations later), so ``best.pt`` is picked from noisy weights. If the
swings are noise around one basin, the average of the last few checkpoints should hold the good
cells of each. Every floating-point tensor of the student (policy head, encoders, frozen transitions
alike) is averaged; everything else (normaliser, configs, history) is the last checkpoint's.

    python benchmarks/student_average.py runs/s_e2e_s1 --iterations 30,35,40,45,50 --out runs/s_e2e_swa/s1_swa30_50.pt
    python benchmarks/student_eval.py --student dwmp-e2e-swa=runs/s_e2e_swa/s1_swa30_50.pt --episodes 20 ...
"""

from __future__ import annotations

import argparse
from pathlib import Path

import _record
import torch

from dwmp_models.checkpoint import read_checkpoint, save_checkpoint
from dwmp_models.finetune import EVALS
from dwmp_models.student import STUDENT_FORMAT, load_student


def average(run: Path, iterations: list[int]) -> dict:
    files = [run / EVALS / f"it{i:04d}.pt" for i in iterations]
    missing = [str(f) for f in files if not f.exists()]
    if missing:
        raise SystemExit(f"no evaluated checkpoint {', '.join(missing)} (finetune-student keeps them with --keep-evals)")
    cks = [read_checkpoint(f, STUDENT_FORMAT, "dwmp student checkpoint", "train one with `dwmp finetune-student`") for f in files]
    out = dict(cks[-1])
    out["student"] = {
        k: torch.stack([c["student"][k].float() for c in cks]).mean(0).to(v.dtype) if torch.is_floating_point(v) else v
        for k, v in cks[-1]["student"].items()
    }
    out["averaged_iterations"] = list(iterations)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run", type=Path, help="a dwmp finetune-student run directory (with evals/)")
    ap.add_argument("--iterations", required=True, help="comma-separated evaluated iterations to average, e.g. 30,35,40,45,50")
    ap.add_argument("--out", type=Path, required=True, help="the averaged checkpoint (.pt); never overwritten")
    args = ap.parse_args()
    if args.out.exists():
        raise SystemExit(f"{args.out} already exists; choose another --out")
    its = _record.int_list(args.iterations, "--iterations")
    ck = average(args.run, its)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    save_checkpoint(args.out, ck)
    load_student(args.out)  # it loads as a student, or this fails loudly
    print(f"{args.out}: the mean of {len(its)} checkpoints of {args.run} (iterations {args.iterations})")


if __name__ == "__main__":
    main()
