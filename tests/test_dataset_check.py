"""dwmp dataset info / validate on good and damaged copies of a real dataset."""

import os
import re
import shutil
import subprocess
import sys

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from dwmp_data.dataset_check import dataset_info, validate

CLI = [sys.executable, "-m", "cli.main", "dataset"]


def _copy(src, tmp_path):
    dst = tmp_path / "local" / "copy"
    shutil.copytree(src, dst)
    return dst, sorted((dst / "data").glob("*/*.parquet"))[0]


def test_info_counts_and_cli(tiny_dataset):
    info = dataset_info(tiny_dataset)
    assert info["episodes"] == 4 and set(info["families"]) == {"ceil", "narrow"}
    assert info["families"]["ceil"]["episodes"] == 2 and info["phases"] == {"teacher": 4}
    r = subprocess.run([*CLI, "info", str(tiny_dataset), "--hash"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and "content hash" in r.stdout and "narrow" in r.stdout
    r = subprocess.run([*CLI, "validate", str(tiny_dataset)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and "valid" in r.stdout


def test_nan_and_timestamps_are_reported(tiny_dataset, tmp_path):
    path, f = _copy(tiny_dataset, tmp_path)
    t = pq.read_table(f)
    state = t.column("observation.state").combine_chunks()
    vals = state.flatten().to_numpy().copy()
    vals[5] = np.nan
    t = t.set_column(
        t.schema.get_field_index("observation.state"),
        "observation.state",
        pa.FixedSizeListArray.from_arrays(pa.array(vals), state.type.list_size),
    )
    ts = t.column("timestamp").to_numpy().copy()
    ts[3] += 0.5
    t = t.set_column(t.schema.get_field_index("timestamp"), "timestamp", pa.array(ts))
    pq.write_table(t, f)
    problems = validate(path)
    assert any("NaN" in p and "observation.state" in p for p in problems)
    assert any("timestamp" in p for p in problems)
    r = subprocess.run([*CLI, "validate", str(path)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 1 and "NaN" in r.stderr


def test_truncated_file_is_reported_not_raised(tiny_dataset, tmp_path):
    path, f = _copy(tiny_dataset, tmp_path)
    f.write_bytes(f.read_bytes()[:-100])
    problems = validate(path)
    assert any("unreadable parquet" in p for p in problems)


def test_missing_dataset(tmp_path):
    assert "not a LeRobot dataset" in validate(tmp_path)[0]


def _as_written_before_contact_columns(src, tmp_path):
    """A copy of ``src`` as dwmp wrote datasets before it recorded episode.contacts and
    episode.contact_terminates: no such columns, features, statistics."""
    import json

    from dwmp_data.features import LATER_META_COLUMNS
    from dwmp_data.lerobot_io import write_checkpoint

    path, _ = _copy(src, tmp_path)
    for f in [*(path / "data").glob("*/*.parquet"), *(path / "meta" / "episodes").glob("*/*.parquet")]:
        t = pq.read_table(f)
        keep = [c for c in t.column_names if not any(c == k or c.startswith(f"stats/{k}/") for k in LATER_META_COLUMNS)]
        pq.write_table(t.select(keep), f)
    for name in ("info.json", "stats.json"):
        doc = json.loads((path / "meta" / name).read_text())
        feats = doc["features"] if name == "info.json" else doc
        for k in LATER_META_COLUMNS:
            feats.pop(k, None)  # stats.json has no string columns
        (path / "meta" / name).write_text(json.dumps(doc, indent=4))
    write_checkpoint(path)
    return path


def test_a_dataset_from_before_contact_columns_reads_validates_and_refuses_appending(tiny_dataset, tmp_path):
    import pytest

    from cli.policies import policy_factory
    from dwmp_data.collect import CollectPlan, collect_to_dataset
    from dwmp_data.errors import DatasetError
    from dwmp_data.lerobot_io import _lerobot, episode_table
    from dwmp_data.rollout import EpisodeResult
    from dwmp_data.sampler import read_dataset_episode
    from dwmp_data.sim.env import EnvConfig

    path = _as_written_before_contact_columns(tiny_dataset, tmp_path)
    assert "episode.contacts" not in pq.read_schema(sorted((path / "data").glob("*/*.parquet"))[0]).names
    assert validate(path) == []
    info = dataset_info(path)
    assert info["episodes"] == 4 and info["contacts"] == {"ceil": [], "narrow": []}
    assert _lerobot()("local/copy", root=path, video_backend="pyav").num_episodes == 4
    ep = read_dataset_episode(path, 1)
    assert ep.meta.contacts is None and ep.meta.contact_terminates is None and EpisodeResult.of(ep.meta).contacts == ()
    r = subprocess.run([*CLI, "info", str(path), "--episode", "1"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and "not recorded" in r.stdout, r.stderr[-2000:]
    before = episode_table(path)
    plan = CollectPlan(("ceil", "narrow"), "seen", 0)
    with pytest.raises(
        DatasetError, match=re.escape("written before dwmp recorded episode.contact_terminates, episode.contacts")
    ):
        collect_to_dataset(plan, 5, policy_factory("teacher", "0"), EnvConfig(), 0, path, "local/copy", resume=True)
    assert episode_table(path) == before and validate(path) == []


def test_info_shows_which_body_touched_which_obstacle(tmp_path, g1_assets):
    import dataclasses
    import json

    from conftest import BlindWalker, collect_env

    from dwmp_data.collect import CollectPlan, collect_to_dataset

    path = tmp_path / "local" / "blind"
    cfg = dataclasses.replace(collect_env(), contact_terminates=False, max_time_s=6.0)
    collect_to_dataset(CollectPlan(("narrow",), "seen", 0), 1, BlindWalker, cfg, 0, path, "local/blind", log=lambda *_: None)
    rows = dataset_info(path)["contacts"]["narrow"]
    assert len(rows) > 1 and {r["obstacle"] for r in rows} == {"narrow:wall_left", "narrow:wall_right"}
    assert all(r["episodes"] == 1 and r["steps"] >= 1 and r["body"].endswith("_link") for r in rows)
    r = subprocess.run(
        [*CLI, "info", str(path)], capture_output=True, text=True, timeout=120, env={**os.environ, "COLUMNS": "200"}
    )
    assert r.returncode == 0 and "obstacle contacts" in r.stdout and rows[0]["body"] in r.stdout, r.stderr[-2000:]
    r = subprocess.run([*CLI, "info", str(path), "--episode", "0", "--json"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    shown = json.loads(r.stdout)
    assert shown["episode_index"] == 0 and shown["contact_terminates"] is False
    assert {e["obstacle"] for e in shown["contacts"]} == {"narrow0:wall_left", "narrow0:wall_right"}
    assert sum(e["steps"] for e in shown["contacts"]) >= shown["contact_steps"] > 1
    r = subprocess.run([*CLI, "info", str(path), "--episode", "9"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "no episode 9" in r.stderr


def test_validate_catches_what_resume_refuses(tiny_dataset, tmp_path):
    """Issue 14: an episode written twice (two writers at once) passes stock loading but not resume."""
    from dwmp_data.collect import CollectPlan, pending_items
    from dwmp_data.errors import DatasetError
    from dwmp_data.lerobot_io import EpisodeWriter, episode_table
    from dwmp_data.sampler import read_dataset_episode

    path, _ = _copy(tiny_dataset, tmp_path)
    assert validate(path) == []
    ep = read_dataset_episode(path, 1, cache_dir=tmp_path / "cache")
    w = EpisodeWriter(path, "local/copy", "resume", log=lambda *_: None)
    w.write(ep)  # plan item 1 again, as the second of two concurrent --resume runs would
    w.close()
    problems = validate(path)
    assert any("plan index 1 appears twice (also episode 1)" in p for p in problems), problems
    assert any(f"seed {ep.meta.seed}" in p and "appears twice" in p for p in problems), problems
    rows = episode_table(path)
    plan = CollectPlan(("ceil", "narrow"), rows[0]["split"], rows[0]["seed"], rows[0]["difficulty"])
    with pytest.raises(DatasetError, match="appears twice"):
        pending_items(plan, len(rows), rows)  # ... and resume refuses exactly this


def test_info_on_a_killed_dataset_names_the_file_and_the_way_back(tiny_dataset, tmp_path):
    """Issue 14: `dataset info` said "Parquet magic bytes not found", no file, no hint that --resume recovers it."""
    from dwmp_data.lerobot_io import write_checkpoint

    path, f = _copy(tiny_dataset, tmp_path)
    write_checkpoint(path)  # as a writer does before appending ...
    f.write_bytes(f.read_bytes()[:-100])  # ... then it died mid-write: the file differs from the checkpoint
    r = subprocess.run([*CLI, "info", str(path)], capture_output=True, text=True, timeout=120)
    err = " ".join(r.stderr.split())
    assert r.returncode == 2 and "Traceback" not in r.stderr and err.count("error:") == 1, r.stderr
    assert f.name in err and "unreadable parquet" in err and "--resume" in err and "last checkpoint" in err, err


def test_validate_of_another_schema_speaks_as_validate_not_as_collect(tiny_dataset, tmp_path):
    import json

    path, _ = _copy(tiny_dataset, tmp_path)
    info = json.loads((path / "meta" / "info.json").read_text())
    del info["features"]["observation.privileged"]
    (path / "meta" / "info.json").write_text(json.dumps(info))
    (problem,) = validate(path)
    assert "observation.privileged: have missing" in problem and "dwmp cannot read it" in problem
    assert "--repo-id" not in problem  # collect's advice, not validate's
