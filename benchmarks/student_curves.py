"""Curves of ``dwmp finetune-student`` runs as one PNG: evaluation success vs iteration and vs wall
time (one line per run), the behaviour-cloning loss, and Fig. 4's validation depth reconstruction
(warm-up vs ``--no-warmup`` when both runs are given).

    python benchmarks/student_curves.py --run dwmp=runs/student_dwmp [--run nowarmup=runs/student_nowarm] \\
        --out benchmarks/student_curves.png
    python benchmarks/student_curves.py --run raw=benchmarks/results/student_runs/raw-seed0.jsonl ...
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt


def read(run: Path) -> list[dict]:
    """A run's per-iteration metrics: RUN_DIR/metrics.jsonl, or the copy student_eval.py keeps of
    it (benchmarks/results/student_runs/NAME-seedK.jsonl) once the run itself is gone."""
    f = run if run.suffix == ".jsonl" else run / "metrics.jsonl"
    return [json.loads(ln) for ln in f.read_text().splitlines() if ln]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--run", action="append", required=True, help="NAME=RUN_DIR (repeatable)")
    ap.add_argument("--out", type=Path, default=Path("benchmarks/student_curves.png"))
    args = ap.parse_args()
    fig, ax = plt.subplots(2, 2, figsize=(12, 8))
    for spec in args.run:
        name, _, run = spec.partition("=")
        rows = read(Path(run))
        it = [r["iteration"] for r in rows]
        wall, t = [], 0.0
        for r in rows:
            t += r["rollout_s"] + r["update_s"] + r.get("warmup_s", 0.0)
            wall.append(t / 60)
        ev = [
            (r["iteration"], w, r["eval_clean_success"], r["eval_success"])
            for r, w in zip(rows, wall)
            if "eval_clean_success" in r
        ]
        if ev:
            line = ax[0, 0].plot([e[0] for e in ev], [e[2] for e in ev], "o-", label=f"{name}: clean")[0]
            ax[0, 0].plot(
                [e[0] for e in ev],
                [e[3] for e in ev],
                "o--",
                color=line.get_color(),
                alpha=0.6,
                label=f"{name}: contacts allowed",
            )
            ax[0, 1].plot([e[1] for e in ev], [e[2] for e in ev], "o-", color=line.get_color(), label=f"{name}: clean")
        ax[1, 0].plot(it, [r.get("bc_teacher") for r in rows], label=f"{name}: on D_teacher")
        ax[1, 0].plot(it, [r.get("bc_student") for r in rows], alpha=0.6, label=f"{name}: on D_student")
        ax[1, 1].plot(it, [r.get("val_depth_mse") for r in rows], label=name)
    for a, (title, xl, yl) in zip(
        ax.flat,
        [
            ("evaluation success (every family, seen + unseen)", "iteration", "success"),
            ("clean success vs wall time (warm start + rollouts + updates)", "minutes", "clean success"),
            ("behaviour cloning: -log pi(a_teacher | x)", "iteration", "nats per step"),
            ("Fig. 4: held-out teacher depth reconstruction", "iteration", "MSE (far-clip units)"),
        ],
    ):
        a.set(title=title, xlabel=xl, ylabel=yl)
        a.grid(alpha=0.3)
        a.legend(fontsize=8)
    fig.tight_layout()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=110)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
