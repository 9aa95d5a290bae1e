"""Training curves of ``dwmp train-bar-teacher`` as one PNG: how the last episodes ended (clean
crossing, crossing after a touch, fall, stall) and the curriculum level, against env steps.

    python benchmarks/bar_teacher_curves.py --run runs/bar_teacher --out benchmarks/bar_teacher_curves.png

Several ``--run`` are stages of one residual, each started with ``--init-from`` the one before: they
are drawn end to end (each stage's rows up to the checkpoint the next one started from), a dashed
line where a stage begins.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
from student_curves import read  # a run directory's metrics.jsonl, or a kept copy of it

OUTCOMES = (("crossed", "crossed cleanly"), ("touched", "crossed, bar touched"), ("fall", "fell"), ("stall", "stalled"))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--run", type=Path, nargs="+", required=True, help="run directories or metrics.jsonl, stage by stage")
    ap.add_argument("--upto", type=int, nargs="*", default=[], help="iterations kept of each stage but the last")
    ap.add_argument("--out", type=Path, default=Path("benchmarks/bar_teacher_curves.png"))
    args = ap.parse_args()
    if len(args.upto) != len(args.run) - 1:
        ap.error("--upto takes one iteration count per stage but the last")
    rows, starts, offset = [], [], 0
    for run, upto in zip(args.run, [*args.upto, None]):
        stage = [r for r in read(run) if upto is None or r["iteration"] < upto]
        starts.append(offset / 1e6)
        rows += [{**r, "env_steps": r["env_steps"] + offset} for r in stage]
        offset = rows[-1]["env_steps"]
    steps = [r["env_steps"] / 1e6 for r in rows]
    fig, (a, b) = plt.subplots(1, 2, figsize=(12, 4.2))
    for x in starts[1:]:
        for ax in (a, b):
            ax.axvline(x, color="grey", linestyle="--", linewidth=0.8)
    for key, label in OUTCOMES:
        if key in rows[0]:
            a.plot(steps, [r[key] for r in rows], label=label)
    a.set(xlabel="env steps (millions)", ylabel="share of the last episodes", ylim=(0, 1), title="how training episodes ended")
    a.legend(loc="upper right")
    b.plot(steps, [r["d_max"] for r in rows], color="k")
    b.set(xlabel="env steps (millions)", ylabel="curriculum level", title="curriculum (<0: lowered bar; 0: default; 1: 0.18 m)")
    fig.tight_layout()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=110)
    print(f"wrote {args.out} ({len(rows)} iterations, {steps[-1]:.2f} M env steps)")


if __name__ == "__main__":
    main()
