"""Reading an MCAP file's records, and telling a damaged file apart from a sound one.

A sound file has an intact footer and summary (what ``ros2 bag record`` writes when it stops
cleanly). A recorder that was killed, a full disk or a cut copy leave a file without them; a
flipped byte fails a chunk's CRC or its decompression. Such files are refused with one readable
line, unless the caller allows a partial import: records are then read in file order with the
library's non-seeking :class:`mcap.stream_reader.StreamReader` up to the first damaged record,
and everything before it is used.
"""

from __future__ import annotations

import struct
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import zstandard
from mcap.exceptions import InvalidMagic, McapError
from mcap.reader import SeekingReader
from mcap.records import Channel, Schema
from mcap.stream_reader import StreamReader

from dwmp_data.errors import DatasetError, MissingError, UsageError

#: What the mcap library raises on damaged bytes (short reads, bad lengths, CRCs, codecs).
READ_ERRORS = (
    McapError,
    struct.error,
    EOFError,
    ValueError,
    zstandard.ZstdError,
    RuntimeError,
    KeyError,
    IndexError,
    UnicodeDecodeError,
    OverflowError,
    MemoryError,
)
PROGRESS_EVERY = 4096  # records between progress callbacks


def _describe(e: BaseException) -> str:
    text = " ".join(str(e).split())[:160]
    return f"{type(e).__name__}: {text}" if text else type(e).__name__


@dataclass
class Damage:
    offset: int  # byte offset where reading stopped
    problem: str


class McapSource:
    """One MCAP file opened for import. ``channels``/``schemas`` come from the summary when the
    file is sound (so topics can be checked before reading any message), else from the records
    as they are read."""

    def __init__(self, path: Path | str, allow_partial: bool = False):
        self.path = Path(path)
        if self.path.is_dir():
            raise UsageError(f"{self.path} is a directory, not an MCAP file; give the .mcap file inside it")
        if not self.path.is_file():
            raise MissingError(f"{self.path} does not exist")
        self.size = self.path.stat().st_size
        self.allow_partial = allow_partial
        self.channels: dict[int, Channel] = {}
        self.schemas: dict[int, Schema] = {}
        self.sound = False
        self.damage: Damage | None = None
        with open(self.path, "rb") as f:
            try:
                summary = SeekingReader(f, validate_crcs=True).get_summary()
            except InvalidMagic as e:
                raise DatasetError(f"{self.path} is not an MCAP file ({e})") from None
            except (*READ_ERRORS, OSError) as e:  # OSError: too short to hold a footer (seek before the start)
                why = f"{self.size} bytes, too short for any complete MCAP" if isinstance(e, OSError) else _describe(e)
                if not allow_partial:
                    raise DatasetError(
                        f"{self.path} is truncated or corrupt: no intact footer/summary ({why}); "
                        "pass --allow-partial to import the messages before the damage"
                    ) from None
                return
        self.sound = True
        if summary is not None:
            self.channels, self.schemas = dict(summary.channels), dict(summary.schemas)

    @property
    def have_summary(self) -> bool:
        return bool(self.channels)

    def records(self, on_progress: Callable[[int, int], None] | None = None) -> Iterator:
        """Every record in file order (messages inside chunks included). Damage raises a
        DatasetError, or — in a partial import — ends the iteration and is kept in ``damage``."""
        with open(self.path, "rb") as f:
            it = iter(StreamReader(f, validate_crcs=True).records)
            n = 0
            while True:
                try:
                    rec = next(it)
                except StopIteration:
                    if on_progress is not None:
                        on_progress(self.size, self.size)
                    return
                except READ_ERRORS as e:
                    offset = f.tell()
                    if not self.allow_partial:
                        raise DatasetError(
                            f"{self.path} is corrupt near byte {offset} of {self.size} ({_describe(e)}); "
                            "pass --allow-partial to import the messages before the damage"
                        ) from None
                    self.damage = Damage(offset, _describe(e))
                    return
                if type(rec) is Schema:
                    self.schemas.setdefault(rec.id, rec)
                elif type(rec) is Channel:
                    self.channels.setdefault(rec.id, rec)
                yield rec
                n += 1
                if on_progress is not None and n % PROGRESS_EVERY == 0:
                    on_progress(f.tell(), self.size)

    def metadata(self, name: str) -> dict[str, str] | None:
        """The first metadata record called ``name`` (a sound file's summary indexes them), or None."""
        if not self.sound:
            return None
        with open(self.path, "rb") as f:
            try:
                return next((dict(m.metadata) for m in SeekingReader(f).iter_metadata() if m.name == name), None)
            except (*READ_ERRORS, OSError):
                return None

    def topic_table(self) -> list[str]:
        """``topic (type)`` of every channel seen, for error messages (no brackets: rich reads them as markup)."""
        out = []
        for ch in sorted(self.channels.values(), key=lambda c: c.topic):
            sch = self.schemas.get(ch.schema_id)
            out.append(f"{ch.topic} ({sch.name if sch else 'no schema'})")
        return out
