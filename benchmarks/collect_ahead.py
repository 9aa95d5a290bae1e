"""How far collection may run ahead of its writer: ``collect.AHEAD`` A/B in one process.

The first collect of a process pays lerobot's import (~3 s) while the workers already simulate; a
small bound stalls them there. Later collects show the steady state. Prints one line per run.

    python benchmarks/collect_ahead.py [--episodes 16] [--aheads 2,8,1000] [--rounds 2]
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path

from cli.policies import policy_factory
from dwmp_data import collect
from dwmp_data.sim.env import EnvConfig


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--episodes", type=int, default=16)
    ap.add_argument("--aheads", default="2,8,1000")
    ap.add_argument("--rounds", type=int, default=2)
    args = ap.parse_args()
    plan = collect.CollectPlan(("ceil", "bar", "narrow", "mbar", "mceilbar"), "seen", 0)
    factory, cfg = policy_factory("teacher", "all"), EnvConfig()
    items = plan.items(0, args.episodes)
    tmp = Path(tempfile.mkdtemp(prefix="dwmp-ahead-"))
    try:
        for rnd in range(args.rounds):
            for ahead in (int(a) for a in args.aheads.split(",")):
                collect.AHEAD = ahead
                t0 = time.perf_counter()
                frames = sum(len(e) for e in collect.run_plan(items, factory, cfg, 1))
                sim = frames / (time.perf_counter() - t0)
                t0 = time.perf_counter()
                out = tmp / f"r{rnd}a{ahead}" / "local" / "b"
                res = collect.collect_to_dataset(plan, args.episodes, factory, cfg, 1, out, "local/b", log=lambda *_: None)
                col = res.frames / (time.perf_counter() - t0)
                print(
                    f"round {rnd} AHEAD {ahead:>4}: sim only {sim:,.0f} frames/s, collect {col:,.0f} frames/s, ratio {col / sim:.2f}"
                )
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
