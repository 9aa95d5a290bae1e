"""dwmp patches private lerobot / ``datasets`` functions and mirrors lerobot's key names: these tests
fail loudly when an upgrade moves either, and prove the stock fallback outside the version gate."""

import importlib.metadata
import inspect
import logging

import pyarrow.parquet as pq
import pytest

from dwmp_data import features
from dwmp_data.lerobot_io import EpisodeWriter, patches


@pytest.fixture
def fresh_gate():
    """Re-evaluate the gate in the test, and again for whoever runs next."""
    patches.patches_apply.cache_clear()
    yield
    patches.patches_apply.cache_clear()


def test_installed_releases_are_within_the_gate():
    for dist, release in patches.GATE.items():
        have = importlib.metadata.version(dist)
        assert patches.within(have, release), f"{dist} {have} is installed; the fast paths were written for {release}"
    assert patches.gate_problems() == []


def test_patched_functions_exist_with_the_expected_signatures():
    for dotted, params in patches.PATCHED.items():
        fn = patches.stock_attr(dotted)
        assert fn is not None, f"{dotted} is gone: revisit dwmp_data/lerobot_io/patches.py"
        assert tuple(inspect.signature(fn).parameters) == params, f"{dotted}{inspect.signature(fn)}"
    # the replacements take the stock parameters with the stock defaults
    import lerobot.datasets.compute_stats as stats_mod
    import lerobot.datasets.dataset_writer as writer_mod

    tiff = patches._TiffTemplate(writer_mod.write_image)
    for stock, ours in ((writer_mod.write_image, tiff), (stats_mod.load_image_as_numpy, tiff.read)):
        want = [(p.name, p.default) for p in inspect.signature(stock).parameters.values()]
        assert [(p.name, p.default) for p in inspect.signature(ours).parameters.values()] == want


def test_gate_refuses_a_changed_signature(monkeypatch):
    import lerobot.datasets.dataset_writer as writer_mod

    monkeypatch.setattr(writer_mod, "write_image", lambda image, path: None)
    (problem,) = patches.gate_problems()
    assert "lerobot.datasets.dataset_writer.write_image" in problem and "('image', 'path')" in problem
    assert not patches.within("0.7.0", (0, 6)) and not patches.within("5.0.0", (4,))
    assert patches.within("0.6.12rc1", (0, 6)) and patches.within("4.8.5", (4,))


def test_patches_are_applied_and_restored(fresh_gate):
    before = {d: patches.stock_attr(d) for d in patches.PATCHED}
    with patches.lerobot_fast_paths():
        during = {d: patches.stock_attr(d) for d in patches.PATCHED}
        assert patches.gate_problems() == []  # the replacements keep the stock parameters
    assert all(during[d] is not before[d] for d in patches.PATCHED), "every listed attribute is replaced"
    assert {d: patches.stock_attr(d) for d in patches.PATCHED} == before


def _spy(monkeypatch) -> dict:
    """Wrap ``lerobot_fast_paths`` (where the writer looks it up) so that, while it is entered, every
    listed attribute counts the calls lerobot makes into it and records whether it was replaced."""
    import contextlib
    import importlib

    from dwmp_data import lerobot_io

    real, seen = patches.lerobot_fast_paths, {"calls": dict.fromkeys(patches.PATCHED, 0), "replaced": set()}
    stock = {d: patches.stock_attr(d) for d in patches.PATCHED}

    @contextlib.contextmanager
    def spying():
        with real():
            installed = {d: patches.stock_attr(d) for d in patches.PATCHED}
            for d, fn in installed.items():
                if fn is not stock[d]:
                    seen["replaced"].add(d)

                def counted(*a, _d=d, _fn=fn, **k):
                    seen["calls"][_d] += 1
                    return _fn(*a, **k)

                mod, _, name = d.rpartition(".")
                setattr(importlib.import_module(mod), name, counted)
            try:
                yield
            finally:  # put back what real() installed, for it to restore the stock functions
                for d, fn in installed.items():
                    mod, _, name = d.rpartition(".")
                    setattr(importlib.import_module(mod), name, fn)

    monkeypatch.setattr(lerobot_io, "lerobot_fast_paths", spying)
    return seen


def test_lerobot_calls_the_patches_and_the_fallback_writes_the_same(tmp_path, synthetic_episode, monkeypatch, fresh_gate, caplog):
    """Within the gate lerobot really calls every patched function while writing; outside it (the
    gate pretends to be for lerobot 0.5) nothing is patched, one warning says so, and the same
    data are written."""
    seen = _spy(monkeypatch)
    w = EpisodeWriter(tmp_path / "fast", "local/x", log=lambda *_: None)
    w.write(synthetic_episode)
    w.close()
    assert seen["replaced"] == set(patches.PATCHED)
    assert all(n > 0 for n in seen["calls"].values()), seen["calls"]  # lerobot goes through each of them

    monkeypatch.setitem(patches.GATE, "lerobot", (0, 5))
    patches.patches_apply.cache_clear()
    seen = _spy(monkeypatch)
    with caplog.at_level(logging.WARNING, logger=patches.__name__):
        w = EpisodeWriter(tmp_path / "stock", "local/x", log=lambda *_: None)
        w.write(synthetic_episode)
        w.write(synthetic_episode)
        w.close()
    assert seen["replaced"] == set() and seen["calls"]["lerobot.datasets.dataset_writer.write_image"] > 0
    warnings = [r for r in caplog.records if r.name == patches.__name__]
    assert len(warnings) == 1 and f"lerobot {importlib.metadata.version('lerobot')}" in warnings[0].getMessage()

    fast, stock = (pq.read_table(tmp_path / n / "data/chunk-000/file-000.parquet") for n in ("fast", "stock"))
    assert stock.num_rows == 2 * fast.num_rows and stock.slice(0, fast.num_rows).equals(fast)


def test_key_names_are_lerobots():
    from lerobot.utils import constants as c

    assert features.OBS_PREFIX == c.OBS_PREFIX and features.STATE_KEY == c.OBS_STATE
    assert features.ACTION_KEY == c.ACTION and features.REWARD_KEY == c.REWARD
    assert features.DONE_KEY == c.DONE and features.SUCCESS_KEY == c.SUCCESS
    assert tuple(c.DEFAULT_FEATURES) == features.LEROBOT_COLUMNS
    assert all(k.startswith(c.OBS_PREFIX) for k in (features.TARGET_KEY, features.DEPTH_KEY, features.PRIVILEGED_KEY))
