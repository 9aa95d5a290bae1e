"""Window sampler vs stock LeRobotDataset(delta_timestamps), and memory on a large dataset.

Builds (once, under --work) a dataset of at least --frames frames in the real format: real
teacher episodes simulated once, then written again and again through dwmp's LeRobot writer
with new plan indices. Then times 32-step windows with depth from the sampler and from stock
lerobot on the same dataset, and reports the sampler's resident anonymous memory (the frame
cache is file-backed, so it is not held in RAM).

    python benchmarks/sampler_speed.py [--frames 500000] [--work /tmp/dwmp-sampler-bench]
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import time
from pathlib import Path

import numpy as np

KEYS = ("observation.state", "observation.target", "observation.depth", "action", "next.reward")


def rss_anon_mb() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("RssAnon:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def build(path: Path, frames: int) -> None:
    from cli.policies import policy_factory
    from dwmp_data.collect import CollectPlan, run_plan
    from dwmp_data.lerobot_io import EpisodeWriter
    from dwmp_data.sim.env import EnvConfig

    plan = CollectPlan(("ceil", "bar", "narrow", "mbar", "mceilbar"), "seen", 0)
    base = list(run_plan(plan.items(0, 40), policy_factory("teacher", "all"), EnvConfig(), 2))
    w = EpisodeWriter(path, "local/big", checkpoint_s=120, log=print)
    n, i, t0 = 0, 0, time.perf_counter()
    while n < frames:
        ep = base[i % len(base)]
        ep = dataclasses.replace(ep, meta=dataclasses.replace(ep.meta, plan_index=i))
        w.write(ep)
        n += len(ep)
        i += 1
        if i % 100 == 0:
            print(f"  {n} frames written ({n / (time.perf_counter() - t0):.0f} frames/s)", flush=True)
    w.close()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=500_000)
    ap.add_argument("--work", type=Path, default=Path("/tmp/dwmp-sampler-bench"))
    ap.add_argument("--seconds", type=float, default=10.0)
    args = ap.parse_args()
    os.environ.setdefault("HF_HOME", str(args.work / "hf"))
    path = args.work / "local" / "big"
    if not (path / "meta" / "info.json").exists():
        build(path, args.frames)
    from dwmp_data.lerobot_io import _lerobot
    from dwmp_data.sampler import FrameStore, WindowSampler

    t0 = time.perf_counter()
    store = FrameStore.open(path, cache_dir=args.work / "frames")
    print(f"frame cache ready in {time.perf_counter() - t0:.1f} s; dataset {store.episodes[-1]['to']} frames, "
          f"{len(store.episodes)} episodes")  # fmt: skip
    base_rss = rss_anon_mb()
    sampler = WindowSampler(store, 32, keys=KEYS, part="all")
    n, t0 = 0, time.perf_counter()
    peak = base_rss
    while time.perf_counter() - t0 < args.seconds:
        sampler.sample(32)
        n += 32
        peak = max(peak, rss_anon_mb())
    fast = n / (time.perf_counter() - t0)
    print(f"sampler: {fast:,.0f} windows/s (32 steps, batch 32); anonymous RSS {base_rss:.0f} MB -> peak {peak:.0f} MB")

    t0 = time.perf_counter()
    stock = _lerobot()("local/big", root=path, video_backend="pyav",
                       delta_timestamps={k: [i / 50 for i in range(32)] for k in KEYS})  # fmt: skip
    print(f"stock LeRobotDataset opened in {time.perf_counter() - t0:.1f} s")
    rng = np.random.default_rng(0)
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < args.seconds:
        stock[int(rng.integers(len(stock)))]
        n += 1
    slow = n / (time.perf_counter() - t0)
    print(f"stock  : {slow:,.1f} windows/s")
    print(f"ratio  : {fast / slow:,.0f}x   (target >= 100x)")


if __name__ == "__main__":
    main()
