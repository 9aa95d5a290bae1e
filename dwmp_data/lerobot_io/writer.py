"""The episode writer: :class:`EpisodeData` into a LeRobot dataset, through lerobot itself."""

from __future__ import annotations

import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dwmp_data.episodes import PHASES, EpisodeData
from dwmp_data.errors import DatasetError
from dwmp_data.features import META_COLUMNS, TEACHER_ACTION_KEY, dataset_columns, dataset_features
from dwmp_data.lerobot_io.checkpoint import CHECKPOINT_FILE, clear_checkpoint, needs_recovery, recover, write_checkpoint
from dwmp_data.lerobot_io.schema import ROBOT_TYPE, check_schema
from dwmp_data.locks import DirLock
from dwmp_data.sim.scenes import SCENE_VERSION
from dwmp_data.spec import CONTROL_HZ, DEPTH_SHAPE


@dataclass
class WriterStats:
    episodes: int = 0
    frames: int = 0
    write_s: float = 0.0
    checkpoints: int = 0


def _lerobot():
    """Import lerobot offline and quiet: no Hub access, no per-episode ``datasets`` progress bars,
    and no torchcodec warning (dwmp stores depth as images and reads videos with pyav)."""
    import logging

    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    logging.getLogger("lerobot.utils.import_utils").setLevel(logging.ERROR)
    import datasets

    datasets.disable_progress_bars()
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    return LeRobotDataset


def _fast_paths():
    """``lerobot_fast_paths`` looked up on the package at each write, so that swapping it there
    (tests/test_collect.py writes once with stock lerobot that way) reaches the writer."""
    import dwmp_data.lerobot_io as pkg

    return pkg.lerobot_fast_paths()


class EpisodeWriter:
    """Appends :class:`EpisodeData` to a LeRobot dataset, checkpointing as it goes.

    ``mode``: ``"create"`` (the directory must not exist), ``"resume"`` (it must exist with the
    same schema; a killed run is first rolled back to its last checkpoint).
    ``teacher_action``: the dataset stores the teacher's label of every step (``action.teacher``: a
    student dataset, or an exploring teacher's with ``dwmp collect --label``) and every episode
    written must carry them; None on resume takes the dataset's
    own choice, on create means False.
    """

    def __init__(
        self,
        path: Path,
        repo_id: str,
        mode: str = "create",
        checkpoint_s: float = 10.0,
        depth_shape: tuple[int, int] = DEPTH_SHAPE,
        log=print,
        lazy: bool = False,
        teacher_action: bool | None = None,
    ):
        """Checks (and crash recovery) happen here; ``lazy`` defers opening lerobot to
        :meth:`open` or the first write, so a caller can start work meanwhile."""
        self.path, self.repo_id, self.checkpoint_s, self.log = Path(path), repo_id, checkpoint_s, log
        self.depth_shape, self.mode = depth_shape, mode
        self.stats = WriterStats()
        self.ds, self._dirty = None, False
        if mode not in ("create", "resume"):
            raise ValueError(f"mode must be 'create' or 'resume', got {mode!r}")
        # Held until close (or the process's end): before the checks, since crash recovery deletes
        # the files a live writer would still be writing.
        self.lock = DirLock(self.path, "dataset").acquire()
        try:
            if mode == "create":
                if self.path.exists():
                    raise DatasetError(f"{self.path} already exists; pass --resume to continue it, or choose another --repo-id")
                self.teacher_action = bool(teacher_action)
            else:
                self.teacher_action = check_schema(self.path, depth_shape, teacher_action, appending=True)
                if needs_recovery(self.path):
                    recover(self.path, log)
            if not lazy:
                self.open()
        except BaseException:
            self.lock.release()
            raise

    def open(self) -> None:
        if self.ds is not None:
            return
        LeRobotDataset = _lerobot()
        if self.mode == "create":
            if self.path.exists():
                raise DatasetError(f"{self.path} appeared while this writer was starting; nothing was written to it")
            ds = LeRobotDataset.create(
                self.repo_id,
                fps=CONTROL_HZ,
                features=dataset_features(self.depth_shape, self.teacher_action),
                root=self.path,
                robot_type=ROBOT_TYPE,
                use_videos=False,
                video_backend="pyav",
            )
            ds.finalize()  # an empty but valid dataset: the first checkpoint
            write_checkpoint(self.path)
        elif not (self.path / CHECKPOINT_FILE).exists():
            write_checkpoint(self.path)  # a finished dataset (its checkpoint cleared at close): record it before appending
        self.ds = LeRobotDataset.resume(self.repo_id, root=self.path, video_backend="pyav")
        self._dirty = False
        self._last_ck = time.monotonic()

    @property
    def total_episodes(self) -> int:
        self.open()
        return self.ds.meta.total_episodes

    def write(self, ep: EpisodeData) -> None:
        self.open()
        t0 = time.perf_counter()
        m = ep.meta
        if m.phase not in PHASES:
            raise ValueError(f"unknown phase {m.phase!r}")
        if (ep.teacher_action is not None) != self.teacher_action:
            raise DatasetError(
                f"{self.path} {'stores' if self.teacher_action else 'has no'} teacher labels ({TEACHER_ACTION_KEY}), "
                f"but episode {m.plan_index} ({m.policy_id}, phase {m.phase}) is {'un' if ep.teacher_action is None else ''}labelled; "
                "write labelled episodes and unlabelled ones to separate datasets"
            )
        meta_values = {}
        for name, (dtype, field) in META_COLUMNS.items():
            v = SCENE_VERSION if field == "scene_version" else getattr(m, field)
            meta_values[name] = v if dtype == "string" else np.array([v], dtype=dtype)
        task = f"{m.family}: reach the target"
        columns = {f.key: f.frames(ep) for f in dataset_columns(self.teacher_action)}
        try:
            with _fast_paths():
                for t in range(len(ep)):
                    self.ds.add_frame({**{k: v[t] for k, v in columns.items()}, "task": task, **meta_values})
                self.ds.save_episode()
        except OSError as e:  # a full or vanished disk: the user's to fix, and nothing checkpointed is lost
            raise DatasetError(
                f"cannot write episode {m.plan_index} to {self.path} ({e.strerror or e}); the episodes up to its last "
                "checkpoint are kept: free the space and run the same command with --resume"
            ) from None
        self._dirty = True
        self.stats.episodes += 1
        self.stats.frames += len(ep)
        if time.monotonic() - self._last_ck >= self.checkpoint_s:
            self.checkpoint()
        self.stats.write_s += time.perf_counter() - t0

    def checkpoint(self) -> None:
        """Finalize (footers + metadata flushed), record the state, and reopen for appending."""
        if not self._dirty:
            return
        self.ds.finalize()
        write_checkpoint(self.path)
        self.ds = _lerobot().resume(self.repo_id, root=self.path, video_backend="pyav")
        self._dirty = False
        self._last_ck = time.monotonic()
        self.stats.checkpoints += 1

    def close(self) -> None:
        try:
            self.open()  # a lazy writer closed before its first episode still leaves a valid, empty dataset
            self.ds.finalize()
            clear_checkpoint(self.path)  # finished: only what stock lerobot writes stays
        finally:
            # Even when finalizing failed (a full disk): the frames' images are scratch, and --resume
            # rolls the rest back to the last checkpoint.
            shutil.rmtree(self.path / "images", ignore_errors=True)
            self.lock.release()
