"""LeRobot v3 datasets: the schema derived from the wire format, and a durable episode writer.

Everything is written through ``lerobot`` itself (``LeRobotDataset.create`` / ``resume`` /
``add_frame`` / ``save_episode`` / ``finalize``), so stock tools read the result with no dwmp
code. Measured choices (lerobot 0.6.1, see benchmarks/RESULTS.md):

- Depth is a uint16 millimetre *image* feature flagged ``is_depth_map``: lossless to 1 mm,
  shown as a depth image by ``lerobot-dataset-viz`` and streamed by Rerun's LeRobot reader.
- Episode metadata (family, split, seed, outcome, ...) is stored as per-frame ``episode.*``
  columns, constant within an episode: of the options lerobot offers, only data columns survive
  ``lerobot-edit-dataset`` delete, split *and* merge. The scene itself is regenerated exactly
  from (family, split, seed, difficulty, scene version), and its primitives are in every frame's
  ``observation.privileged``.
- Durability: lerobot's parquet files get their footers only at ``finalize()``, so a process
  killed mid-write leaves an unreadable dataset. The writer therefore *checkpoints* (finalize +
  resume) every ``checkpoint_s`` seconds and records the checkpoint's file list; ``recover()``
  rolls a killed dataset back to its last checkpoint. Ctrl-C / SIGTERM never interrupt a write:
  collection stops after the episode in progress and finalizes (``dwmp_data.signals``).
- lerobot embeds image bytes with a per-row ``datasets.map`` (~1 ms per frame, more than the
  physics); :func:`batched_image_embedding` runs the same ``embed_table_storage`` per batch
  instead. The data and schema written are identical (tested); only the ``datasets`` cache
  fingerprint recorded in the parquet footer differs.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from dwmp_data.episodes import PHASES, EpisodeData, EpisodeMeta
from dwmp_data.sim.scenes import SCENE_VERSION
from dwmp_data.spec import ACTION, CONTROL_HZ, DEPTH_SHAPE, PRIVILEGED, STATE, TARGET

DEPTH_KEY = "observation.depth"
ROBOT_TYPE = "unitree_g1_29dof"
CHECKPOINT_FILE = "meta/dwmp_checkpoint.json"
SNAPSHOT_DIR = "meta/dwmp_checkpoint"
#: Per-frame episode metadata columns: name -> (dtype, EpisodeMeta field).
META_COLUMNS: dict[str, tuple[str, str]] = {
    "episode.plan_index": ("int64", "plan_index"),
    "episode.family": ("string", "family"),
    "episode.split": ("string", "split"),
    "episode.seed": ("int64", "seed"),
    "episode.difficulty": ("float32", "difficulty"),
    "episode.scene_version": ("int64", "scene_version"),
    "episode.outcome": ("string", "outcome"),
    "episode.policy_id": ("string", "policy_id"),
    "episode.phase": ("string", "phase"),
    "episode.exploration": ("int64", "exploration"),
    "episode.contact_steps": ("int64", "contact_steps"),
}


class DatasetError(ValueError):
    """A dataset is missing, of another schema, or damaged; the message says which and how."""


def _vec(layout) -> dict:
    return {"dtype": "float32", "shape": (layout.size,), "names": layout.names}


def dataset_features(depth_shape: tuple[int, int] = DEPTH_SHAPE) -> dict:
    """The LeRobot feature spec of a dwmp dataset, derived from the wire format."""
    h, w = depth_shape
    feats = {
        "observation.state": _vec(STATE),
        "observation.target": _vec(TARGET),
        DEPTH_KEY: {"dtype": "image", "shape": (h, w, 1), "names": ["height", "width", "channels"],
                    "info": {"is_depth_map": True, "depth_unit": "mm"}},  # fmt: skip
        "observation.privileged": _vec(PRIVILEGED),
        "action": _vec(ACTION),
        "next.reward": {"dtype": "float32", "shape": (1,), "names": None},
        "next.done": {"dtype": "bool", "shape": (1,), "names": None},
        "next.success": {"dtype": "bool", "shape": (1,), "names": None},
    }
    for name, (dtype, _) in META_COLUMNS.items():
        feats[name] = {"dtype": dtype, "shape": (1,), "names": None}
    return feats


def dataset_dir(root: Path | str, repo_id: str) -> Path:
    if repo_id.count("/") != 1 or any(not p or p in (".", "..") for p in repo_id.split("/")):
        raise DatasetError(f"repo id must look like 'owner/name', got {repo_id!r}")
    return Path(root) / repo_id


def _schema_signature(features: dict) -> dict:
    """What must match for episodes to be appended: names, dtypes, shapes, slot labels."""
    keep = {}
    for k, v in features.items():
        if k in ("timestamp", "frame_index", "episode_index", "index", "task_index"):
            continue
        keep[k] = {"dtype": v["dtype"], "shape": list(v["shape"]), "names": v.get("names")}
    return keep


def read_info(path: Path) -> dict:
    info_path = Path(path) / "meta" / "info.json"
    if not info_path.exists():
        raise DatasetError(f"{path} is not a LeRobot dataset (no meta/info.json)")
    try:
        return json.loads(info_path.read_text())
    except json.JSONDecodeError as e:
        raise DatasetError(f"{info_path} is corrupt ({e})") from e


def check_schema(path: Path, depth_shape: tuple[int, int] = DEPTH_SHAPE) -> None:
    """Raise DatasetError listing the differences if ``path`` is not a dwmp dataset of this schema."""
    info = read_info(path)
    have, want = _schema_signature(info.get("features", {})), _schema_signature(dataset_features(depth_shape))
    if info.get("fps") != CONTROL_HZ:
        raise DatasetError(f"{path} is recorded at {info.get('fps')} fps, dwmp writes {CONTROL_HZ}")
    diffs = [k for k in sorted(set(have) | set(want)) if have.get(k) != want.get(k)]
    if diffs:
        detail = "; ".join(f"{k}: have {have.get(k, 'missing')}, want {want.get(k, 'missing')}"
                           for k in diffs[:3])  # fmt: skip
        raise DatasetError(f"{path} has a different schema ({len(diffs)} feature(s) differ: {detail}). "
                           "Use another --root/--repo-id; nothing was changed.")  # fmt: skip


#: The features one episode is read with (``sampler.read_dataset_episode``).
EPISODE_KEYS = ("observation.state", "observation.target", DEPTH_KEY, "observation.privileged", "action",
                "next.reward", "next.done", "next.success")  # fmt: skip


def depth_shape_of(info: dict) -> tuple[int, int] | None:
    """(H, W) of a dataset's depth feature, or None when it has none."""
    feat = info.get("features", {}).get(DEPTH_KEY)
    return (int(feat["shape"][0]), int(feat["shape"][1])) if feat else None


def check_features(path: Path, keys: tuple[str, ...] = EPISODE_KEYS, depth_shape: tuple[int, int] | None = None) -> None:
    """Raise DatasetError if ``path`` lacks one of ``keys`` or stores one in another layout (dtype,
    shape, slot names) than this dwmp's wire format. ``depth_shape`` None accepts any depth size."""
    info = read_info(path)
    feats = info.get("features", {})
    missing = [k for k in keys if k not in feats]
    if missing:
        raise DatasetError(f"{path} lacks the feature(s) {missing}; it has {sorted(feats)}")
    have = _schema_signature({k: feats[k] for k in keys})
    want = _schema_signature(dataset_features(depth_shape or depth_shape_of(info) or DEPTH_SHAPE))
    diffs = [k for k in keys if have[k] != want[k]]
    if diffs:
        k = diffs[0]
        raise DatasetError(f"{path} stores {', '.join(diffs)} in another wire format than this dwmp "
                           f"({k}: have {have[k]}, want {want[k]})")  # fmt: skip


# ---------------------------------------------------------------- lerobot performance fix
@contextlib.contextmanager
def batched_image_embedding(batch_size: int = 1024):
    """Run lerobot's image embedding per batch instead of per row (same data, ~4x cheaper)."""
    import datasets
    import lerobot.datasets.dataset_writer as writer_mod
    from datasets.table import embed_table_storage

    stock = writer_mod.embed_images

    def embed_images(dataset):
        datasets.disable_progress_bars()  # lerobot's SuppressProgressBars re-enables them on exit
        fmt = dataset.format
        out = dataset.with_format("arrow").map(embed_table_storage, batched=True, batch_size=batch_size)
        return out.with_format(**fmt)

    writer_mod.embed_images = embed_images
    try:
        yield
    finally:
        writer_mod.embed_images = stock



class _TiffTemplate:
    """lerobot writes each depth frame with PIL as an uncompressed TIFF (~0.4-1 ms of Python per
    frame). For a fixed shape and dtype that file is a constant header followed by the raw pixels,
    so the same bytes are written from a template learned from PIL itself (and verified against it
    on a probe frame; any other image falls back to the stock writer)."""

    def __init__(self, stock):
        self.stock = stock
        self.templates: dict[tuple, tuple[bytes, bytes, tuple] | None] = {}  # -> head, tail, read-back shape

    def _learn(self, shape: tuple, dtype) -> tuple[bytes, bytes, tuple] | None:
        import tempfile

        from lerobot.datasets.io_utils import load_image_as_numpy

        probe = (np.arange(int(np.prod(shape))) % 65521).astype(dtype).reshape(shape)
        with tempfile.TemporaryDirectory() as d:
            f = Path(d) / "probe.tiff"
            self.stock(probe, f)
            data = f.read_bytes()
            back = load_image_as_numpy(str(f), channel_first=False)  # what lerobot reads back
        raw = probe.tobytes()
        i = data.find(raw)
        if i < 0 or data.count(raw) != 1 or back.dtype != probe.dtype or not np.array_equal(back.ravel(), probe.ravel()):
            return None
        return data[:i], data[i + len(raw):], back.shape

    def read(self, fpath: str, dtype=np.float32, channel_first: bool = True) -> np.ndarray:
        """lerobot's ``load_image_as_numpy`` for files this template wrote (its per-episode image
        statistics read ~100 frames back through PIL); anything else goes to the stock reader."""
        from lerobot.datasets.io_utils import load_image_as_numpy

        if str(fpath).endswith((".tif", ".tiff")):
            data = Path(fpath).read_bytes()
            for (shape, dt), tpl in self.templates.items():
                if tpl is None:
                    continue
                head, tail, out_shape = tpl
                n = int(np.prod(shape)) * np.dtype(dt).itemsize
                if len(data) == len(head) + n + len(tail) and data.startswith(head) and data.endswith(tail):
                    img = np.frombuffer(data, dtype=dt, count=n // np.dtype(dt).itemsize, offset=len(head))
                    img = img.reshape(out_shape).copy()
                    if channel_first:  # the stock reader's layout rule
                        img = img[np.newaxis, ...] if img.ndim == 2 else np.transpose(img, (2, 0, 1))
                    return img
        return load_image_as_numpy(fpath, dtype=dtype, channel_first=channel_first)

    def __call__(self, image, fpath, compress_level: int = 1):
        fpath = Path(fpath)
        if not (isinstance(image, np.ndarray) and image.dtype == np.uint16 and fpath.suffix in (".tif", ".tiff")
                and sys.byteorder == "little"):  # fmt: skip
            return self.stock(image, fpath, compress_level=compress_level)
        key = (image.shape, image.dtype.str)
        if key not in self.templates:
            self.templates[key] = self._learn(image.shape, image.dtype)
        tpl = self.templates[key]
        if tpl is None:
            return self.stock(image, fpath, compress_level=compress_level)
        fpath.parent.mkdir(parents=True, exist_ok=True)
        with open(fpath, "wb") as f:
            f.write(tpl[0] + np.ascontiguousarray(image).tobytes() + tpl[1])


_TIFF: _TiffTemplate | None = None


@contextlib.contextmanager
def lerobot_fast_paths():
    """Four fixes around one episode's writing: batched image embedding, template TIFFs written
    and read back (for the image statistics), and no content hash of each in-memory episode
    table (``datasets`` pickles the whole table to fingerprint it, a cache key nothing uses here:
    lerobot writes the table to parquet). The files, data, statistics and schema written are the
    same as stock lerobot's (tested)."""
    global _TIFF
    import datasets.arrow_dataset as arrow_mod
    import lerobot.datasets.compute_stats as stats_mod
    import lerobot.datasets.dataset_writer as writer_mod
    from datasets.fingerprint import generate_random_fingerprint

    stock = writer_mod.write_image, stats_mod.load_image_as_numpy, arrow_mod.generate_fingerprint
    if _TIFF is None or _TIFF.stock is not stock[0]:
        _TIFF = _TiffTemplate(stock[0])
    writer_mod.write_image, stats_mod.load_image_as_numpy = _TIFF, _TIFF.read
    arrow_mod.generate_fingerprint = lambda dataset: generate_random_fingerprint()
    try:
        with batched_image_embedding():
            yield
    finally:
        writer_mod.write_image, stats_mod.load_image_as_numpy, arrow_mod.generate_fingerprint = stock

# ---------------------------------------------------------------- checkpoints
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


# ---------------------------------------------------------------- writer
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


class EpisodeWriter:
    """Appends :class:`EpisodeData` to a LeRobot dataset, checkpointing as it goes.

    ``mode``: ``"create"`` (the directory must not exist), ``"resume"`` (it must exist with the
    same schema; a killed run is first rolled back to its last checkpoint).
    """

    def __init__(self, path: Path, repo_id: str, mode: str = "create", checkpoint_s: float = 10.0,
                 depth_shape: tuple[int, int] = DEPTH_SHAPE, log=print, lazy: bool = False):  # fmt: skip
        """Checks (and crash recovery) happen here; ``lazy`` defers opening lerobot to
        :meth:`open` or the first write, so a caller can start work meanwhile."""
        self.path, self.repo_id, self.checkpoint_s, self.log = Path(path), repo_id, checkpoint_s, log
        self.depth_shape, self.mode = depth_shape, mode
        self.stats = WriterStats()
        self.ds, self._dirty = None, False
        if mode == "create":
            if self.path.exists():
                raise DatasetError(f"{self.path} already exists; pass --resume to continue it, or choose another --repo-id")
        elif mode == "resume":
            check_schema(self.path, depth_shape)
            if needs_recovery(self.path):
                recover(self.path, log)
        else:
            raise ValueError(f"mode must be 'create' or 'resume', got {mode!r}")
        if not lazy:
            self.open()

    def open(self) -> None:
        if self.ds is not None:
            return
        LeRobotDataset = _lerobot()
        if self.mode == "create":
            if self.path.exists():
                raise DatasetError(f"{self.path} appeared while this writer was starting; nothing was written to it")
            ds = LeRobotDataset.create(self.repo_id, fps=CONTROL_HZ, features=dataset_features(self.depth_shape),
                                       root=self.path, robot_type=ROBOT_TYPE, use_videos=False,
                                       video_backend="pyav")  # fmt: skip
            ds.finalize()  # an empty but valid dataset: the first checkpoint
            write_checkpoint(self.path)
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
        meta_values = {}
        for name, (dtype, field) in META_COLUMNS.items():
            v = SCENE_VERSION if field == "scene_version" else getattr(m, field)
            meta_values[name] = v if dtype == "string" else np.array([v], dtype=dtype)
        task = f"{m.family}: reach the target"
        depth = ep.depth_mm[..., None]
        reward, done, success = ep.reward[:, None], ep.done[:, None], ep.success[:, None]
        with lerobot_fast_paths():
            for t in range(len(ep)):
                self.ds.add_frame({
                    "observation.state": ep.state[t], "observation.target": ep.target[t], DEPTH_KEY: depth[t],
                    "observation.privileged": ep.privileged[t], "action": ep.action[t],
                    "next.reward": reward[t], "next.done": done[t], "next.success": success[t],
                    "task": task, **meta_values,
                })  # fmt: skip
            self.ds.save_episode()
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
        self.open()  # a lazy writer closed before its first episode still leaves a valid, empty dataset
        self.ds.finalize()
        write_checkpoint(self.path)
        shutil.rmtree(self.path / "images", ignore_errors=True)


# ---------------------------------------------------------------- reading metadata
def data_files(path: Path) -> list[Path]:
    files = sorted((Path(path) / "data").glob("*/*.parquet"))
    if not files:
        raise DatasetError(f"{path} has no data files")
    return files


def column_numpy(col) -> np.ndarray:
    """A numeric parquet column (scalar or fixed-size list) as a (rows, ...) numpy array."""
    arr = col.combine_chunks() if isinstance(col, pa.ChunkedArray) else col
    if pa.types.is_fixed_size_list(arr.type):
        return arr.flatten().to_numpy(zero_copy_only=False).reshape(len(arr), arr.type.list_size)
    if pa.types.is_list(arr.type):
        return np.stack([np.asarray(x) for x in arr.to_pylist()]) if len(arr) else np.zeros((0,))
    return arr.to_numpy(zero_copy_only=False)


def episode_table(path: Path) -> list[dict]:
    """One dict per episode: ``episode_index``, ``length``, ``from``/``to`` global frame index, and
    the ``episode.*`` metadata (from its first frame). Reads only these columns."""
    rows: dict[int, dict] = {}
    if read_info(path).get("total_episodes", 0) == 0:
        return []  # a freshly created (or rolled-back) dataset has no data files yet
    for f in data_files(path):
        pf = pq.ParquetFile(f)
        meta_cols = [c for c in META_COLUMNS if c in pf.schema_arrow.names]
        t = pf.read(columns=["episode_index", "index", *meta_cols])
        ep = t.column("episode_index").to_numpy()
        idx = t.column("index").to_numpy()
        starts = np.flatnonzero(np.r_[True, ep[1:] != ep[:-1]])
        ends = np.r_[starts[1:], len(ep)]
        firsts = t.take(starts).to_pydict()
        for j, (s, e) in enumerate(zip(starts, ends)):
            k = int(ep[s])
            r = rows.get(k)
            if r is None:
                r = rows[k] = {"episode_index": k, "from": int(idx[s]), "length": 0}
                r.update({c.removeprefix("episode."): firsts[c][j] for c in meta_cols})
            r["length"] += int(e - s)
            r["to"] = int(idx[e - 1]) + 1
    return [rows[k] for k in sorted(rows)]


def episode_meta_of(row: dict) -> dict:
    """The metadata fields of an :func:`episode_table` row (as EpisodeMeta names)."""
    return {f: row.get(f) for f in EpisodeMeta.__dataclass_fields__ if f in row}
