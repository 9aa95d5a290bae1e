"""A dwmp dataset in the tools users already have: lerobot-edit-dataset, lerobot-dataset-viz, Rerun."""

import os
import subprocess
import sys
from pathlib import Path

from dwmp_data.dataset_check import validate
from dwmp_data.lerobot_io import _lerobot, episode_table

BIN = Path(sys.executable).parent


def _meta(path):
    return [(r["family"], r["seed"], r["outcome"], r["plan_index"], r["length"]) for r in episode_table(path)]


def test_metadata_survives_delete_split_and_merge(tiny_dataset, tmp_path):
    from lerobot.datasets.dataset_tools import merge_datasets, split_dataset

    src = _meta(tiny_dataset)
    env = dict(os.environ, HF_HUB_OFFLINE="1")
    r = subprocess.run(
        [
            str(BIN / "lerobot-edit-dataset"),
            "--repo_id",
            "local/tiny",
            "--root",
            str(tiny_dataset),
            "--new_repo_id",
            "local/deleted",
            "--new_root",
            str(tmp_path / "deleted"),
            "--operation.type",
            "delete_episodes",
            "--operation.episode_indices",
            "[1]",
        ],
        capture_output=True,
        text=True,
        env=env,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr[-2000:]
    assert _meta(tmp_path / "deleted") == [src[0], *src[2:]]
    assert validate(tmp_path / "deleted") == []

    LR = _lerobot()
    parts = split_dataset(LR("local/tiny", root=tiny_dataset), {"a": [0, 1], "b": [2, 3]}, output_dir=tmp_path / "split")
    assert _meta(parts["a"].root) == src[:2] and _meta(parts["b"].root) == src[2:]
    merged = merge_datasets(
        [LR("local/deleted", root=tmp_path / "deleted"), parts["b"]], "local/merged", output_dir=tmp_path / "merged"
    )
    assert _meta(merged.root) == [src[0], *src[2:], *src[2:]]


def test_lerobot_dataset_viz_saves_a_recording(tiny_dataset, tmp_path):
    env = dict(os.environ, HF_HUB_OFFLINE="1")
    r = subprocess.run(
        [
            str(BIN / "lerobot-dataset-viz"),
            "--repo-id",
            "local/tiny",
            "--root",
            str(tiny_dataset),
            "--episode-index",
            "0",
            "--save",
            "1",
            "--output-dir",
            str(tmp_path),
            "--num-workers",
            "0",
        ],
        capture_output=True,
        text=True,
        env=env,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr[-2000:]
    rrd = list(tmp_path.glob("*.rrd"))
    assert len(rrd) == 1
    from rerun.chunk import RrdReader

    paths = {c.entity_path for c in RrdReader(str(rrd[0])).stream().to_chunks()}
    assert any("depth" in p for p in paths) and any("action" in p for p in paths)


def test_rerun_lerobot_reader_streams_the_dataset(tiny_dataset):
    import rerun as rr
    from rerun.experimental import LeRobotReader

    reader = LeRobotReader(str(tiny_dataset))
    assert list(reader.episodes()) == [0, 1, 2, 3]
    rows = {}
    for c in reader.stream(0).to_chunks():
        rows[c.entity_path] = rows.get(c.entity_path, 0) + c.num_rows
    length = episode_table(tiny_dataset)[0]["length"]
    assert rows["/observation.depth"] == length
    assert rows["/observation.state"] in (length, length + 1)  # + a static row of slot names
    assert rr.__version__.startswith("0.41")
