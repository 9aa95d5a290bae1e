"""The ``dwmp`` command as users run it: a subprocess, real exit codes and messages."""

import json
import os
import subprocess
import sys

import pytest


def dwmp(*args, env=None, cwd=None):
    full = dict(os.environ, **(env or {}))
    return subprocess.run(
        [sys.executable, "-m", "cli.main", *args], capture_output=True, text=True, env=full, cwd=cwd, timeout=600
    )


def test_help_lists_every_command():
    r = dwmp("--help")
    assert r.returncode == 0
    for cmd in ("assets", "eval", "scene"):
        assert cmd in r.stdout


@pytest.mark.parametrize(
    "args,message",
    [
        (("eval", "--scenes", "ceil,stairs"), "unknown scene family"),
        (("eval", "--split", "train"), "unknown split"),
        (("eval", "--policy", "oracle"), "unknown policy"),
        (("eval", "--policy", "teacher:sac"), "unknown walking policy"),
        (("eval", "--exploration", "9"), "exploration levels"),
        (("scene", "stairs"), "unknown scene family"),
    ],
)
def test_bad_input_is_one_clear_error(args, message, g1_assets):
    r = dwmp(*args)
    assert r.returncode == 2
    assert message in " ".join(r.stderr.split())
    assert "Traceback" not in r.stderr


def test_bad_seed_is_rejected():
    r = dwmp("eval", "--seed", "-1")
    assert r.returncode == 2 and "--seed" in r.stderr


def test_missing_assets_say_how_to_get_them(tmp_path):
    r = dwmp("eval", "--scenes", "ceil", "--episodes", "1", env={"DWMP_HOME": str(tmp_path)})
    assert r.returncode == 2 and "dwmp assets" in " ".join(r.stderr.split())


def test_eval_prints_table_and_writes_json(tmp_path, g1_assets):
    out = tmp_path / "res.json"
    r = dwmp(
        "eval", "--policy", "teacher", "--scenes", "ceil", "--split", "seen", "--episodes", "1", "--seed", "0", "--json", str(out)
    )
    assert r.returncode == 0, r.stderr
    assert "ceil" in r.stdout and "success" in r.stdout
    data = json.loads(out.read_text())
    assert data["summary"]["ceil"]["episodes"] == 1
    assert data["summary"]["ceil"]["success"] == 1.0
    assert data["results"][0]["family"] == "ceil"


def test_scene_prints_a_record():
    r = dwmp("scene", "mbar", "--split", "unseen", "--seed", "3")
    assert r.returncode == 0
    rec = json.loads(r.stdout)
    assert rec["family"] == "mbar" and rec["split"] == "unseen" and len(rec["primitives"]) == 3
