"""Teacher success per family and difficulty, seen and unseen; prints a markdown table and writes
benchmarks/results/teacher_eval.json (the source of RESULTS.md's table).

Clean success (reached the target without touching an obstacle, the paper's count) is the headline;
success with contacts allowed is beside it, and the contact breakdown says which robot bodies touched
which obstacles. Contact does not end an episode here, so one run gives both rates.

    python benchmarks/teacher_eval.py [--episodes 20] [--hard-episodes 10] [--policy teacher+none]
        [--families bar,mbar,mceilbar]   # a subset: the same scenes per family as in the full run
        [--set residual.after=0.4]       # one TeacherConfig setting changed (repeatable)
"""

from __future__ import annotations

import argparse

import _record

from cli.policies import teacher_config_of
from dwmp_data.errors import DwmpError
from dwmp_data.rollout import contact_summary, evaluate, summarise
from dwmp_data.settings import with_overrides
from dwmp_data.sim.env import EnvConfig
from dwmp_data.sim.scenes import FAMILIES, parse_families
from dwmp_data.teachers.teacher import PrivilegedTeacher

#: Beyond the default: (family, difficulty, what it is).
HARD = [
    ("ceil", 1.0, "1.0 m ceiling"),
    ("bar", 0.5, "shin bar, top 0.13 m"),
    ("bar", 1.0, "hard bar, top 0.18 m"),
    ("narrow", 0.5, "0.33 m slit"),
    ("narrow", 1.0, "0.25 m slit"),
]
#: Issue 12's target: clean success on every family at the default difficulty, seen and unseen.
TARGET_SUCCESS = 0.9


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--hard-episodes", type=int, default=10, help="episodes per harder cell (0: none)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--policy", default="teacher", help="teacher spec (teacher+none: no bar residual)")
    ap.add_argument("--families", default=",".join(FAMILIES), help="comma-separated families (and their harder cells)")
    ap.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="PATH=VALUE",
        help="a TeacherConfig setting, dotted into its parts (planner.crouch_lead=0.8, residual.after=0.4, "
        "bar_search.horizon=450); repeatable",
    )
    _record.add_results_arg(ap, "teacher_eval")
    args = ap.parse_args()
    clock = _record.start()
    try:
        teacher = PrivilegedTeacher(with_overrides(teacher_config_of(args.policy), args.set))
    except DwmpError as e:
        ap.error(str(e))
    cfg = EnvConfig()
    families = parse_families(args.families)
    rows = []
    for split in ("seen", "unseen"):
        res = evaluate(teacher, families, split, args.episodes, args.seed, 0.0, cfg)
        touched = contact_summary(res)
        for fam, s in summarise(res).items():
            rows.append({"family": fam, "split": split, "difficulty": 0.0, "what": "default", **s, "contacts": touched[fam]})
    for fam, diff, what in (h for h in HARD if h[0] in families and args.hard_episodes > 0):
        res = evaluate(teacher, [fam], "seen", args.hard_episodes, args.seed, diff, cfg)
        s = summarise(res)[fam]
        rows.append(
            {"family": fam, "split": "seen", "difficulty": diff, "what": what, **s, "contacts": contact_summary(res)[fam]}
        )
    print("| family | split | difficulty | episodes | clean success | success (contacts allowed) | contact | fall | timeout |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['family']} | {r['split']} | {r['difficulty']:.1f} ({r['what']}) | {r['episodes']} | {r['clean_success']:.2f} "
            f"| {r['success']:.2f} | {r['contact']:.2f} | {r['fall']:.2f} | {r['timeout']:.2f} |"
        )
    extra = {"rows": rows, "target_success": TARGET_SUCCESS, "policy_id": teacher.policy_id}
    _record.write(args.results, "teacher_eval", args, extra, clock)


if __name__ == "__main__":
    main()
