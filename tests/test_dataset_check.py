"""dwmp dataset info / validate on good and damaged copies of a real dataset."""

import shutil
import subprocess
import sys

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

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
