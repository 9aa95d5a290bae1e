"""dwmp inspect episode speed: a real >= 1000-step episode inspected with a checkpoint and saved.

The episode is collected by the real simulator (the privileged teacher at exploration level 3 on
an unseen mceilbar scene: a slow, perturbed, successful crossing of three obstacles), the model
has the default sizes (``WorldModelConfig()``) pretrained briefly; then the command runs as a
user runs it, in a fresh process, first with a cold frame cache (the dataset is decoded once)
and then warm. Target: <= 10 s. Writes benchmarks/results/inspect_speed.json (the source of
RESULTS.md's table).

    python benchmarks/inspect_speed.py [--pretrain-steps 20] [--keep DIR]
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import _record

from cli.policies import policy_factory
from dwmp_data.collect import CollectPlan, collect_to_dataset
from dwmp_data.lerobot_io import episode_table
from dwmp_data.sim.env import EnvConfig

TARGET_S = 10.0
MIN_STEPS = 1000
#: (family, split, scene seed, exploration level): measured 1002 steps, success.
EPISODE = ("mceilbar", "unseen", 2, "3")


def collect(path: Path) -> tuple[int, str]:
    """One real episode of >= MIN_STEPS steps (the next seeds are tried if the simulator changed)."""
    family, split, seed, level = EPISODE
    for s in range(seed, seed + 20):
        shutil.rmtree(path, ignore_errors=True)
        collect_to_dataset(
            CollectPlan((family,), split, s),
            1,
            policy_factory("teacher", level),
            EnvConfig(),
            0,
            path,
            "local/inspect_bench",
            log=lambda *_: None,
        )
        row = episode_table(path)[0]
        if row["length"] >= MIN_STEPS:
            cmd = (
                f"dwmp collect --scenes {family} --split {split} --seed {s} --exploration {level} --episodes 1 "
                f"--workers 0 --repo-id local/{path.name}"
            )
            return row["length"], cmd
    raise RuntimeError(f"no {family}/{split} episode of >= {MIN_STEPS} steps in 20 seeds")


def inspect_cmd(data, run, rrd) -> list[str]:
    return [
        "dwmp",
        "inspect",
        "episode",
        "--dataset",
        str(data),
        "--episode",
        "0",
        "--checkpoint",
        str(run),
        "--context",
        "8",
        "--horizon",
        "32",
        "--save",
        str(rrd),
    ]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--pretrain-steps", type=int, default=20)
    ap.add_argument("--keep", type=Path, default=None, help="work here and keep the dataset, run and .rrd")
    ap.add_argument("--repeat", type=int, default=3, help="runs per cache state; the fastest is reported")
    _record.add_results_arg(ap, "inspect_speed")
    args = ap.parse_args()
    clock = _record.start()
    from dwmp_models.config import WorldModelConfig
    from dwmp_models.evaluate import EvalConfig
    from dwmp_models.pretrain import PretrainConfig, pretrain

    work = args.keep or Path(tempfile.mkdtemp(prefix="dwmp-inspect-bench-"))
    work.mkdir(parents=True, exist_ok=True)
    data, run, rrd = work / "datasets" / "local" / "inspect_bench", work / "run", work / "episode.rrd"
    try:
        t0 = time.perf_counter()
        steps, collect_cmd = collect(data)
        print(f"collected a {steps}-step episode in {time.perf_counter() - t0:.1f} s: {collect_cmd}")
        shutil.rmtree(run, ignore_errors=True)
        t0 = time.perf_counter()
        pretrain(
            data,
            run,
            WorldModelConfig(),
            PretrainConfig(steps=args.pretrain_steps, batch=8, seq_len=32, val_every=10**6, ckpt_every=10**6, val_fraction=0.0),
            EvalConfig(windows=4),
            log=lambda *_: None,
        )
        print(f"pretrained the default-size dwmp model for {args.pretrain_steps} steps in {time.perf_counter() - t0:.1f} s")

        cmd = inspect_cmd(data, run, rrd)
        results, walls = {}, {}
        env = dict(os.environ, HF_HUB_OFFLINE="1", DWMP_CACHE=str(work / "frame_cache"))
        for label in ("cold frame cache", "warm frame cache"):
            for _ in range(args.repeat):  # the best of N: the machine is shared, the noise one-sided
                if label.startswith("cold"):
                    shutil.rmtree(work / "frame_cache", ignore_errors=True)
                t0 = time.perf_counter()
                r = subprocess.run([sys.executable, "-m", "cli.main", *cmd[1:]], capture_output=True, text=True, env=env)
                wall = time.perf_counter() - t0
                if r.returncode != 0:
                    raise SystemExit(f"inspect failed ({r.returncode}):\n{r.stderr[-3000:]}")
                inner = re.search(r"in ([0-9.]+) s;", " ".join(r.stdout.split()))
                walls.setdefault(label, []).append(round(wall, 2))
                if label not in results or wall < results[label][0]:
                    results[label] = (wall, float(inner.group(1)) if inner else float("nan"))
        verify = subprocess.run(
            [str(Path(sys.executable).with_name("rerun")), "rrd", "verify", str(rrd)], capture_output=True, text=True
        )
        rrd_mb = rrd.stat().st_size / 2**20
        print(f"command: {' '.join(cmd)}")
        print(f"recording: {rrd_mb:.1f} MB, rerun rrd verify: {'ok' if verify.returncode == 0 else verify.stderr}")
        for label, (wall, inner) in results.items():
            ok = "ok" if wall <= TARGET_S else "OVER"
            print(
                f"{steps} steps, {label:16s}: {wall:5.2f} s wall, best of {args.repeat} {walls[label]} (process start to "
                f"exit; {inner:.2f} s inside the command)  target <= {TARGET_S:.0f} s: {ok}"
            )
        _record.write(
            args.results,
            "inspect_speed",
            args,
            {
                "steps": steps,
                "collect_command": collect_cmd,
                "inspect_command": " ".join(inspect_cmd("DATASET", "RUN", "episode.rrd")),
                "recording_mb": rrd_mb,
                "rrd_verify_ok": verify.returncode == 0,
                "repeat": args.repeat,
                "runs": {
                    label.split()[0]: {"wall_s": wall, "inner_s": inner, "walls_s": walls[label]}
                    for label, (wall, inner) in results.items()
                },
                "target_s": TARGET_S,
            },
            clock,
        )
    finally:
        if args.keep is None:
            shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
