"""Teacher success per family and difficulty, seen and unseen; prints a markdown table.

    python benchmarks/teacher_eval.py [--episodes 20] [--hard-episodes 10]
"""

from __future__ import annotations

import argparse
import time

from dwmp_data.rollout import evaluate, summarise
from dwmp_data.sim.env import EnvConfig
from dwmp_data.sim.scenes import FAMILIES
from dwmp_data.teachers.teacher import PrivilegedTeacher

#: Beyond the default: (family, difficulty, what it is).
HARD = [("ceil", 1.0, "1.0 m ceiling"), ("bar", 0.5, "shin bar, top 0.13 m"), ("bar", 1.0, "hard bar, top 0.18 m"),
        ("narrow", 0.5, "0.33 m slit"), ("narrow", 1.0, "0.25 m slit")]  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--hard-episodes", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    teacher, cfg = PrivilegedTeacher(), EnvConfig()
    rows, t0 = [], time.perf_counter()
    for split in ("seen", "unseen"):
        for fam, s in summarise(evaluate(teacher, list(FAMILIES), split, args.episodes, args.seed, 0.0, cfg)).items():
            rows.append((fam, split, "0 (default)", s))
    for fam, diff, what in HARD:
        s = summarise(evaluate(teacher, [fam], "seen", args.hard_episodes, args.seed, diff, cfg))[fam]
        rows.append((fam, "seen", f"{diff} ({what})", s))
    print("| family | split | difficulty | episodes | success | contact | fall | timeout | clean success |")
    print("|---|---|---|---|---|---|---|---|---|")
    for fam, split, diff, s in rows:
        print(f"| {fam} | {split} | {diff} | {s['episodes']} | {s['success']:.2f} | {s['contact']:.2f} | {s['fall']:.2f} "
              f"| {s['timeout']:.2f} | {s['clean_success']:.2f} |")  # fmt: skip
    print(f"\n({time.perf_counter() - t0:.0f} s)")


if __name__ == "__main__":
    main()
