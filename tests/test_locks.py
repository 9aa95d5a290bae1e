"""One writer at a time (issue 14): a dataset or run directory held by a live process is refused in
one line naming the holder; the lock of a dead process is gone with it."""

from __future__ import annotations

import os
import signal
import subprocess
import sys

import pytest
from test_collect import collect_cli

from dwmp_data.dataset_check import content_hash
from dwmp_data.locks import DirLock, LockedError, lock_path

HOLD = "import sys, time; from dwmp_data.locks import DirLock; lock = DirLock(sys.argv[1]).acquire(); print('held', flush=True); time.sleep(60)"


def _holder(path) -> subprocess.Popen:
    proc = subprocess.Popen([sys.executable, "-c", HOLD, str(path)], stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "held"
    return proc


def test_a_held_lock_is_refused_naming_its_holder_and_dies_with_it(tmp_path):
    target = tmp_path / "local" / "ds"
    proc = _holder(target)
    try:
        with pytest.raises(LockedError, match=rf"{target} is in use by pid {proc.pid} \("):
            DirLock(target).acquire()
    finally:
        proc.send_signal(signal.SIGKILL)  # no cleanup at all: the kernel drops the flock
        proc.wait()
    assert lock_path(target).exists()  # the stale file is still there ...
    with DirLock(target) as lock:  # ... and blocks nothing
        assert lock.held
    assert not target.exists()  # the lock lives beside the directory, never in it
    assert lock_path(target).name == ".ds.lock"


def test_collect_resume_refuses_a_dataset_another_writer_holds(tiny_dataset, tiny_hash):
    root = tiny_dataset.parent.parent
    proc = _holder(tiny_dataset)
    try:
        r = subprocess.run(collect_cli(root, "--resume", episodes=6), capture_output=True, text=True, timeout=300)
    finally:
        proc.kill()
        proc.wait()
    err = " ".join(r.stderr.split())
    assert r.returncode == 2 and f"is in use by pid {proc.pid}" in err and "Traceback" not in r.stderr, r.stderr[-2000:]
    assert content_hash(tiny_dataset) == tiny_hash  # no recovery ran, nothing appended


def test_pretrain_refuses_an_out_directory_in_use(tiny_dataset, tmp_path):
    from dwmp_models.config import PretrainConfig, WorldModelConfig
    from dwmp_models.pretrain import pretrain

    out = tmp_path / "run"
    # Another run holds it (here: another open file description in this process).
    with DirLock(out, "run"), pytest.raises(LockedError, match="is in use by pid"):
        pretrain(tiny_dataset, out, WorldModelConfig(), PretrainConfig(steps=1))
    assert not out.exists()
    with DirLock(out, "run") as lock:
        assert lock.held and os.path.exists(lock.path)
