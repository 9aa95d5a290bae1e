"""How far collection may run ahead of its writer: ``collect.AHEAD`` A/B, each run cold.

Every run is a fresh process (as `dwmp collect` is): its collect pays lerobot's import (~3 s) while
the workers already simulate, and a small bound may stall them there. The sim-only loop runs first
in the same process as the baseline. Prints one line per run.

    python benchmarks/collect_ahead.py [--episodes 16] [--aheads 2,8,1000] [--rounds 2]
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from cli.policies import policy_factory
from dwmp_data import collect
from dwmp_data.sim.env import EnvConfig


def one_run(ahead: int, episodes: int) -> str:
    collect.AHEAD = ahead
    plan = collect.CollectPlan(("ceil", "bar", "narrow", "mbar", "mceilbar"), "seen", 0)
    factory, cfg = policy_factory("teacher", "all"), EnvConfig()
    tmp = Path(tempfile.mkdtemp(prefix="dwmp-ahead-"))
    try:
        t0 = time.perf_counter()
        frames = sum(len(e) for e in collect.run_plan(plan.items(0, episodes), factory, cfg, 1))
        sim = frames / (time.perf_counter() - t0)
        t0 = time.perf_counter()
        res = collect.collect_to_dataset(plan, episodes, factory, cfg, 1, tmp / "local" / "b", "local/b", log=lambda *_: None)
        col = res.frames / (time.perf_counter() - t0)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return f"AHEAD {ahead:>4}: sim only {sim:,.0f} frames/s, collect {col:,.0f} frames/s, ratio {col / sim:.2f}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--episodes", type=int, default=16)
    ap.add_argument("--aheads", default="2,8,1000")
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--one", type=int, default=None, help=argparse.SUPPRESS)  # a single run, in a child process
    args = ap.parse_args()
    if args.one is not None:
        print(one_run(args.one, args.episodes), flush=True)
        return
    for rnd in range(args.rounds):
        for ahead in (int(a) for a in args.aheads.split(",")):
            cmd = [sys.executable, __file__, "--one", str(ahead), "--episodes", str(args.episodes)]
            line = subprocess.run(cmd, capture_output=True, text=True, check=True).stdout.strip().splitlines()[-1]
            print(f"round {rnd} {line}", flush=True)


if __name__ == "__main__":
    main()
