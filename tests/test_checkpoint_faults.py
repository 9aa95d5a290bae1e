"""Issue 14 item 2: a kill at every step of the writer's checkpoint leaves a dataset that --resume
recovers to a consistent state stock lerobot loads. Faults are injected at each step, not by chance."""

from __future__ import annotations

import gc
import json

import pytest

from dwmp_data.dataset_check import validate
from dwmp_data.errors import DatasetError
from dwmp_data.lerobot_io import EpisodeWriter, _lerobot, episode_table
from dwmp_data.lerobot_io import checkpoint as ckmod
from dwmp_data.sampler import read_dataset_episodes

STEPS = ("snapshot copied", "snapshot committed", "record written", "record committed")


class Killed(BaseException):
    """Stands for SIGKILL: nothing after it runs (not even the writer's cleanup)."""


@pytest.fixture(scope="module")
def episodes(tiny_dataset, tmp_path_factory):
    return read_dataset_episodes(tiny_dataset, [0, 1, 2], cache_dir=tmp_path_factory.mktemp("frames"))


@pytest.mark.parametrize("step", ["finalize", *STEPS])
def test_a_kill_at_any_step_of_the_checkpoint_recovers_to_one_consistent_state(step, episodes, tmp_path, monkeypatch):
    path = tmp_path / "local" / "ds"
    w = EpisodeWriter(path, "local/ds", checkpoint_s=1e9, log=lambda *_: None)
    w.write(episodes[0])
    w.checkpoint()  # episode 0 is durable
    w.write(episodes[1])

    def fault(at):
        if at == step:
            raise Killed(at)

    monkeypatch.setattr(ckmod, "_fault", fault)
    if step == "finalize":
        real = w.ds.finalize

        def finalize_then_die():
            real()
            raise Killed("after finalize")

        monkeypatch.setattr(w.ds, "finalize", finalize_then_die)
    with pytest.raises(Killed):
        w.checkpoint()
    monkeypatch.undo()
    del w  # the process is gone: its lock goes with it
    gc.collect()

    w = EpisodeWriter(path, "local/ds", "resume", log=lambda *_: None)  # recovery, as --resume runs it
    held = w.total_episodes
    w.write(episodes[2])
    w.close()
    committed = STEPS.index(step) >= STEPS.index("record committed") if step in STEPS else False
    assert held == (2 if committed else 1), (step, held)
    assert validate(path) == []
    ds = _lerobot()("local/ds", root=path, video_backend="pyav")  # stock lerobot loads every frame
    assert ds.num_episodes == held + 1 and len(ds) == sum(len(e) for e in episodes[:held] + [episodes[2]])
    assert [r["plan_index"] for r in episode_table(path)] == [e.meta.plan_index for e in [*episodes[:held], episodes[2]]]
    # Finished: no dwmp files left in it (item 7), and it still resumes (a fresh checkpoint first).
    assert not (path / ckmod.CHECKPOINT_FILE).exists() and not (path / ckmod.SNAPSHOT_DIR).exists()
    w = EpisodeWriter(path, "local/ds", "resume", log=lambda *_: None)
    record = json.loads((path / ckmod.CHECKPOINT_FILE).read_text())
    assert sorted(p.name for p in (path / ckmod.SNAPSHOT_DIR).iterdir()) == [record["snapshot"]]  # one snapshot
    w.close()
    assert validate(path) == []


def test_a_full_disk_mid_episode_leaves_no_images_and_resumes(episodes, tmp_path, monkeypatch):
    """Issue 14 item 6: collect on a full disk left images/ behind (keeping the disk full)."""
    import errno

    path = tmp_path / "local" / "ds"
    w = EpisodeWriter(path, "local/ds", checkpoint_s=1e9, log=lambda *_: None)
    w.write(episodes[0])
    w.checkpoint()

    def full(*_a, **_k):
        (path / "images" / "observation.images.depth").mkdir(parents=True, exist_ok=True)
        (path / "images" / "observation.images.depth" / "frame.png").write_bytes(b"x" * 1000)
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(w.ds, "save_episode", full)
    with pytest.raises(DatasetError, match=r"No space left on device.*run the same command with --resume"):
        w.write(episodes[1])  # one line for the user, not an OSError traceback
    monkeypatch.setattr(w.ds, "finalize", full)
    with pytest.raises(OSError, match="No space left"):
        w.close()
    assert not (path / "images").exists() and not w.lock.held
    monkeypatch.undo()
    w = EpisodeWriter(path, "local/ds", "resume", log=lambda *_: None)
    assert w.total_episodes == 1
    w.close()
    assert validate(path) == []
