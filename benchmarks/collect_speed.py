"""dwmp collect speed: writing vs the same simulation without writing, and 2 workers vs 1.

Every configuration runs the same plan (teacher, all exploration levels, depth on) in this one
process, so the ratios compare like with like on a noisy shared machine. Writes
benchmarks/results/collect_speed.json (the source of RESULTS.md's table).

    python benchmarks/collect_speed.py [--episodes 24]
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path

import _record

from cli.policies import policy_factory
from dwmp_data.collect import CollectPlan, collect_to_dataset, run_plan
from dwmp_data.sim.env import EnvConfig

#: Issue 3's targets: collect / simulation only with one worker, and two workers / one.
TARGET_WRITE_RATIO, TARGET_WORKER_RATIO = 0.8, 1.6


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--episodes", type=int, default=24)
    ap.add_argument("--scenes", default="ceil,bar,narrow,mbar,mceilbar")
    _record.add_results_arg(ap, "collect_speed")
    args = ap.parse_args()
    clock = _record.start()
    plan = CollectPlan(tuple(args.scenes.split(",")), "seen", 0)
    factory, cfg = policy_factory("teacher", "all"), EnvConfig()
    items = plan.items(0, args.episodes)
    tmp = Path(tempfile.mkdtemp(prefix="dwmp-bench-"))
    rates, per_workers = {}, {}
    try:
        for workers in (1, 2):
            t0 = time.perf_counter()
            frames = sum(len(ep) for ep in run_plan(items, factory, cfg, workers))
            rates[f"sim only, {workers} worker(s)"] = frames / (time.perf_counter() - t0)
            t0 = time.perf_counter()
            res = collect_to_dataset(
                plan, args.episodes, factory, cfg, workers, tmp / f"w{workers}" / "local" / "b", "local/b", log=lambda *_: None
            )
            dt = time.perf_counter() - t0
            rates[f"dwmp collect, {workers} worker(s)"] = res.frames / dt
            rates[f"  writer busy, {workers} worker(s)"] = res.sim_write_s / dt
            per_workers[workers] = {
                "sim_fps": rates[f"sim only, {workers} worker(s)"],
                "collect_fps": res.frames / dt,
                "writer_busy": res.sim_write_s / dt,
            }
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    print(f"plan: {args.episodes} episodes of {args.scenes}, {frames} frames")
    for k, v in rates.items():
        print(f"{k:34s}: {v:8.2f}" + (" (fraction of wall time)" if "busy" in k else " frames/s"))
    r1 = rates["dwmp collect, 1 worker(s)"] / rates["sim only, 1 worker(s)"]
    r2 = rates["dwmp collect, 2 worker(s)"] / rates["dwmp collect, 1 worker(s)"]
    print(f"collect / sim-only (1 worker)      : {r1:.2f}   (target >= {TARGET_WRITE_RATIO})")
    print(f"collect 2 workers / 1 worker       : {r2:.2f}   (target >= {TARGET_WORKER_RATIO})")
    _record.write(
        args.results,
        "collect_speed",
        args,
        {
            "episodes": args.episodes,
            "scenes": args.scenes,
            "frames": frames,
            "workers": per_workers,
            "collect_over_sim_1": r1,
            "collect_2_over_1": r2,
            "target_collect_over_sim_1": TARGET_WRITE_RATIO,
            "target_collect_2_over_1": TARGET_WORKER_RATIO,
        },
        clock,
    )


if __name__ == "__main__":
    main()
