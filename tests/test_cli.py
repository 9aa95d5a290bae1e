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


def test_help_wraps_to_the_terminal_not_the_source():
    # Typer kept the docstring's line breaks after its first paragraph: "unless" ended a line of its own.
    r = dwmp("collect", "--help", env={"COLUMNS": "80"})
    assert r.returncode == 0
    assert any("unless --no-contact-terminates" in line for line in r.stdout.splitlines()), r.stdout


@pytest.mark.parametrize(
    "args,message",
    [
        (("eval", "--scenes", "ceil,stairs"), "unknown scene family"),
        (("eval", "--split", "train"), "unknown split"),
        (("eval", "--policy", "oracle"), "unknown policy"),
        (("eval", "--policy", "teacher:sac"), "unknown walking policy"),
        (("eval", "--policy", "teacher+nosuch"), "no bar residual"),
        (("eval", "--policy", "teacher+"), "name the bar residual"),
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
        "eval", "--policy", "teacher", "--scenes", "ceil", "--split", "seen", "--episodes", "1", "--seed", "0", "--json", str(out),
        env={"COLUMNS": "200"},
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    header = next(line for line in r.stdout.splitlines() if "family" in line)
    assert header.index("clean success") < header.index("success (contacts allowed)") < header.index("contact ")
    assert "clean success 1.00 (contacts allowed 1.00)" in r.stderr  # the progress bar's headline
    data = json.loads(out.read_text())
    assert data["summary"]["ceil"]["episodes"] == 1
    assert data["summary"]["ceil"]["success"] == data["summary"]["ceil"]["clean_success"] == 1.0
    assert data["results"][0]["family"] == "ceil" and data["results"][0]["contacts"] == [] and data["contacts"] == {"ceil": []}


def test_eval_tables_put_clean_success_first_and_name_what_touched():
    """Clean success differs from success with contacts allowed here, so the columns cannot be confused."""
    from rich.console import Console

    from cli.common import contacts_table
    from cli.eval_cmd import results_table
    from dwmp_data.rollout import EpisodeResult, contact_summary, summarise
    from dwmp_data.sim.contacts import ContactEvent

    clean = EpisodeResult("bar", "seen", 0, "success", 200, 0, 1.0, None)
    foot = ContactEvent("left_ankle_roll_link", "bar0", 90, 95, 4)
    results = [clean, EpisodeResult("bar", "seen", 1, "success", 210, 4, 0.5, None, (foot,))] + [clean] * 2
    summary = summarise(results)
    console = Console(record=True, width=200)
    per_family = {f: v["episodes"] for f, v in summary.items()}
    console.print(results_table(summary, "t"), contacts_table(contact_summary(results), per_family, "c"))
    text = console.export_text()
    row = next(line for line in text.splitlines() if line.startswith("│ bar") and "0.75" in line)
    cells = [c.strip() for c in row.strip("│").split("│")]
    assert cells[:6] == ["bar", "4", "0.75", "1.00", "0.25", "0.00"]  # clean, with contacts allowed, contact, fall
    touched = next(line for line in text.splitlines() if "left_ankle_roll_link" in line)
    assert [c.strip() for c in touched.strip("│").split("│")] == ["bar", "bar", "left_ankle_roll_link", "1/4", "4"]
    assert contacts_table(contact_summary([clean]), {"bar": 1}, "c") is None


def test_scene_prints_a_record():
    r = dwmp("scene", "mbar", "--split", "unseen", "--seed", "3")
    assert r.returncode == 0
    rec = json.loads(r.stdout)
    assert rec["family"] == "mbar" and rec["split"] == "unseen" and len(rec["primitives"]) == 3
