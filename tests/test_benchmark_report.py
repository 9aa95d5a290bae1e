"""benchmarks/RESULTS.md is rendered from benchmarks/results/*.json: the committed pair must agree,
and the renderer must rewrite only the generated regions."""

from __future__ import annotations

import argparse
import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parents[1] / "benchmarks"


def _load(name: str):
    spec = importlib.util.spec_from_file_location(f"bench_{name}", BENCH / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


report = _load("report")
record = _load("_record")


def test_committed_results_md_matches_its_json():
    r = subprocess.run(
        [sys.executable, str(BENCH / "report.py"), "--check"], capture_output=True, text=True, timeout=60, check=False
    )
    assert r.returncode == 0, r.stdout + r.stderr


def _teacher_record(tmp_path: Path, success: float) -> Path:
    """A results file written by the scripts' own writer, for two families at the default difficulty."""
    rows = [
        {
            "family": fam,
            "split": "seen",
            "difficulty": 0.0,
            "what": "default",
            "episodes": 4,
            "success": s,
            "contact": 0.25,
            "fall": 1 - s,
            "timeout": 0.0,
            "clean_success": s - 0.25,
        }
        for fam, s in (("ceil", 1.0), ("bar", success))
    ]
    args = argparse.Namespace(episodes=4, hard_episodes=0, seed=0, results=tmp_path / "results" / "tiny.json")
    record.write(args.results, "teacher_eval", args, {"rows": rows, "target_success": 0.9}, record.start())
    return args.results


PROSE_BEFORE = "# Results\n\nHand-written introduction.\n\n"
PROSE_AFTER = "\nHand-written interpretation that must survive.\n"
STALE = "<!-- generated:tiny -->\n| stale | table |\n<!-- /generated -->\n"
KEPT = "<!-- generated:not_run_yet -->\nold hand-copied numbers\n<!-- /generated -->\n"


def test_renderer_rewrites_only_the_regions(tmp_path):
    results = _teacher_record(tmp_path, success=0.75)
    md = tmp_path / "RESULTS.md"
    md.write_text(PROSE_BEFORE + STALE + PROSE_AFTER + KEPT)
    argv = ["--report", str(md), "--results-dir", str(results.parent)]

    assert report.main([*argv, "--check"]) == 1  # stale region: the check fails and writes nothing
    assert "| stale | table |" in md.read_text()
    assert report.main(argv) == 0
    text = md.read_text()
    assert text.startswith(PROSE_BEFORE) and PROSE_AFTER in text
    assert KEPT in text  # no JSON for it: kept as written, not an error
    assert "| stale | table |" not in text
    assert "| bar | seen | 0 (default) | 4 | 0.75 | 0.25 | 0.25 | 0.00 | 0.50 |" in text
    assert "**not met** (lowest: 0.75, bar seen)" in text  # the verdict comes from the numbers
    assert f"`{json.loads(results.read_text())['command']}`" in text  # and the exact command line
    assert report.main([*argv, "--check"]) == 0

    _teacher_record(tmp_path, success=1.0)  # a new run: the report is out of date again
    assert report.main([*argv, "--check"]) == 1
    assert report.main(argv) == 0
    assert "**met** (lowest: 1.00, ceil seen, bar seen)" in md.read_text()


def test_results_without_a_region_or_renderer_are_errors(tmp_path):
    results = _teacher_record(tmp_path, success=1.0)
    md = tmp_path / "RESULTS.md"
    md.write_text(PROSE_BEFORE)  # forgot the region
    assert report.main(["--check", "--report", str(md), "--results-dir", str(results.parent)]) == 2

    rec = json.loads(results.read_text())
    results.write_text(json.dumps(dict(rec, benchmark="no_such_benchmark")))
    md.write_text(PROSE_BEFORE + STALE)
    assert report.main(["--check", "--report", str(md), "--results-dir", str(results.parent)]) == 2


@pytest.mark.parametrize(
    "text",
    [
        "<!-- generated:a -->\nx\n",
        "x\n<!-- /generated -->\n",
        "<!-- generated:a -->\n<!-- generated:b -->\n<!-- /generated -->\n",
    ],
)
def test_unpaired_markers_are_refused(text):
    with pytest.raises(report.ReportError):
        report.check_markers(text)
