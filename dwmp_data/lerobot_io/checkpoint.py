"""Durable writing: lerobot's parquet files get their footers only at ``finalize()``, so a process
killed mid-write leaves an unreadable dataset. The writer therefore *checkpoints* (finalize +
resume) every ``checkpoint_s`` seconds and records the checkpoint's file list here;
:func:`recover` rolls a killed dataset back to its last checkpoint.

A checkpoint is one atomic step: the copies of the metadata lerobot rewrites go into a new,
versioned snapshot directory (fsynced), and only then is the record naming that snapshot and the
file list renamed into place (fsynced, with its directory); older snapshots are removed after. A
kill at any point leaves either the old record with its own, intact snapshot or the new record with
its own: never a record of one state beside the metadata of another."""

from __future__ import annotations

import json
import os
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


def _fault(step: str) -> None:
    """Fault-injection point between the steps of :func:`write_checkpoint` (tests make it raise)."""


def _fsync(p: Path) -> None:
    fd = os.open(p, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def write_checkpoint(path: Path) -> None:
    """Record the finalized state: every file and its size, plus copies of the files lerobot rewrites."""
    root = path / SNAPSHOT_DIR
    name = str(time.time_ns())
    tmp = root / f"{name}.tmp"
    tmp.mkdir(parents=True)
    for rel in _SNAPSHOT:
        if (path / rel).exists():
            shutil.copy2(path / rel, tmp / Path(rel).name)
            _fsync(tmp / Path(rel).name)
    _fault("snapshot copied")
    tmp.replace(root / name)
    _fsync(root)
    _fault("snapshot committed")
    record = {"files": _all_files(path), "time": time.time(), "snapshot": name}
    part = path / (CHECKPOINT_FILE + ".part")
    with open(part, "w") as f:
        f.write(json.dumps(record, sort_keys=True))
        f.flush()
        os.fsync(f.fileno())
    _fault("record written")
    part.replace(path / CHECKPOINT_FILE)  # the commit point
    _fsync(part.parent)
    _fault("record committed")
    _drop_other_snapshots(path, name)


def clear_checkpoint(path: Path) -> None:
    """Remove the record and its snapshots from a finalized dataset: files stock tools do not expect
    (and would drop anyway). A writer that resumes the dataset records a fresh checkpoint first."""
    shutil.rmtree(path / SNAPSHOT_DIR, ignore_errors=True)
    (path / CHECKPOINT_FILE).unlink(missing_ok=True)
    (path / (CHECKPOINT_FILE + ".part")).unlink(missing_ok=True)


def _snapshot_of(path: Path, record: dict) -> Path:
    """The snapshot directory a record names (datasets from before versioned snapshots: the root)."""
    name = record.get("snapshot")
    return path / SNAPSHOT_DIR / name if name else path / SNAPSHOT_DIR


def _drop_other_snapshots(path: Path, keep: str | None) -> None:
    """Remove every snapshot but ``keep`` (None: a record from before versioned snapshots, whose
    copies lie loose in the root and stay)."""
    root = path / SNAPSHOT_DIR
    if not root.is_dir():
        return
    for p in root.iterdir():
        if p.is_dir() and p.name != keep:
            shutil.rmtree(p)
        elif p.is_file() and keep is not None:
            p.unlink()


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
    record = json.loads(ck.read_text())
    files, snapshot = record["files"], _snapshot_of(path, record)
    removed = 0
    for rel, size in sorted(_all_files(path).items()):
        if rel not in files:
            (path / rel).unlink()
            removed += 1
        elif size != files[rel] and rel not in _SNAPSHOT:
            raise DatasetError(f"{path}/{rel} changed after the last checkpoint; cannot recover safely")
    for rel in _SNAPSHOT:
        saved = snapshot / Path(rel).name
        if saved.exists():
            shutil.copy2(saved, path / rel)
    shutil.rmtree(path / "images", ignore_errors=True)
    _drop_other_snapshots(path, record.get("snapshot"))  # a newer one whose record never landed
    missing = [rel for rel in files if not (path / rel).exists()]
    if missing:
        raise DatasetError(f"{path}: {len(missing)} checkpointed file(s) are gone (e.g. {missing[0]})")
    log(f"recovered {path} to its last checkpoint ({removed} unfinished file(s) removed)")
    return removed
