"""What the bar search costs, and what its exact planning copy saves (issue 12).

Every bar scene is crossed by the searching teacher in each configuration, one right after the
other, so that the machine's load falls on all of them alike:
- ``follow + cut`` (the default): the planning copy is the world's exact state, so a clean future
  is carried out to its end while the world stays on it, and a future that touched is cut once it
  can no longer beat the best so far;
- ``follow``: the same without the cut (the same choices, only slower: the cut's saving);
- ``replan``: a search every ``replan`` steps whatever happens (the search as it was before follow
  and cut, now from the exact copy).
Depth is off (the search's cost is all simulation); the teacher acts alone, one core.

    python benchmarks/bar_search_cost.py [--episodes 4] [--split seen] [--families bar,mbar,mceilbar] \
        [--set horizon=450] [--set residual.after=0.4] [--configs "follow + cut"]
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import time

import _record

from cli.policies import teacher_config_of
from dwmp_data.errors import DwmpError
from dwmp_data.rollout import episode_seeds, run_episode
from dwmp_data.settings import with_overrides
from dwmp_data.sim.env import EnvConfig, G1ObstacleEnv
from dwmp_data.sim.scenes import make_scene, parse_families
from dwmp_data.spec import CONTROL_HZ
from dwmp_data.teachers.teacher import PrivilegedTeacher

#: Configuration name -> BarSearchConfig overrides.
CONFIGS = {"follow + cut": {}, "follow": {"cut": False}, "replan": {"follow": False, "cut": False}}
COUNTERS = ("searches", "futures", "simulated", "followed", "cut")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--episodes", type=int, default=4, help="scenes per family (teacher_eval.py's first ones)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--split", default="seen")
    ap.add_argument("--families", default="bar,mbar,mceilbar")
    ap.add_argument("--policy", default="teacher+bar_wip+search", help="a searching teacher spec")
    ap.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="PATH=VALUE",
        help="a teacher setting for every configuration: a BarSearchConfig name (horizon=450) or a dotted TeacherConfig "
        "path (residual.after=0.4, planner.crouch_lead=0.8)",
    )
    ap.add_argument("--configs", default=",".join(CONFIGS), help=f"comma-separated, of: {', '.join(CONFIGS)}")
    _record.add_results_arg(ap, "bar_search_cost")
    args = ap.parse_args()
    clock = _record.start()
    os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})  # one core
    base = teacher_config_of(args.policy)
    if base.bar_search is None:
        ap.error(f"--policy {args.policy!r} does not search (end it with +search)")
    search_names = {f.name for f in dataclasses.fields(base.bar_search)}
    paths = [f"bar_search.{p}" if p.partition("=")[0] in search_names else p for p in args.set]
    try:
        base = with_overrides(base, paths)
    except DwmpError as e:
        ap.error(str(e))
    names = [c.strip() for c in args.configs.split(",") if c.strip()]
    if not names or any(name not in CONFIGS for name in names):
        ap.error(f"--configs {args.configs!r}: choose from {', '.join(CONFIGS)}")
    configs = {name: CONFIGS[name] for name in names}
    env = G1ObstacleEnv(EnvConfig(render_depth=False))
    rows = {
        name: {"wall_s": 0.0, "steps": 0, "episodes": 0, "clean": 0, "clean_by_family": {}, **dict.fromkeys(COUNTERS, 0)}
        for name in configs
    }
    for fam in parse_families(args.families):
        for s in episode_seeds(args.seed, args.episodes):
            scene = make_scene(fam, args.split, s)
            for name, over in configs.items():
                teacher = PrivilegedTeacher(dataclasses.replace(base, bar_search=dataclasses.replace(base.bar_search, **over)))
                t0 = time.perf_counter()
                res = run_episode(env, teacher, scene, s)
                r = rows[name]
                r["wall_s"] += time.perf_counter() - t0
                r["steps"] += res.steps
                r["episodes"] += 1
                r["clean"] += int(res.clean_success)
                r["clean_by_family"][fam] = r["clean_by_family"].get(fam, 0) + int(res.clean_success)
                for k in COUNTERS:
                    r[k] += getattr(teacher.search, k)
            print(f"{fam} {s}: " + ", ".join(f"{n} {rows[n]['wall_s']:.1f} s" for n in configs), flush=True)
    ref = rows["replan"]["wall_s"] if "replan" in rows else None
    for name, r in rows.items():
        r["clean_success"] = r["clean"] / r["episodes"]
        r["speedup_vs_replan"] = ref / r["wall_s"] if ref else None
        r["real_time"] = r["steps"] / CONTROL_HZ / r["wall_s"]
        print(f"{name:14s} {r['wall_s']:7.1f} s  clean {r['clean_success']:.2f}  " + str(r))
    search = dataclasses.asdict(base.bar_search)
    _record.write(args.results, "bar_search_cost", args, {"rows": rows, "policy": args.policy, "search": search}, clock)


if __name__ == "__main__":
    main()
