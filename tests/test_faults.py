"""Bad output places (issue 14): a file where a directory must be, a directory where a file must be,
a read-only place. Each is one line and exit 2 before any work, and nothing is written."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

CLI = [sys.executable, "-m", "cli.main"]
ROOT = Path(__file__).parents[1]


def _run(*args) -> tuple[int, str]:
    env = dict(os.environ, COLUMNS="300", HF_HUB_OFFLINE="1")
    r = subprocess.run([*CLI, *map(str, args)], capture_output=True, text=True, timeout=300, env=env, cwd=ROOT)
    return r.returncode, r.stdout + r.stderr


def _one_line_error(code: int, text: str, *want: str) -> None:
    assert code == 2 and text.count("error:") == 1 and "Traceback" not in text, text
    for w in want:
        assert w in " ".join(text.split()), (w, text)


@pytest.fixture
def a_file(tmp_path) -> Path:
    f = tmp_path / "notes.txt"
    f.write_text("not a directory")
    return f


def test_collect_root_that_is_a_file(a_file):
    code, text = _run("collect", "--scenes", "ceil", "--episodes", "1", "--root", a_file, "--repo-id", "local/x")
    _one_line_error(code, text, f"{a_file} is a file, not a directory")
    assert a_file.read_text() == "not a directory"


def test_pretrain_out_below_a_file(a_file, tiny_dataset):
    code, text = _run("pretrain", "--dataset", tiny_dataset, "--out", a_file / "run", "--steps", "1")
    _one_line_error(code, text, f"{a_file} is a file, not a directory")


def test_export_to_a_directory_and_below_a_file(tiny_dataset, tmp_path, a_file):
    code, text = _run("export-mcap", "--dataset", tiny_dataset, "--episode", "0", "--out", tmp_path)
    _one_line_error(code, text, f"{tmp_path} is a directory; give a file name")
    code, text = _run("export-mcap", "--dataset", tiny_dataset, "--episode", "0", "--out", a_file / "ep.mcap")
    _one_line_error(code, text, f"{a_file} is a file, not a directory")


def test_eval_json_below_a_file_fails_before_simulating(a_file):
    code, text = _run("eval", "--policy", "teacher", "--scenes", "ceil", "--episodes", "1", "--json", a_file / "r.json")
    _one_line_error(code, text, f"{a_file} is a file, not a directory")
    assert "ceil" not in text.split("error:")[0]  # no results table was printed: nothing was simulated


def test_inspect_save_below_a_file(tiny_dataset, a_file):
    code, text = _run("inspect", "episode", "--dataset", tiny_dataset, "--episode", "0", "--save", a_file / "x.rrd")
    _one_line_error(code, text, f"{a_file} is a file, not a directory")


def _read_only_dir() -> Path | None:
    """A directory this process cannot create files in (even as root): sysfs, where mounted read-only."""
    p = Path("/sys/dwmp-fault-test")
    try:
        p.mkdir()
    except OSError:
        return p
    p.rmdir()
    return None


@pytest.mark.skipif(_read_only_dir() is None, reason="no read-only place to write into on this machine")
def test_collect_into_a_read_only_place():
    code, text = _run("collect", "--scenes", "ceil", "--episodes", "1", "--root", _read_only_dir(), "--repo-id", "local/x")
    _one_line_error(code, text, "cannot write the dataset")
