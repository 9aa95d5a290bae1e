"""Curves of ``dwmp finetune-student`` runs as one PNG: evaluation success vs iteration and vs wall
time (one line per run, or per name: the mean of its seeds, their range shaded), the
behaviour-cloning loss, and Fig. 4's validation depth reconstruction (warm-up vs ``--no-warmup``
when both runs are given).

    python benchmarks/student_curves.py --run dwmp=runs/student_dwmp [--run nowarmup=runs/student_nowarm] \\
        --out benchmarks/student_curves.png
    python benchmarks/student_curves.py --run raw=benchmarks/results/student_runs/raw-seed0.jsonl ...
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import matplotlib
import numpy as np

matplotlib.use("Agg")
import matplotlib.pyplot as plt


def read(run: Path) -> list[dict]:
    """A run's per-iteration metrics: RUN_DIR/metrics.jsonl, or the copy student_eval.py keeps of
    it (benchmarks/results/student_runs/NAME-seedK.jsonl) once the run itself is gone."""
    f = run if run.suffix == ".jsonl" else run / "metrics.jsonl"
    return [json.loads(ln) for ln in f.read_text().splitlines() if ln]


def curves(rows: list[dict]) -> dict[str, dict[int, float]]:
    """Per-iteration series of one run (iteration -> value), wall time in minutes."""
    out: dict[str, dict[int, float]] = {k: {} for k in ("wall", "clean", "success", "bc_teacher", "bc_student", "val")}
    t = 0.0
    for r in rows:
        i = r["iteration"]
        t += r["rollout_s"] + r["update_s"] + r.get("warmup_s", 0.0)
        out["wall"][i] = t / 60
        for key, src in (
            ("clean", "eval_clean_success"),
            ("success", "eval_success"),
            ("bc_teacher", "bc_teacher"),
            ("bc_student", "bc_student"),
            ("val", "val_depth_mse"),
        ):
            if r.get(src) is not None:
                out[key][i] = r[src]
    return out


def pooled(runs: list[dict], key: str) -> tuple[list[int], np.ndarray, np.ndarray, np.ndarray]:
    """(iterations every run has, mean, min, max) of one series over a group's runs (its seeds)."""
    its = sorted(set.intersection(*(set(c[key]) for c in runs)))
    v = np.array([[c[key][i] for i in its] for c in runs]).reshape(len(runs), len(its))
    return its, v.mean(0), v.min(0), v.max(0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument(
        "--run",
        action="append",
        required=True,
        help="NAME=RUN_DIR or NAME=METRICS.jsonl (repeatable; "
        "runs given one NAME are seeds of it: their mean is drawn, the range shaded)",
    )
    ap.add_argument("--out", type=Path, default=Path("benchmarks/student_curves.png"))
    args = ap.parse_args()
    groups: dict[str, list[dict]] = {}
    for spec in args.run:
        name, _, run = spec.partition("=")
        groups.setdefault(name, []).append(curves(read(Path(run))))
    fig, ax = plt.subplots(2, 2, figsize=(12, 8))
    palette = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for g, (name, runs) in enumerate(groups.items()):
        color = palette[g % len(palette)]
        label = f"{name} ({len(runs)} seeds)" if len(runs) > 1 else name
        its, clean, lo, hi = pooled(runs, "clean")
        if its:
            ax[0, 0].plot(its, clean, "o-", color=color, label=f"{label}: clean")
            if len(runs) > 1:
                ax[0, 0].fill_between(its, lo, hi, color=color, alpha=0.15)
            sits, success, _, _ = pooled(runs, "success")
            ax[0, 0].plot(sits, success, "o--", color=color, alpha=0.6, label=f"{label}: contacts allowed")
            wall = [np.mean([c["wall"][i] for c in runs]) for i in its]
            ax[0, 1].plot(wall, clean, "o-", color=color, label=f"{label}: clean")
        for key, where, alpha in (("bc_teacher", "on D_teacher", 1.0), ("bc_student", "on D_student", 0.6)):
            bits, bc, _, _ = pooled(runs, key)
            ax[1, 0].plot(bits, bc, color=color, alpha=alpha, label=f"{label}: {where}")
        vits, val, _, _ = pooled(runs, "val")
        if vits:
            ax[1, 1].plot(vits, val, color=color, label=label)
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
