"""Window sampler vs stock LeRobotDataset(delta_timestamps), and memory on a large dataset.

Builds (once, under --work) a dataset of at least --frames frames in the real format: real
teacher episodes simulated once, then written again and again through dwmp's LeRobot writer
with new plan indices. Then times 32-step windows with depth from the sampler and from stock
lerobot on the same dataset, and reports the sampler's resident anonymous memory (the frame
cache is file-backed, so it is not held in RAM). Writes benchmarks/results/sampler_speed.json
(the source of RESULTS.md's table).

    python benchmarks/sampler_speed.py [--frames 500000] [--work /tmp/dwmp-sampler-bench]
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import time
from pathlib import Path

import _record
import numpy as np

from dwmp_data.features import MODEL_KEYS as KEYS

#: Issue 3's target: sampler windows/s over stock lerobot's.
TARGET_RATIO = 100.0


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
    _record.add_results_arg(ap, "sampler_speed")
    args = ap.parse_args()
    clock = _record.start()
    os.environ.setdefault("HF_HOME", str(args.work / "hf"))
    path = args.work / "local" / "big"
    built = not (path / "meta" / "info.json").exists()
    if built:
        t0 = time.perf_counter()
        build(path, args.frames)
        build_s = time.perf_counter() - t0
    from dwmp_data.lerobot_io import _lerobot
    from dwmp_data.sampler import FrameStore, WindowSampler

    t0 = time.perf_counter()
    store = FrameStore.open(path, cache_dir=args.work / "frames")
    cache_s = time.perf_counter() - t0
    print(f"frame cache ready in {cache_s:.1f} s; dataset {store.episodes[-1]['to']} frames, {len(store.episodes)} episodes")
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
    stock = _lerobot()(
        "local/big", root=path, video_backend="pyav", delta_timestamps={k: [i / 50 for i in range(32)] for k in KEYS}
    )
    stock_open_s = time.perf_counter() - t0
    print(f"stock LeRobotDataset opened in {stock_open_s:.1f} s")
    rng = np.random.default_rng(0)
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < args.seconds:
        stock[int(rng.integers(len(stock)))]
        n += 1
    slow = n / (time.perf_counter() - t0)
    print(f"stock  : {slow:,.1f} windows/s")
    print(f"ratio  : {fast / slow:,.0f}x   (target >= {TARGET_RATIO:g}x)")
    _record.write(
        args.results,
        "sampler_speed",
        args,
        {
            "frames": int(store.episodes[-1]["to"]),
            "episodes": len(store.episodes),
            "dataset_build_s": build_s if built else None,  # None: the dataset was already under --work
            "frame_cache_s": cache_s,
            "seq_len": 32,
            "batch": 32,
            "sampler_windows_per_s": fast,
            "rss_anon_mb": base_rss,
            "rss_anon_peak_mb": peak,
            "stock_open_s": stock_open_s,
            "stock_windows_per_s": slow,
            "ratio": fast / slow,
            "target_ratio": TARGET_RATIO,
        },
        clock,
    )


if __name__ == "__main__":
    main()
