"""The window sampler returns exactly what stock LeRobotDataset(delta_timestamps) returns."""

import numpy as np
import pytest

from dwmp_data.lerobot_io import DEPTH_KEY, DatasetError, _lerobot
from dwmp_data.sampler import FrameStore, WindowFilter, WindowSampler, fingerprint

KEYS = ("observation.state", "observation.target", DEPTH_KEY, "action", "next.reward", "next.done")


@pytest.fixture(scope="module")
def store(tiny_dataset, tmp_path_factory):
    return FrameStore.open(tiny_dataset, cache_dir=tmp_path_factory.mktemp("frames"))


def test_windows_equal_stock_delta_timestamps(store, tiny_dataset):
    T = 16
    sampler = WindowSampler(store, T, keys=KEYS, part="all")
    stock = _lerobot()(
        "local/tiny", root=tiny_dataset, video_backend="pyav", delta_timestamps={k: [i / 50 for i in range(T)] for k in KEYS}
    )
    eps = store.episodes
    probes = {0, 3, eps[0]["to"] - 1, eps[0]["to"] - 5, eps[1]["from"], eps[-1]["to"] - 1, eps[-1]["to"] - T}
    for i in sorted(probes):
        mine, ref = sampler.window_at(i), stock[i]
        for k in KEYS:
            want = ref[k].numpy()
            if k == DEPTH_KEY:
                want = want[:, 0]  # stock: (T, 1, H, W) float32 millimetres
            np.testing.assert_array_equal(want, mine[k].astype(want.dtype), err_msg=f"{k} at {i}")
            np.testing.assert_array_equal(ref[f"{k}_is_pad"].numpy(), mine["is_pad"], err_msg=f"pad at {i}")
    assert sampler.window_at(eps[0]["to"] - 1)["is_pad"].sum() == T - 1


def test_batches_shapes_and_no_cross_episode_leak(store):
    s = WindowSampler(store, 32, keys=KEYS, seed=1)
    b = s.sample(64)
    assert b[DEPTH_KEY].shape == (64, 32, 64, 64) and b[DEPTH_KEY].dtype == np.uint16
    assert b["observation.state"].shape == (64, 32, 100) and b["is_pad"].shape == (64, 32)
    ep_of = np.empty(store.episodes[-1]["to"], int)
    for r in store.episodes:
        ep_of[r["from"] : r["to"]] = r["episode_index"]
    assert np.all(ep_of[b["index"]] == ep_of[b["index"][:, :1]])
    assert np.all(np.diff(b["index"], axis=1) >= 0)
    np.testing.assert_array_equal(WindowSampler(store, 32, keys=KEYS, seed=1).sample(64)["index"], b["index"])


def test_filters_splits_and_full_windows(store):
    narrow = WindowSampler(store, 8, filter=WindowFilter(families=("narrow",)), part="all")
    assert {r["family"] for r in narrow.episodes} == {"narrow"}
    full = WindowSampler(store, 50, part="all", pad=False)
    assert not full.sample(200)["is_pad"].any()
    train = WindowSampler(store, 8, part="train", val_fraction=0.5)
    val = WindowSampler(store, 8, part="val", val_fraction=0.5)
    ids = lambda s: {r["episode_index"] for r in s.episodes}
    assert ids(train).isdisjoint(ids(val)) and ids(train) | ids(val) == ids(WindowSampler(store, 8, part="all"))
    with pytest.raises(DatasetError, match="no train windows"):
        WindowSampler(store, 8, filter=WindowFilter(families=("bar",)))
    with pytest.raises(DatasetError, match="no feature"):
        WindowSampler(store, 8, keys=("observation.lidar",))


def test_cache_is_keyed_by_the_data(tiny_dataset, tmp_path):
    import shutil

    copy = tmp_path / "local" / "copy"
    shutil.copytree(tiny_dataset, copy)
    before = fingerprint(copy)
    f = sorted((copy / "data").glob("*/*.parquet"))[0]
    f.touch()
    assert fingerprint(copy) != before


def test_two_processes_building_one_cache_both_succeed(tiny_dataset, tmp_path):
    """A pretrain and a finetune started together on a new dataset both build its frame cache (one
    crashed on the other's half-built directory); each builds its own, the first finished is kept."""
    import subprocess
    import sys

    from dwmp_data.sampler import build_cache

    cache = tmp_path / "cache"
    code = "import sys, pathlib; from dwmp_data.sampler import FrameStore; print(len(FrameStore.open(sys.argv[1], pathlib.Path(sys.argv[2])).episodes))"
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", code, str(tiny_dataset), str(cache)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
        )
        for _ in range(2)
    ]
    outs = [p.communicate(timeout=120) for p in procs]
    assert [p.returncode for p in procs] == [0, 0], [err[-500:] for _, err in outs]
    counts = [int(out) for out, _ in outs]
    first = FrameStore.open(tiny_dataset, cache_dir=cache)
    assert counts == [len(first.episodes)] * 2
    # a build finishing after another: the finished cache stays (its memory maps stay readable)
    before = first.arrays["action"].copy()
    build_cache(tiny_dataset, cache / fingerprint(tiny_dataset))
    np.testing.assert_array_equal(first.arrays["action"], before)
    assert [p.name for p in cache.iterdir()] == [fingerprint(tiny_dataset)]  # no .building-* left


def test_seq_len_is_bounded_by_the_longest_episode(store):
    """Issue 14: a window longer than every episode is padding only (and B x T frames of memory)."""
    from dwmp_data.errors import UsageError

    longest = max(r["length"] for r in store.episodes)
    assert WindowSampler(store, longest, part="all").sample(2)["is_pad"].shape == (2, longest)
    with pytest.raises(UsageError, match=f"longest all episode .* \\({longest} steps\\); choose at most {longest}"):
        WindowSampler(store, longest + 1, part="all")


def _damaged_copy(tiny_dataset, tmp_path, what: str):
    """A copy of the tiny dataset with one kind of damage that stock loading does not notice."""
    import shutil

    import pyarrow as pa
    import pyarrow.parquet as pq

    path = tmp_path / "local" / what
    shutil.copytree(tiny_dataset, path)
    f = sorted((path / "data").glob("*/*.parquet"))[0]
    t = pq.read_table(f)
    if what == "nan":
        col = t.column("observation.state").combine_chunks()
        vals = col.flatten().to_numpy().copy()
        vals[7] = np.nan
        new = pa.FixedSizeListArray.from_arrays(pa.array(vals), col.type.list_size)
        t = t.set_column(t.schema.get_field_index("observation.state"), "observation.state", new)
    elif what == "timestamps":
        ts = t.column("timestamp").to_numpy().copy()
        ts[[3, 4]] = ts[[4, 3]]  # two frames swapped in time
        t = t.set_column(t.schema.get_field_index("timestamp"), "timestamp", pa.array(ts))
    else:  # an undecodable depth image
        col = t.column(DEPTH_KEY).combine_chunks()
        images = col.field("bytes").to_pylist()
        images[2] = b"not an image"
        new = pa.StructArray.from_arrays([pa.array(images, pa.binary()), col.field("path")], fields=list(col.type))
        t = t.set_column(t.schema.get_field_index(DEPTH_KEY), DEPTH_KEY, new)
    pq.write_table(t, f)
    return path


@pytest.mark.parametrize(
    "what, message",
    [
        ("nan", r"observation.state holds NaN/inf in 1 frame\(s\), first frame 0"),
        ("timestamps", "timestamp is off its frame clock"),
        ("depth", "the depth image of frame 2 .* cannot be decoded"),
    ],
)
def test_what_training_would_learn_from_or_crash_on_is_refused(what, message, tiny_dataset, tmp_path):
    """Issue 14: a NaN poisoned the normaliser (FloatingPointError), a bad image was a PIL traceback,
    shuffled timestamps trained silently. The cache build refuses each, names it, and leaves nothing."""
    path = _damaged_copy(tiny_dataset, tmp_path, what)
    cache = tmp_path / "cache"
    with pytest.raises(DatasetError, match=message) as e:
        FrameStore.open(path, cache_dir=cache)
    assert f"dwmp dataset validate {path}" in str(e.value)
    assert not list(cache.iterdir())  # no half-built cache (no .building directory)
