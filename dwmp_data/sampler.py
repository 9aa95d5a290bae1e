"""Fast windows of T consecutive steps from a LeRobot v3 dataset, for world-model training.

Stock ``LeRobotDataset`` with ``delta_timestamps`` decodes every column per key and converts
Python lists per item (measured 7–51 windows/s for 32-step windows with depth). This reads the
same parquet files once, column by column, into numpy memory maps (depth images decoded once),
kept in a cache keyed by a fingerprint of the data files; windows are then plain array slices.
Memory stays bounded for datasets larger than RAM: the cache is file-backed and only the pages
a batch touches are read.

Window semantics equal stock ``delta_timestamps=[0, 1/fps, ..., (T-1)/fps]`` (a test proves it):
frames past the episode's end repeat its last frame and are flagged in ``is_pad``.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import shutil
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from dwmp_data.assets import dwmp_home
from dwmp_data.episodes import EpisodeData, EpisodeMeta
from dwmp_data.errors import DatasetError, UsageError
from dwmp_data.features import DEPTH_KEY, EPISODE_KEYS, FEATURES, MODEL_KEYS, NUMERIC_KEYS, TEACHER_ACTION, has_teacher_action
from dwmp_data.lerobot_io import check_features, column_numpy, data_files, episode_meta_of, episode_table, read_info

CACHE_VERSION = 1


def fingerprint(path: Path) -> str:
    """Changes whenever a data file or the dataset info changes."""
    h = hashlib.sha256(f"dwmp-frames-v{CACHE_VERSION}".encode())
    h.update((Path(path) / "meta" / "info.json").read_bytes())
    for f in data_files(path):
        st = f.stat()
        h.update(f"{f.relative_to(path)}:{st.st_size}:{st.st_mtime_ns}".encode())
    return h.hexdigest()[:20]


def cache_root() -> Path:
    """``$DWMP_CACHE`` if set, else ``$DWMP_HOME/cache/frames``."""
    env = os.environ.get("DWMP_CACHE")
    return Path(env) if env else dwmp_home() / "cache" / "frames"


def _decode_depth(col: pa.ChunkedArray, shape: tuple[int, int], where=lambda i: f"row {i}") -> np.ndarray:
    from PIL import Image, UnidentifiedImageError

    out = np.empty((len(col), *shape), dtype=np.uint16)
    for i, item in enumerate(col.combine_chunks().field("bytes").to_pylist()):
        try:
            out[i] = np.asarray(Image.open(io.BytesIO(item or b"")))
        except (UnidentifiedImageError, OSError, ValueError, TypeError) as e:
            raise DatasetError(f"the depth image of {where(i)} cannot be decoded ({type(e).__name__})") from None
    return out


def build_cache(path: Path, out: Path, log=None) -> None:
    """Decode the dataset's columns into ``out/<key>.npy`` memory maps, one row group at a time."""
    info = read_info(path)
    feats = info["features"]
    n = int(info["total_frames"])
    keys = [k for k in NUMERIC_KEYS if k in feats] + ([DEPTH_KEY] if DEPTH_KEY in feats else [])
    # one build directory per process: two runs opening a new dataset at once (a pretrain beside a
    # finetune) each build, and the first to finish is kept (same fingerprint, same content)
    tmp = out.with_name(f"{out.name}.building-{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    try:
        _build_into(path, info, keys, n, tmp, log)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)  # a failed build (bad data, full disk, Ctrl-C) leaves nothing
        raise
    if out.exists() and not (out / "episodes.json").exists():
        shutil.rmtree(out, ignore_errors=True)  # an unfinished cache of an older layout
    try:
        tmp.rename(out)
    except OSError:
        if not (out / "episodes.json").exists():
            raise
        shutil.rmtree(tmp, ignore_errors=True)  # another process finished the same cache first: use it


def _build_into(path: Path, info: dict, keys: list[str], n: int, tmp: Path, log) -> None:
    """:func:`build_cache`'s body. What training would silently learn from (NaN/inf, timestamps off
    the frame clock) or crash on (an undecodable depth image) is refused here, pointing to validate."""
    feats, fps = info["features"], float(info["fps"])
    hint = f"run `dwmp dataset validate {path}` for every problem"
    arrays = {}
    for k in keys:
        shape = tuple(feats[k]["shape"])
        if k == DEPTH_KEY:
            shape, dtype = shape[:2], np.uint16
        else:
            dtype = {"float32": np.float32, "bool": np.bool_, "int64": np.int64}[feats[k]["dtype"]]
            shape = () if shape == (1,) else shape
        arrays[k] = np.lib.format.open_memmap(tmp / f"{k}.npy", mode="w+", dtype=dtype, shape=(n, *shape))
    seen = np.zeros(n, dtype=bool)
    files = data_files(path)
    for f in files:
        pf = pq.ParquetFile(f)
        for rg in range(pf.num_row_groups):
            t = pf.read_row_group(rg, columns=["index", "frame_index", "timestamp", *keys])
            idx = t.column("index").to_numpy()
            if idx.min() < 0 or idx.max() >= n or seen[idx].any():
                raise DatasetError(f"{f}: frame indices out of range or repeated; {hint}")
            off = np.abs(t.column("timestamp").to_numpy() - t.column("frame_index").to_numpy() / fps)
            if (off > 1e-4).any():
                raise DatasetError(
                    f"{f.name}: frame {idx[int(off.argmax())]}'s timestamp is off its frame clock by {off.max():.4f} s; {hint}"
                )
            seen[idx] = True
            for k in keys:
                col = t.column(k)
                if k == DEPTH_KEY:
                    try:
                        arrays[k][idx] = _decode_depth(
                            col, arrays[k].shape[1:], lambda i, idx=idx, name=f.name: f"frame {idx[i]} ({name})"
                        )
                    except DatasetError as e:
                        raise DatasetError(f"{e}; {hint}") from None
                    continue
                vals = column_numpy(col).reshape(len(idx), *arrays[k].shape[1:])
                if vals.dtype.kind == "f" and not np.isfinite(vals).all():
                    bad = np.flatnonzero(~np.isfinite(vals.reshape(len(idx), -1)).all(1))
                    raise DatasetError(f"{f.name}: {k} holds NaN/inf in {len(bad)} frame(s), first frame {idx[bad[0]]}; {hint}")
                arrays[k][idx] = vals
    if log:
        log(f"  decoded {int(seen.sum()):,} frames from {len(files)} data file(s)")
    if not seen.all():
        raise DatasetError(f"{path}: {int((~seen).sum())} frames missing from the data files")
    for a in arrays.values():
        a.flush()
    (tmp / "episodes.json").write_text(json.dumps(episode_table(path)))


@dataclass
class FrameStore:
    """Column memory maps of a whole dataset plus its episode table."""

    path: Path
    arrays: dict[str, np.ndarray]
    episodes: list[dict]
    fps: int

    @classmethod
    def open(cls, path: Path | str, cache_dir: Path | None = None, log=None) -> FrameStore:
        path = Path(path)
        info = read_info(path)
        cdir = (cache_dir or cache_root()) / fingerprint(path)
        if not (cdir / "episodes.json").exists():
            if log:
                log(f"decoding {path} into the frame cache {cdir} (once)")
            build_cache(path, cdir, log)
        arrays = {p.stem: np.load(p, mmap_mode="r") for p in sorted(cdir.glob("*.npy"))}
        return cls(path, arrays, json.loads((cdir / "episodes.json").read_text()), int(info["fps"]))


def _index_ranges(indices: list[int]) -> str:
    """``0..3`` for contiguous indices, else ``0..2, 5, 7..9``."""
    parts, start = [], None
    for i, k in enumerate(indices):
        if start is None:
            start = k
        if i + 1 == len(indices) or indices[i + 1] != k + 1:
            parts.append(str(start) if start == k else f"{start}..{k}")
            start = None
    return ", ".join(parts)


def read_dataset_episode(path: Path | str, episode: int, cache_dir: Path | None = None, log=None) -> EpisodeData:
    """One episode of a dwmp dataset, through the frame cache (built once per dataset).

    Raises DatasetError (before decoding anything) when the dataset lacks a feature an episode
    is read with or stores one in another wire format, and names the valid range for a bad index.
    A student dataset's teacher labels (``action.teacher``) come back as ``teacher_action``.
    """
    return read_dataset_episodes(path, [episode], cache_dir, log)[0]


def read_dataset_episodes(path: Path | str, episodes: list[int], cache_dir: Path | None = None, log=None) -> list[EpisodeData]:
    """Several episodes of a dataset (as :func:`read_dataset_episode`), checked and opened once."""
    labelled = has_teacher_action(read_info(Path(path)).get("features", {}))
    check_features(Path(path), EPISODE_KEYS + ((TEACHER_ACTION.key,) if labelled else ()))
    store = FrameStore.open(path, Path(cache_dir) if cache_dir else None, log=log)
    rows = {r["episode_index"]: r for r in store.episodes}
    columns = FEATURES + ((TEACHER_ACTION,) if labelled else ())
    out = []
    for episode in episodes:
        if episode not in rows:
            have = f"episodes {_index_ranges(sorted(rows))}" if rows else "no episodes"
            raise DatasetError(f"{path} has no episode {episode} (it holds {have})")
        row = rows[episode]
        sl = slice(row["from"], row["to"])
        # copies: writable, and independent of the cache's memory maps
        arrays = {f.field: f.from_store(store.arrays[f.key][sl]) for f in columns}
        reward = arrays["reward"]
        meta = EpisodeMeta(
            **{
                **dict.fromkeys(EpisodeMeta.__dataclass_fields__),
                **episode_meta_of(row),
                "scene": "",
                "length": len(reward),
                "episode_return": float(reward.sum()),
            }
        )
        out.append(EpisodeData(**arrays, meta=meta))
    return out


def episode_key(row: dict) -> int:
    """A stable per-episode number for the train/validation split (survives merges and deletes)."""
    ident = f"{row.get('family')}|{row.get('split')}|{row.get('seed')}|{row.get('plan_index')}|{row.get('phase')}|{row['length']}"
    return zlib.crc32(ident.encode())


@dataclass(frozen=True)
class WindowFilter:
    """Which episodes to draw from; ``None`` means any."""

    families: tuple[str, ...] | None = None
    splits: tuple[str, ...] | None = None
    phases: tuple[str, ...] | None = None
    outcomes: tuple[str, ...] | None = None

    def accepts(self, row: dict) -> bool:
        return all(
            allowed is None or row.get(name) in allowed
            for name, allowed in (
                ("family", self.families),
                ("split", self.splits),
                ("phase", self.phases),
                ("outcome", self.outcomes),
            )
        )


@dataclass
class WindowSampler:
    """Random (or indexed) windows of ``seq_len`` steps inside episodes.

    ``part``: ``"train"``, ``"val"`` (a deterministic ``val_fraction`` of episodes) or ``"all"``.
    ``pad``: allow windows that run past an episode's end (masked in ``is_pad``); otherwise only
    windows that fit entirely are drawn.
    """

    store: FrameStore
    seq_len: int = 32
    keys: tuple[str, ...] = MODEL_KEYS
    filter: WindowFilter = field(default_factory=WindowFilter)
    part: str = "train"
    val_fraction: float = 0.1
    pad: bool = True
    seed: int = 0

    def __post_init__(self):
        if self.seq_len < 1:
            raise UsageError(f"seq_len must be >= 1, got {self.seq_len}")
        missing = [k for k in self.keys if k not in self.store.arrays]
        if missing:
            raise DatasetError(f"{self.store.path} has no feature(s) {missing}; it has {sorted(self.store.arrays)}")
        if self.part not in ("train", "val", "all"):
            raise UsageError(f"part must be train, val or all, got {self.part!r}")
        cut = int(self.val_fraction * 1000)
        eps = []
        for row in self.store.episodes:
            is_val = episode_key(row) % 1000 < cut
            if self.filter.accepts(row) and (self.part == "all" or is_val == (self.part == "val")):
                eps.append(row)
        self.episodes = eps
        longest = max((row["length"] for row in eps), default=0)
        if eps and self.seq_len > longest:
            # Windows past every episode's end would be mostly padding (and memory: B x T frames).
            raise UsageError(
                f"seq_len {self.seq_len} is longer than the longest {self.part} episode matching {self.filter} "
                f"in {self.store.path} ({longest} steps); choose at most {longest}"
            )
        starts, ends = [], []
        for row in eps:
            last_start = row["to"] - 1 if self.pad else row["to"] - self.seq_len
            if last_start >= row["from"]:
                starts.append(np.arange(row["from"], last_start + 1))
                ends.append(np.full(last_start + 1 - row["from"], row["to"]))
        if not starts:
            raise DatasetError(f"no {self.part} windows of {self.seq_len} steps match {self.filter} in {self.store.path}")
        self.anchors = np.concatenate(starts)
        self.anchor_end = np.concatenate(ends)
        self.rng = np.random.default_rng(self.seed)
        self._offsets = np.arange(self.seq_len)

    def __len__(self) -> int:
        return len(self.anchors)

    def windows(self, anchor_ids: np.ndarray) -> dict[str, np.ndarray]:
        """Windows starting at the given positions of ``self.anchors``: arrays (B, T, ...) plus
        ``is_pad`` (B, T), ``index`` (B, T) global frame indices and ``episode_end`` (B,)."""
        start = self.anchors[anchor_ids]
        end = self.anchor_end[anchor_ids]
        raw = start[:, None] + self._offsets[None, :]
        idx = np.minimum(raw, (end - 1)[:, None])
        flat = idx.reshape(-1)
        out = {k: self.store.arrays[k][flat].reshape(*idx.shape, *self.store.arrays[k].shape[1:]) for k in self.keys}
        out["is_pad"] = raw >= end[:, None]
        out["index"] = idx
        return out

    def window_at(self, frame_index: int) -> dict[str, np.ndarray]:
        """The window anchored at a global frame index (what stock ``dataset[frame_index]`` returns)."""
        pos = np.searchsorted(self.anchors, frame_index)
        if pos >= len(self.anchors) or self.anchors[pos] != frame_index:
            raise IndexError(f"frame {frame_index} is not a window start in this sampler")
        return {k: v[0] for k, v in self.windows(np.array([pos])).items()}

    def sample(self, batch_size: int) -> dict[str, np.ndarray]:
        return self.windows(self.rng.integers(0, len(self.anchors), size=batch_size))
