"""Reading a dataset's parquet files directly (episode table, numeric columns), without lerobot."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from dwmp_data.episodes import EpisodeMeta
from dwmp_data.errors import DatasetError
from dwmp_data.features import META_COLUMNS
from dwmp_data.lerobot_io.schema import read_info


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


def writer_hint(path: Path) -> str:
    """What to do about a damaged dataset: wait for its live writer, or roll a killed one back."""
    from dwmp_data.lerobot_io.checkpoint import needs_recovery
    from dwmp_data.locks import DirLock, LockedError, lock_path

    if lock_path(path).exists():  # a reader creates no lock file: without one, nobody writes it
        try:
            with DirLock(path):
                pass
        except LockedError as e:
            return str(e)
        except OSError:
            pass
    if needs_recovery(path):
        return (
            "its writer stopped mid-write (killed?): the writing command with --resume (e.g. `dwmp collect ... --resume`) "
            "rolls it back to its last checkpoint"
        )
    return "run `dwmp dataset validate` for every problem"


def episode_table(path: Path) -> list[dict]:
    """One dict per episode: ``episode_index``, ``length``, ``from``/``to`` global frame index, and
    the ``episode.*`` metadata (from its first frame). Reads only these columns."""
    rows: dict[int, dict] = {}
    if read_info(path).get("total_episodes", 0) == 0:
        return []  # a freshly created (or rolled-back) dataset has no data files yet
    for f in data_files(path):
        try:
            pf = pq.ParquetFile(f)
            meta_cols = [c for c in META_COLUMNS if c in pf.schema_arrow.names]
            t = pf.read(columns=["episode_index", "index", *meta_cols])
        except (OSError, ValueError) as e:  # pyarrow.ArrowInvalid is a ValueError
            first = (str(e).splitlines() or [type(e).__name__])[0][:160]
            raise DatasetError(f"{f}: unreadable parquet ({first}); {writer_hint(path)}") from None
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
