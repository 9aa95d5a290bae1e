"""Four patches of lerobot / ``datasets`` internals around one episode's writing, gated on the
releases they were written for.

Writing an episode through stock lerobot costs more than simulating it (benchmarks/RESULTS.md):

- ``lerobot.datasets.dataset_writer.embed_images`` embeds image bytes with a per-row
  ``datasets.map`` (~1 ms per frame): :func:`batched_image_embedding` runs the same
  ``embed_table_storage`` per batch;
- ``lerobot.datasets.dataset_writer.write_image`` writes each depth frame through PIL (~0.4-1 ms):
  :class:`_TiffTemplate` writes the same bytes from a template learned from PIL itself;
- ``lerobot.datasets.compute_stats.load_image_as_numpy`` reads ~100 of those frames back for the
  image statistics: the template reads its own files back without PIL;
- ``datasets.arrow_dataset.generate_fingerprint`` pickles each whole in-memory episode table to
  hash it, a cache key nothing uses here (lerobot writes the table to parquet): a random one.

The files, data, statistics and schema written equal stock lerobot's (tests/test_collect.py);
only the ``datasets`` fingerprint in the parquet footer differs. The patches replace private
functions, so they are applied only on the releases in :data:`GATE` and only while every patched
function still has the parameters in :data:`PATCHED`; anywhere else lerobot's stock code runs
(slower, same files) after one logged warning. tests/test_lerobot_patches.py fails when an
upgrade breaks either condition.
"""

from __future__ import annotations

import contextlib
import functools
import importlib
import importlib.metadata
import inspect
import logging
import re
import sys
from pathlib import Path

import numpy as np

log = logging.getLogger(__name__)

#: The releases the patches were written and tested against: lerobot 0.6.x, datasets 4.x.
GATE: dict[str, tuple[int, ...]] = {"lerobot": (0, 6), "datasets": (4,)}

#: Every patched attribute, ``module.name``, with the parameters of the stock function it replaces.
PATCHED: dict[str, tuple[str, ...]] = {
    "lerobot.datasets.dataset_writer.embed_images": ("dataset",),
    "lerobot.datasets.dataset_writer.write_image": ("image", "fpath", "compress_level"),
    "lerobot.datasets.compute_stats.load_image_as_numpy": ("fpath", "dtype", "channel_first"),
    "datasets.arrow_dataset.generate_fingerprint": ("dataset",),
}


def within(version: str, release: tuple[int, ...]) -> bool:
    """Whether ``version`` (e.g. ``"0.6.1"``) belongs to ``release`` (e.g. ``(0, 6)``)."""
    m = re.match(r"\d+(?:\.\d+)*", version)
    parts = tuple(int(p) for p in m.group(0).split(".")) if m else ()
    return parts[: len(release)] == release


def stock_attr(dotted: str):
    """The object currently at ``module.name`` (None if it is gone)."""
    module, _, name = dotted.rpartition(".")
    return getattr(importlib.import_module(module), name, None)


def gate_problems() -> list[str]:
    """Why the patches must not be applied in this environment; empty when they may."""
    problems = []
    for dist, release in GATE.items():
        have = importlib.metadata.version(dist)
        if not within(have, release):
            problems.append(f"{dist} {have} is installed, the patches are for {'.'.join(map(str, release))}.x")
    for dotted, params in PATCHED.items():
        fn = stock_attr(dotted)
        if fn is None:
            problems.append(f"{dotted} no longer exists")
        elif tuple(inspect.signature(fn).parameters) != params:
            problems.append(f"{dotted} now takes {tuple(inspect.signature(fn).parameters)}, not {params}")
    return problems


@functools.cache
def patches_apply() -> bool:
    """Checked once per process (before anything is patched); warns once when they do not."""
    problems = gate_problems()
    if problems:
        log.warning(
            "dwmp: writing with lerobot's stock (slower) code paths, its fast paths do not fit here: %s", "; ".join(problems)
        )
    return not problems


@contextlib.contextmanager
def batched_image_embedding(batch_size: int = 1024):
    """Run lerobot's image embedding per batch instead of per row (same data, ~4x cheaper)."""
    if not patches_apply():
        yield
        return
    import lerobot.datasets.dataset_writer as writer_mod
    from datasets.table import embed_table_storage

    import datasets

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
        return data[:i], data[i + len(raw) :], back.shape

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
        if not (
            isinstance(image, np.ndarray)
            and image.dtype == np.uint16
            and fpath.suffix in (".tif", ".tiff")
            and sys.byteorder == "little"
        ):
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
    """All four patches around one episode's writing (see the module docstring), restored on exit;
    on a lerobot / datasets release outside :data:`GATE`, nothing is patched."""
    global _TIFF
    if not patches_apply():
        yield
        return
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
