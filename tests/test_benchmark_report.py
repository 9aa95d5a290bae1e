"""benchmarks/RESULTS.md is rendered from benchmarks/results/*.json: the committed pair must agree,
and the renderer must rewrite only the generated regions."""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import BENCH
from conftest import load_benchmark as _load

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
            "contacts": [{"obstacle": "bar", "body": "left_ankle_roll_link", "episodes": 1, "steps": 12}] if fam == "bar" else [],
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
    # clean success leads, success with contacts allowed beside it, then who touched what
    assert "| bar | seen | 0 (default) | 4 | **0.50** | 0.75 | 0.25 | 0.25 | 0.00 | bar: left_ankle_roll_link 1/4 |" in text
    assert "| ceil | seen | 0 (default) | 4 | **0.75** | 1.00 | 0.25 | 0.00 | 0.00 | none |" in text
    assert "**not met** (lowest: 0.50, bar seen)" in text  # the verdict comes from the clean numbers
    assert f"`{json.loads(results.read_text())['command']}`" in text  # and the exact command line
    assert report.main([*argv, "--check"]) == 0

    _teacher_record(tmp_path, success=1.0)  # a new run: the report is out of date again
    assert report.main([*argv, "--check"]) == 1
    assert report.main(argv) == 0
    assert "**not met** (lowest: 0.75, ceil seen, bar seen)" in md.read_text()  # clean success is 0.25 below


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


# ------------------------------------------------------------------ world models (issue 11)
compare = _load("world_model_compare")  # its statistics and figure: standard library + matplotlib only


def test_welch_p_value_matches_the_t_tables():
    # two-sided 5 % critical values of Student's t, and the Cauchy case df = 1 (p(|T| > 1) = 1/2)
    for t, df in ((2.776445, 4), (4.302653, 2), (12.7062, 1), (2.042272, 30)):
        assert compare.t_two_sided_p(t, df) == pytest.approx(0.05, abs=1e-5)
    assert compare.t_two_sided_p(1.0, 1) == pytest.approx(0.5)
    assert compare.t_two_sided_p(0.0, 3) == pytest.approx(1.0)
    s = compare.summarize([1.0, 2.0, 3.0, float("nan"), None])
    assert (s["mean"], s["std"], s["n"]) == (2.0, 1.0, 3)  # sample std (ddof = 1), non-finite values dropped
    assert compare.summarize([1.0])["std"] is None
    w = compare.welch(compare.summarize([1.0, 1.1, 0.9]), compare.summarize([1.5, 1.6, 1.4]))
    assert w["df"] == pytest.approx(4.0) and w["t"] == pytest.approx(-6.1237, abs=1e-3) and w["distinct"]
    assert compare.welch(compare.summarize([1.0]), compare.summarize([2.0]))["p"] is None  # one seed: no test


def _metrics(depth: float, temporal: bool, koopman: bool) -> dict:
    m = {"depth_mse": depth, "depth_mse_max": 1.5 * depth, "depth_mse_max_episode": 7, "windows": 8}
    if temporal:
        m |= {"openloop_mse@8": 2 * depth, "openloop_mse@16": 3 * depth, "copy_last_mse@8": 0.02, "copy_last_mse@16": 0.03}
    if koopman:
        m |= {"koopman_mse@1": 0.3, "koopman_mse@16": 0.5, "dmd_mse@1": 0.2, "dmd_mse@16": 0.9, "dmdc_mse@1": 0.19}
        m |= {"copy_last_prop_mse@1": 0.1, "copy_last_prop_mse@16": 1.2}
    return m


def _compare_results() -> dict:
    """A three-seed record built by the script's own aggregation: dwmp clearly best on unseen layouts,
    dreamer and vae within each other's noise."""
    base = {"dwmp": 0.0070, "dreamer": 0.0080, "vae": 0.0081}
    jitter = {0: 0.0, 1: 0.0002, 2: -0.0002}
    runs = {
        m: {
            seed: {
                "run": f"runs/compare/{m}/seed{seed}",
                "train_s": None if seed == 2 else 300.0,
                "seen": _metrics(d + 0.001 + 3 * j, m != "vae", m == "dwmp"),  # noisier on seen layouts
                "unseen": _metrics(d + j, m != "vae", m == "dwmp"),
            }
            for seed, j in jitter.items()
        }
        for m, d in base.items()
    }
    sweep = {
        m: {latent: {0: runs[m][0] | {"unseen": _metrics(0.01 / latent + 0.006, True, m == "dwmp")}} for latent in (2, 8, 16)}
        for m in ("dwmp", "dreamer")
    }
    settings = {"steps": 600, "batch": 16, "seq_len": 32, "latent_dim": 16, "windows": 128}
    res = compare.assemble(settings, runs, sweep)
    res["datasets"] = {
        "seen": {"path": "datasets/local/wm_seen", "frames": 47833, "episodes": 100},
        "unseen": {"path": "datasets/local/wm_unseen", "frames": 17409, "episodes": 30},
    }
    res["png"] = "benchmarks/fig5_depth_recon.png"
    return res


def _render_one(tmp_path: Path, stem: str, benchmark: str, results: dict, args: dict) -> str:
    ns = argparse.Namespace(**args, results=tmp_path / "results" / f"{stem}.json")
    record.write(ns.results, benchmark, ns, results, record.start())
    md = tmp_path / "RESULTS.md"
    md.write_text(PROSE_BEFORE + f"<!-- generated:{stem} -->\nPredates the JSON\n<!-- /generated -->\n" + PROSE_AFTER)
    argv = ["--report", str(md), "--results-dir", str(ns.results.parent)]
    assert report.main(argv) == 0
    assert report.main([*argv, "--check"]) == 0
    text = md.read_text()
    assert "Predates the JSON" not in text and text.startswith(PROSE_BEFORE) and PROSE_AFTER in text
    return text


def test_world_model_compare_renders_seeds_tests_and_the_paper_order(tmp_path):
    res = _compare_results()
    d = res["models"]["dwmp"]["stats"]["unseen"]["depth_mse"]
    assert d["n"] == 3 and d["mean"] == pytest.approx(0.0070) and d["std"] == pytest.approx(0.0002)
    assert "depth_mse_max_episode" not in res["models"]["dwmp"]["stats"]["seen"]  # an episode id, not an error
    compare.plot(res, tmp_path / "fig5.png")
    assert (tmp_path / "fig5.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"

    text = _render_one(tmp_path, "world_model_compare", "world_model_compare", res, {"steps": 600})
    assert "| dwmp | 3 | 300 (2 of 3 trained here) | 0.00800 ± 0.00060 | 0.00700 ± 0.00020 |" in text
    assert "| copy last context frame | 0.02000 ± 0.00000 |" in text
    # dwmp - dreamer on unseen layouts: beyond the noise (bold); dreamer - vae: within it
    assert "| dwmp − dreamer | depth_mse | -0.00100 (-11.1 %), p = 0.111 | **-0.00100 (-12.5 %), p = 0.004** |" in text
    row = next(ln for ln in text.splitlines() if ln.startswith("| dreamer − vae | depth_mse |"))
    assert "**" not in row
    assert (
        "dwmp < dreamer < vae): **holds in the means, does not hold beyond the noise** (beyond the noise: every step at p < 0.05)"
        in text
    )
    assert "| 16 | 0.500 ± 0.000 / 0.500 ± 0.000 | 0.900 ± 0.000 / 0.900 ± 0.000 | — | 1.200" in text  # dmdc@16 absent
    assert "| dwmp | 2 | 1 | 0.00800 | 0.01100 |" in text  # latent sweep, one seed: no ± std
    assert "![Fig. 5 with seeds](fig5_depth_recon.png)" in text
    assert "sample standard deviation over seeds (ddof = 1)" in text


def test_world_model_compare_keeps_rendering_one_seed_results(tmp_path):
    one = {"seen": _metrics(0.0075, True, True), "unseen": _metrics(0.0066, True, True), "train_s": 455.0}
    vae = {"seen": _metrics(0.0075, False, False), "unseen": _metrics(0.0067, False, False), "train_s": None}
    res = {
        "datasets": _compare_results()["datasets"],
        "models": {"dwmp": one, "vae": vae},
    }
    args = {"steps": 1500, "batch": 16, "seq_len": 32, "latent_dim": 16, "windows": 128}
    text = _render_one(tmp_path, "world_model_compare_1500", "world_model_compare", res, args)
    assert "| dwmp | 455 | 0.00750 | 0.00660 | 0.01500 / 0.01320 | 0.02250 / 0.01980 |" in text
    assert "| vae | — | 0.00750 | 0.00670 | — | — |" in text


def _speed_results(new: bool) -> dict:
    inference = {}
    for latent, (d, r) in {2: (0.125, 0.132), 8: (0.110, 0.112), 16: (0.108, 0.109)}.items():
        x = {"dwmp eager": 0.7, "dwmp onnx": d, "dreamer eager": 0.68, "dreamer onnx": r}
        x["onnx_max_abs_diff"] = {"dwmp": 2e-7, "dreamer": 3e-7}
        if new:
            base = {2: 0.104, 8: 0.104, 16: 0.108}[latent]
            x |= {"baseline_ms": base, "dwmp_onnx_vs_baseline": d / base, "regressed": d / base > 1.2}
            x["dwmp_onnx_vs_baseline_per_dreamer"] = (d / base) / (r / {2: 0.103, 8: 0.103, 16: 0.109}[latent])
        inference[latent] = x
    res = {"paper_ms": {2: 1.25, 8: 8.67, 16: 22.12}, "inference": inference, "training": {"dwmp": 1700.0}}
    res["training_threads"] = 2
    if new:
        res |= {"baseline_ms": {2: 0.104, 8: 0.104, 16: 0.108}, "baseline_source": "RESULTS.md 2026-12-13"}
        res["max_regression"] = 1.2
        summary = lambda v: compare.summarize([v])
        res["trained"] = {
            "source": "runs/compare/compare.json",
            "mse_from": "read from the compare JSON",
            "steps": 600,
            "windows": 128,
            "rows": [
                {
                    "kind": "dwmp",
                    "latent": 2,
                    "seed": 0,
                    "seeds": 1,
                    "run": "runs/compare/dwmp-l2/seed0",
                    "step": 600,
                    "onnx_max_abs_diff": 4e-7,
                    "paper_name": "Dreamer-Koopman",
                    "paper_ms": 1.25,
                    "paper_max_mse": 0.023,
                    "depth_mse_max_seen": summary(0.0151),
                    "depth_mse_max_unseen": summary(0.0122),
                    "depth_mse_seen": summary(0.0081),
                    "depth_mse_unseen": None,
                    "onnx_ms": 0.101,
                    "eager_ms": 0.69,
                }
            ],
        }
    return res


def test_world_model_speed_renders_the_baseline_and_table_iv(tmp_path):
    args = {"calls": 2000, "batch": 16, "seq_len": 32, "dataset": "datasets/local/wm_seen", "train_steps": 10}
    text = _render_one(tmp_path, "world_model_speed", "world_model_speed", _speed_results(new=True), args)
    assert "| 2 | 1.25 ms | 0.125 ms | **0.125 ms** (met) | 0.132 ms | 0.95 | 1.20 (0.94) **regressed** | 0.700 ms |" in text
    assert "| 16 | 22.12 ms | 2.212 ms | **0.108 ms** (met) | 0.109 ms | 0.99 | 1.00 (1.00) | " in text
    assert "No regression beyond 1.2×: **not met** (worst 1.20×)" in text
    assert "| Dreamer-Koopman (2) / dwmp | 1.25 ms | **0.101 ms** | 0.690 ms | 0.023 | **0.0122** | 0.0151 | — | 4e-07 |" in text
    assert "| dwmp | 1,700 |" in text


def test_world_model_speed_keeps_rendering_results_without_a_baseline(tmp_path):
    args = {"calls": 2000, "batch": 16, "seq_len": 32, "dataset": "datasets/local/wm_seen", "train_steps": 10}
    text = _render_one(tmp_path, "world_model_speed", "world_model_speed", _speed_results(new=False), args)
    assert "| 8 | 8.67 ms | 0.867 ms | **0.110 ms** (met) | 0.112 ms | 0.98 | 0.700 ms | 0.680 ms | 3e-07 |" in text
    assert "baseline" not in text.lower() and "Table IV: the checkpoints" not in text


def test_koopman_compare_renders_mean_and_sample_std_per_split():
    pred = {"1": 0.2, "16": 0.5}
    runs = [
        {"seed": s, "spectral_radius": 0.99 + 0.001 * s, "eval": {"seen": {"1": v, "16": 2 * v}}}
        for s, v in enumerate((0.1, 0.2, 0.3))
    ]
    res = {
        "baselines": {"seen": {"dmd": pred, "copy-last": {"1": 0.4, "16": 1.6}}},
        "variants": {"default": {"config": {}, "runs": runs}},
    }
    lines = report.RENDERERS["koopman_compare"](res, {"steps": 2000, "windows": 256, "dataset": "d", "unseen": None})
    text = "\n".join(lines)
    assert "| dmd | — | — | 0.200 | 0.500 |" in text
    assert "| Koopman default | 3 | 0.9920 | 0.200 ± 0.100 | 0.400 ± 0.200 |" in text  # sample std (ddof 1)


def test_student_table_merges_only_what_shares_one_table(tmp_path, monkeypatch):
    """Evaluations from different sessions go into one Table III only when they ran on the same
    scenes (identical teacher rows), and runs of one name are averaged only as distinct seeds of
    the same setup."""
    import copy

    monkeypatch.syspath_prepend(str(BENCH))
    st = _load("student_table")
    base = json.loads((BENCH / "results" / "student_eval.json").read_text())
    name = next(n for n in base["results"]["rows"] if n != "teacher")

    def evaluation(seed: int, clean: float, **setup) -> dict:
        rec = copy.deepcopy(base)
        res = rec["results"]
        res["rows"] = {"teacher": res["rows"]["teacher"], name: copy.deepcopy(res["rows"][name])}
        for split in res["rows"][name].values():
            for cell in split.values():
                cell["clean_success"] = clean
        res["policies"] = {"teacher": res["policies"]["teacher"], name: f"runs/s{seed}"}
        info = {"run": f"runs/s{seed}", "representation": "dwmp", "seed": seed, "best_iteration": 35}
        res["runs"] = {name: {**info, "teacher_dataset": "abc", "setup": {"finetune": {"iterations": 50, **setup}}}}
        return rec

    def merge(*recs):
        return st.merge([(tmp_path / f"e{i}.json", r) for i, r in enumerate(recs)])

    out = merge(evaluation(0, 0.4), evaluation(1, 0.6))
    row = out["rows"][name]
    assert row["n"] == 2 and row["seeds"] == [0, 1]
    assert row["mean"]["seen"]["ceil"]["clean_success"] == pytest.approx(0.5)
    assert row["range"]["unseen"]["bar"] == [0.4, 0.6]
    lines = report.RENDERERS["student_table"](out, {})
    assert any(f"{name} (2 seeds)" in line and "(0.40–0.60)" in line for line in lines)

    with pytest.raises(st.TableError, match="seed 1"):
        merge(evaluation(1, 0.4), evaluation(1, 0.6))
    with pytest.raises(st.TableError, match="differ in setup"):
        merge(evaluation(0, 0.4), evaluation(1, 0.6, iterations=20))
    moved = evaluation(1, 0.6)
    moved["results"]["rows"]["teacher"]["seen"]["ceil"]["clean_success"] -= 0.05
    with pytest.raises(st.TableError, match="teacher row differs"):
        merge(evaluation(0, 0.4), moved)
    other = evaluation(1, 0.6)
    other["args"]["difficulty"] = 0.5
    with pytest.raises(st.TableError, match="other scenes"):
        merge(evaluation(0, 0.4), other)
    unrecorded = evaluation(1, 0.6)
    del unrecorded["results"]["runs"]
    with pytest.raises(st.TableError, match="not all with their training setup"):
        merge(evaluation(0, 0.4), unrecorded)


def test_student_eval_says_how_episodes_ended_and_what_touched():
    """An evaluation that recorded its contacts gets a second table: per policy and family, contact,
    fall and timeout rates (seen / unseen) and the bodies that touched, over both splits."""
    rec = json.loads((BENCH / "results" / "student_eval.json").read_text())
    res = rec["results"]
    assert "\n".join(report.RENDERERS["student_eval"](res, {})).count("who touched what") == 0  # older records render as before
    res["contacts"] = {name: {f: [] for f in res["families"]} for name in res["rows"]}
    res["contacts"]["teacher"]["bar"] = [{"obstacle": "bar", "body": "left_ankle_roll_link", "episodes": 30, "steps": 90}]
    text = "\n".join(report.RENDERERS["student_eval"](res, {}))
    t = res["rows"]["teacher"]
    bar = f"{t['seen']['bar']['contact']:.2f} / {t['unseen']['bar']['contact']:.2f}"
    assert f"| teacher | bar | {bar} |" in text
    assert "bar: left_ankle_roll_link 30/40 |" in text  # 20 episodes per split, both splits
    assert "| teacher | ceil |" in text and text.count("| none |") == len(res["rows"]) * len(res["families"]) - 1


def test_a_student_labelled_by_another_teacher_is_another_setup(monkeypatch, tmp_path):
    """Runs are averaged as seeds only with the same labeller: a bar residual or the bar search in
    the run's settings is part of its setup; the default teacher's runs keep the setup they had."""
    monkeypatch.syspath_prepend(str(BENCH))
    ev = _load("student_eval")
    settings = {"finetune": {"seed": 3, "threads": 1, "iterations": 50}, "student": {}, "env": {}, "walking_policy": "fastsac"}
    ck = {"settings": settings, "iteration": 35, "teacher_dataset": {"identity": "abc"}}
    plain = ev.run_record(str(tmp_path), ck, "dwmp")
    assert plain["seed"] == 3 and "labeller" not in plain["setup"] and "threads" not in plain["setup"]["finetune"]
    searched = {**settings, "bar_residual": "bar_wip", "bar_search": {"candidates": 16}}
    rec = ev.run_record(str(tmp_path), {**ck, "settings": searched}, "dwmp")
    assert rec["setup"]["labeller"] == {"walking_policy": "fastsac", "bar_residual": "bar_wip", "bar_search": {"candidates": 16}}
    assert rec["setup"] != plain["setup"]
    # a setting added since, at the default that reproduces the old runs, leaves the setup as it was
    later = {**settings, "finetune": {**settings["finetune"], "nll_beta": 0.0, "nll_beta_per": "joint"}}
    assert ev.run_record(str(tmp_path), {**ck, "settings": later}, "dwmp")["setup"] == plain["setup"]
    beta = {**settings, "finetune": {**settings["finetune"], "nll_beta": 1.0, "nll_beta_per": "step"}}
    assert ev.run_record(str(tmp_path), {**ck, "settings": beta}, "dwmp")["setup"]["finetune"]["nll_beta"] == 1.0


def test_slit_crossing_reads_the_turn_at_the_wall_and_renders_it():
    slit = _load("student_slit")
    u = np.linspace(-1.0, 0.5, 16)
    heading = np.radians(np.where(u < -0.5, 0.0, -88.0))  # turned (either way) before the wall
    lateral = np.full(16, 0.03)
    turned = slit.at_wall({"u": u, "heading": heading, "lateral": lateral})
    assert turned["turn_error_deg"] == pytest.approx(2.0) and turned["offset_m"] == pytest.approx(0.03)
    assert turned["turned_m"] == pytest.approx(0.5)  # where the heading first came within 20 degrees of sideways
    facing = slit.at_wall({"u": u, "heading": np.zeros(16), "lateral": -lateral})
    assert facing["turn_error_deg"] == pytest.approx(90.0) and facing["offset_m"] == pytest.approx(0.03)
    assert np.isnan(facing["turned_m"])
    assert slit.at_wall({"u": u - 2.0, "heading": heading, "lateral": lateral}) is None  # never reached it

    class R:
        def __init__(self, clean):
            self.clean_success, self.outcome = clean, "success"

    s = slit.summary([turned, facing, None], [R(True), R(False), R(False)])
    assert s["reached_wall"] == pytest.approx(2 / 3) and s["sideways"] == 0.5 and s["success"] == 1.0
    rows = {"teacher": {"seen": s, "unseen": slit.summary([None], [R(False)])}}
    res = {"rows": rows, "policies": {"teacher": "t"}, "episodes": 3, "sideways_deg": 20.0, "png": "p.png"}
    text = "\n".join(report.RENDERERS["student_slit"](res, {}))
    assert (
        "| teacher | **0.33** / 1.00 · 0.50 sideways · 46° · 3.0 cm · turned 0.50 m before | **0.00** / 1.00 · never at the wall |"
        in text
    )
    assert "at which the heading first came within 20° of sideways" in text
    never = slit.summary([facing], [R(False)])
    assert never["median_turned_m"] is None
    rows = {"teacher": {"seen": never, "unseen": never}}
    assert "· 90° · 3.0 cm · never turned |" in "\n".join(report.RENDERERS["student_slit"]({**res, "rows": rows}, {}))
    # results from before the turn was measured render as they did
    old = {k: v for k, v in s.items() if k != "median_turned_m"}
    text = "\n".join(report.RENDERERS["student_slit"]({**res, "rows": {"teacher": {"seen": old, "unseen": old}}}, {}))
    assert "· 3.0 cm |" in text and "first came within" not in text


def test_ceil_clearance_is_the_distance_to_the_ceiling_and_renders(g1_assets):
    """student_ceil's clearance is the robot's smallest geom distance to the ceiling (forward kinematics
    of the recorded pose): the G1 standing under a ceiling, lowered below it, clears it by between the
    gaps its geoms' centres and their bounding spheres leave; the summary and the table read it."""
    import mujoco

    from dwmp_data.sim.env import EnvConfig, G1ObstacleEnv
    from dwmp_data.sim.scenes import make_scene
    from dwmp_data.spec import PRIVILEGED

    ceil = _load("student_ceil")
    scene = make_scene("ceil", "seen", 2_000_000, 0.0)
    roof = next(x for x in scene.components if x.kind == "ceil")
    env = G1ObstacleEnv(EnvConfig(render_depth=False))
    obs = env.reset(scene)
    priv = obs.privileged.copy()
    pos = priv[PRIVILEGED.slices["base_pos_w"]]
    pos[:2] = roof.center
    pos[2] -= 0.4  # the standing G1 is taller than a 1.15-1.2 m underside; lowered, it is under it
    far = obs.privileged.copy()

    class Ep:
        state = np.stack([obs.state] * 3)
        privileged = np.stack([priv, far, far])

        def __len__(self):
            return 3

    c = ceil.clearance(Ep(), scene, np.array([True, False, True]))
    assert np.isnan(c[1]) and c[2] == ceil.FAR  # where it starts, metres away: beyond the resolved range
    d = env.d
    d.qpos[0:3] = pos
    mujoco.mj_kinematics(env.m, d)
    geoms = [g for g in env.idx.robot_geoms if env.m.geom_contype[g] or env.m.geom_conaffinity[g]]
    centres = max(d.geom_xpos[g][2] for g in geoms)
    spheres = max(d.geom_xpos[g][2] + env.m.geom_rbound[g] for g in geoms)
    assert roof.params["underside"] - spheres <= c[0] <= roof.params["underside"] - centres
    assert 0.0 < c[0] < ceil.FAR
    curves = [
        {"clearance": c, "under_z": np.array([0.6, np.nan, 0.7]), "in_view_m": 1.2, "down_m": 0.5},
        {"clearance": np.full(3, np.nan), "under_z": np.full(3, np.nan), "in_view_m": np.nan, "down_m": np.nan},
    ]

    class R:
        clean_success, outcome = True, "success"

    s = ceil.summary(curves, [R(), R()])
    assert s["reached"] == 0.5 and s["mean_pelvis_z_under"] == pytest.approx(0.65) and s["touched"] == 0.0
    rows = {"teacher": {"seen": s, "unseen": ceil.summary(curves[1:], [R()])}}
    res = {"rows": rows, "policies": {"teacher": "t"}, "episodes": 2, "window_m": 1.0, "png": "p.png"}
    text = "\n".join(report.RENDERERS["student_ceil"](res, {}))
    cell = f"**1.00** / 1.00 · {100 * min(c[0], c[2]):.1f} cm · 0.00 touched · pelvis 0.650 m · in view 1.20 m · down 0.50 m"
    assert f"| teacher | {cell} | **1.00** / 1.00 · never under the ceiling |" in text


def test_the_ceiling_comes_into_view_before_its_face_and_the_crouch_is_timed(g1_assets):
    """student_ceil's timing: the ceiling is out of the camera's view from 3.5 m and in it 0.3 m
    before its near face (clean depth of the recorded pose); the pelvis is "down" where it first
    gets below DOWN_Z."""
    from dwmp_data.sim.env import EnvConfig, G1ObstacleEnv
    from dwmp_data.sim.scenes import make_scene
    from dwmp_data.spec import PRIVILEGED

    ceil = _load("student_ceil")
    scene = make_scene("ceil", "seen", 0, 0.0)
    roof = scene.components[0]
    obs = G1ObstacleEnv(EnvConfig(render_depth=False)).reset(scene)
    poses, face = [], np.array([3.5, 0.3, -0.1])
    for f in face:
        p = obs.privileged.copy()
        p[PRIVILEGED.slices["base_pos_w"]][:2] = np.asarray(roof.center) - (roof.half_depth + f) * roof.normal
        half = roof.yaw / 2
        p[PRIVILEGED.slices["base_quat_w"]] = [np.cos(half), 0.0, 0.0, np.sin(half)]
        poses.append(p)

    class Ep:
        state = np.stack([obs.state] * 3)
        privileged = np.stack(poses)

    assert ceil.in_view(Ep(), scene, face) == pytest.approx(0.3)
    assert np.isnan(ceil.in_view(Ep(), scene, np.array([3.5, -0.1, -0.2])))  # never in view before the face
    z = np.array([0.78, 0.77, 0.70, 0.66, 0.65])
    assert ceil.down_at(np.array([1.0, 0.8, 0.6, 0.4, 0.2]), z) == pytest.approx(0.4)
    assert np.isnan(ceil.down_at(np.linspace(1, 0, 5), np.full(5, 0.78)))


def test_student_curves_pool_a_names_seeds_at_the_iterations_all_of_them_have(tmp_path):
    """Runs given one name are drawn as their mean with the range shaded, over common iterations."""
    import matplotlib

    matplotlib.use("Agg")
    sc = _load("student_curves")
    runs = []
    for seed, (clean, extra) in enumerate(((0.1, True), (0.3, False))):
        rows = [{"iteration": i, "rollout_s": 60.0, "update_s": 60.0, "bc_teacher": -5.0 - seed} for i in (1, 2, 3)]
        rows[1].update(eval_clean_success=clean, eval_success=0.5)
        if extra:
            rows[2].update(eval_clean_success=0.9, eval_success=0.9)  # only one seed evaluated at 3
        f = tmp_path / f"s{seed}.jsonl"
        f.write_text("".join(json.dumps(r) + "\n" for r in rows))
        runs.append(sc.curves(sc.read(f)))
    its, mean, lo, hi = sc.pooled(runs, "clean")
    assert its == [2] and mean[0] == pytest.approx(0.2) and (lo[0], hi[0]) == (0.1, 0.3)
    assert runs[0]["wall"] == {1: 2.0, 2: 4.0, 3: 6.0}
    assert sc.pooled(runs, "bc_teacher")[1].tolist() == [-5.5, -5.5, -5.5]
