"""Durable writing: lerobot's parquet files get their footers only at ``finalize()``, so a process
killed mid-write leaves an unreadable dataset. The writer therefore *checkpoints* (finalize +
resume) every ``checkpoint_s`` seconds and records the checkpoint's file list here;
:func:`recover` rolls a killed dataset back to its last checkpoint."""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path

from dwmp_data.errors import DatasetError

CHECKPOINT_FILE = "meta/dwmp_checkpoint.json"
SNAPSHOT_DIR = "meta/dwmp_checkpoint"
_SNAPSHOT = ("meta/info.json", "meta/stats.json", "meta/tasks.parquet")


def _all_files(path: Path) -> dict[str, int]:
    out = {}
    for p in path.rglob("*"):
        if p.is_file():
            rel = p.relative_to(path).as_posix()
            if rel == CHECKPOINT_FILE or rel.startswith(SNAPSHOT_DIR + "/") or rel.startswith("images/"):
                continue
            out[rel] = p.stat().st_size
    return out


def write_checkpoint(path: Path) -> None:
    """Record the finalized state: every file and its size, plus copies of the files lerobot rewrites."""
    snap = path / SNAPSHOT_DIR
    tmp = path / (SNAPSHOT_DIR + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    for rel in _SNAPSHOT:
        if (path / rel).exists():
            shutil.copy2(path / rel, tmp / Path(rel).name)
    shutil.rmtree(snap, ignore_errors=True)
    tmp.replace(snap)
    record = {"files": _all_files(path), "time": time.time()}
    part = path / (CHECKPOINT_FILE + ".part")
    part.write_text(json.dumps(record, sort_keys=True))
    part.replace(path / CHECKPOINT_FILE)


def needs_recovery(path: Path) -> bool:
    ck = path / CHECKPOINT_FILE
    if not ck.exists():
        return False
    files = json.loads(ck.read_text())["files"]
    return _all_files(path) != files or (path / "images").exists()


def recover(path: Path, log=print) -> int:
    """Roll a dataset whose writer was killed back to its last checkpoint; returns files removed."""
    ck = path / CHECKPOINT_FILE
    if not ck.exists():
        raise DatasetError(f"{path} has no dwmp checkpoint; it was not written by dwmp collect")
    files = json.loads(ck.read_text())["files"]
    removed = 0
    for rel, size in sorted(_all_files(path).items()):
        if rel not in files:
            (path / rel).unlink()
            removed += 1
        elif size != files[rel] and rel not in _SNAPSHOT:
            raise DatasetError(f"{path}/{rel} changed after the last checkpoint; cannot recover safely")
    for rel in _SNAPSHOT:
        saved = path / SNAPSHOT_DIR / Path(rel).name
        if saved.exists():
            shutil.copy2(saved, path / rel)
    shutil.rmtree(path / "images", ignore_errors=True)
    missing = [rel for rel in files if not (path / rel).exists()]
    if missing:
        raise DatasetError(f"{path}: {len(missing)} checkpointed file(s) are gone (e.g. {missing[0]})")
    log(f"recovered {path} to its last checkpoint ({removed} unfinished file(s) removed)")
    return removed
