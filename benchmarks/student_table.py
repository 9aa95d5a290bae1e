"""Table III from every ``student_eval.py`` run: the teacher and each representation side by side,
runs of the same name averaged as seeds.

A session trains a few students and evaluates them (``student_eval.py --results
benchmarks/results/student_eval_<tag>.json``); the runs themselves do not outlive the machine, their
evaluations do. This merges them, after checking that they can be put in one table: the same scenes
(episodes, scene seed, difficulty, time limit) and the same teacher row (the scenes and the simulator
unchanged), and, for runs averaged as seeds of one name, the same teacher data and training setup
with distinct seeds. Nothing is re-run.

    python benchmarks/student_table.py [--eval benchmarks/results/student_eval.json ...]
    python benchmarks/student_table.py --eval benchmarks/results/table3_*.json --results benchmarks/results/table3.json
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from pathlib import Path

import _record

#: What makes two evaluations comparable: student_eval.py's scene arguments.
SCENE_ARGS = ("episodes", "seed", "difficulty", "max_episode_s")
METRICS = ("clean_success", "success")


class TableError(Exception):
    """The evaluations cannot share one table; the message says which and why."""


def load(paths: list[Path]) -> list[tuple[Path, dict]]:
    out = []
    for p in paths:
        rec = json.loads(p.read_text())
        if rec.get("benchmark") != "student_eval":
            raise TableError(f"{p} is a {rec.get('benchmark')!r} result, not student_eval.py's")
        out.append((p, rec))
    if not out:
        raise TableError("no student_eval results to merge (run benchmarks/student_eval.py first)")
    return out


def merge(evals: list[tuple[Path, dict]]) -> dict:
    (p0, r0), rest = evals[0], evals[1:]
    scenes = {k: r0["args"][k] for k in SCENE_ARGS}
    fams = r0["results"]["families"]
    teacher = r0["results"]["rows"]["teacher"]
    for p, r in rest:
        other = {k: r["args"][k] for k in SCENE_ARGS}
        if other != scenes or r["results"]["families"] != fams:
            raise TableError(f"{p} was evaluated on other scenes ({other}) than {p0} ({scenes})")
        if r["results"]["rows"]["teacher"] != teacher:
            raise TableError(f"{p}'s teacher row differs from {p0}'s on the same scenes: the scenes or the simulator changed")
    runs: dict[str, list[dict]] = {}
    for p, r in evals:
        res = r["results"]
        for name, tab in res["rows"].items():
            if name == "teacher":
                continue
            info = res.get("runs", {}).get(name)  # absent in evaluations made before it was recorded
            runs.setdefault(name, []).append(
                {"table": tab, "info": info, "source": _record._rel(str(p)), "policy": res["policies"][name]}
            )
    rows = {}
    for name, rs in runs.items():
        known = [x["info"] for x in rs if x["info"] is not None]
        if len(rs) > 1:
            if len(known) < len(rs):
                raise TableError(f"{name}: {len(rs)} runs, not all with their training setup recorded; re-evaluate them")
            for x in known[1:]:
                for k in ("teacher_dataset", "setup", "representation", "iterations_run"):
                    if x.get(k) != known[0].get(k):
                        raise TableError(
                            f"{name}: runs {known[0]['run']} and {x['run']} differ in {k}; give them different names"
                        )
            seeds = [x["seed"] for x in known]
            if len(set(seeds)) < len(seeds):
                raise TableError(f"{name}: two runs with seed {max(seeds, key=seeds.count)}; one of them is evaluated twice")
        rows[name] = {
            "n": len(rs),
            "seeds": [x["info"]["seed"] if x["info"] else None for x in rs],
            "mean": {
                s: {f: {m: statistics.fmean(x["table"][s][f][m] for x in rs) for m in METRICS} for f in fams} for s in teacher
            },
            "range": {
                s: {
                    f: [min(x["table"][s][f]["clean_success"] for x in rs), max(x["table"][s][f]["clean_success"] for x in rs)]
                    for f in fams
                }
                for s in teacher
            },
            "runs": [{"source": x["source"], "policy": x["policy"]} for x in rs],
        }
    sources = [
        {"file": _record._rel(str(p)), "date": r["date"], "commit": (r.get("git") or {}).get("commit"), "command": r["command"]}
        for p, r in evals
    ]
    return {
        "families": fams,
        "episodes": scenes["episodes"],
        "scenes": scenes,
        "teacher": teacher,
        "rows": rows,
        "paper": r0["results"]["paper"],
        "sources": sources,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument(
        "--eval",
        type=Path,
        nargs="+",
        action="extend",
        default=None,
        help="student_eval.py results files (one or more, repeatable; default: every benchmarks/results/student_eval*.json)",
    )
    _record.add_results_arg(ap, "student_table")
    args = ap.parse_args()
    clock = _record.start()
    paths = args.eval or sorted(_record.RESULTS_DIR.glob("student_eval*.json"))
    try:
        merged = merge(load(paths))
    except TableError as e:
        sys.exit(f"error: {e}")
    for name, row in merged["rows"].items():
        print(f"{name:16s} {row['n']} run(s), seeds {row['seeds']}")
    _record.write(args.results, "student_table", args, merged, clock)


if __name__ == "__main__":
    main()
