"""Where a benchmark's numbers go: ``benchmarks/results/<name>.json``, with how and where they were
measured, so that ``benchmarks/report.py`` renders RESULTS.md's tables from the run itself and a
table can never disagree with the run it claims to show.

Each script calls :func:`add_results_arg` on its parser, :func:`start` before measuring and
:func:`write` at the end. Nothing here imports a heavy library (of the project, only
:mod:`dwmp_data.provenance`, the standard library's git call that run dirs record too).
"""

from __future__ import annotations

import contextlib
import datetime
import importlib.metadata
import json
import math
import os
import platform
import shlex
import sys
import time
from pathlib import Path

BENCH_DIR = Path(__file__).resolve().parent
REPO = BENCH_DIR.parent
RESULTS_DIR = BENCH_DIR / "results"
#: Libraries whose version can move a number; recorded when installed.
PACKAGES = ("mujoco", "onnxruntime", "torch", "numpy", "lerobot", "datasets", "rerun-sdk", "mcap", "mcap-ros2-support")


def int_list(text: str, option: str) -> list[int]:
    """A comma-separated list of integers from the command line, or one message naming the option."""
    try:
        return [int(i) for i in text.split(",")]
    except ValueError:
        raise SystemExit(f"{option} takes comma-separated integers, got {text!r}") from None


def add_results_arg(ap, name: str) -> None:
    ap.add_argument(
        "--results",
        type=Path,
        default=RESULTS_DIR / f"{name}.json",
        help=f"where to write the JSON result (default benchmarks/results/{name}.json; "
        "a region <!-- generated:STEM --> in RESULTS.md shows results/STEM.json)",
    )


def _rel(p: str) -> str:
    """A path relative to the repository when it is inside it (how a reader would type it)."""
    try:
        return str(Path(os.path.abspath(p)).relative_to(REPO))
    except ValueError:
        return p


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def _memory_gb() -> float | None:
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal:"):
                return round(int(line.split()[1]) / 2**20, 1)
    except OSError:
        pass
    return None


def _git() -> dict:
    from dwmp_data.provenance import code_identity  # stdlib only: no heavy import

    code = code_identity()
    return {"commit": code["commit"], "dirty": code["dirty"]}


def _load() -> list[float]:
    return [round(x, 2) for x in os.getloadavg()]


def start() -> dict:
    """Call before measuring: the clock and the machine's load at the start (a loaded machine
    explains a slow run)."""
    return {"t0": time.perf_counter(), "load_start": _load()}


def _clean(x):
    """JSON-safe: paths as text, tuples as lists, non-finite floats as null, int keys as text."""
    if isinstance(x, dict):
        return {str(k): _clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_clean(v) for v in x]
    if isinstance(x, Path):
        return str(x)
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if hasattr(x, "item") and callable(x.item):  # numpy scalars
        return _clean(x.item())
    return x


def write(path: Path, benchmark: str, args, results: dict, clock: dict) -> dict:
    """Write ``results`` with the command line, arguments, date, machine, library versions and
    commit to ``path``; returns the record written."""
    versions = {"python": platform.python_version()}
    for name in PACKAGES:
        with contextlib.suppress(importlib.metadata.PackageNotFoundError):
            versions[name] = importlib.metadata.version(name)
    affinity = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    record = {
        "benchmark": benchmark,
        "command": shlex.join([_rel(sys.executable), _rel(sys.argv[0]), *sys.argv[1:]]),
        "args": vars(args) if args is not None else {},
        "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "wall_s": round(time.perf_counter() - clock["t0"], 1),
        "machine": {
            "cpu": _cpu_model(),
            "cpus": os.cpu_count(),
            "cpus_usable": affinity,
            "memory_gb": _memory_gb(),
            "os": platform.platform(),
            "load_avg_start": clock["load_start"],
            "load_avg_end": _load(),
        },
        "versions": versions,
        "git": _git(),
        "results": results,
    }
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    record = _clean(record)
    path.write_text(json.dumps(record, indent=2) + "\n")
    print(f"results written to {_rel(str(path))} ({record['wall_s']:.0f} s)")
    return record
