"""dwmp collect: the real LeRobot format, determinism, interruption and resume, clear errors."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import TINY, BlindWalker, collect_env, collect_tiny

from dwmp_data.collect import CollectPlan, simulate
from dwmp_data.dataset_check import content_hash, validate
from dwmp_data.lerobot_io import DEPTH_KEY, EpisodeWriter, _lerobot, episode_table
from dwmp_data.sim.env import EnvConfig, G1ObstacleEnv
from dwmp_data.spec import ACTION, STATE

CLI = [sys.executable, "-m", "cli.main"]


def collect_cli(root, *extra, episodes=TINY["episodes"]):
    return [
        *CLI,
        "collect",
        "--policy",
        "teacher",
        "--scenes",
        ",".join(TINY["families"]),
        "--split",
        TINY["split"],
        "--episodes",
        str(episodes),
        "--seed",
        str(TINY["seed"]),
        "--root",
        str(root),
        "--repo-id",
        "local/tiny",
        "--exploration",
        "all",
        *extra,
    ]


def test_stock_lerobot_reads_what_was_simulated(tiny_dataset):
    ds = _lerobot()("local/tiny", root=tiny_dataset, video_backend="pyav")
    assert ds.num_episodes == 4 and ds.fps == 50
    assert ds.meta.features["observation.state"]["names"] == STATE.names
    assert ds.meta.features["action"]["names"] == ACTION.names
    assert ds.meta.features[DEPTH_KEY]["info"]["is_depth_map"] is True
    # Re-simulate plan item 1 and compare frame by frame: same physics, same depth to the millimetre.
    from cli.policies import make_policy

    item = CollectPlan(TINY["families"], TINY["split"], TINY["seed"]).item(1)
    ep = simulate(item, G1ObstacleEnv(collect_env()), make_policy("teacher", "all"), "teacher")
    row = episode_table(tiny_dataset)[1]
    assert row["length"] == len(ep) and row["family"] == "narrow" and row["seed"] == item.seed
    for t in (0, 7, len(ep) - 1):
        frame = ds[row["from"] + t]
        np.testing.assert_array_equal(frame[DEPTH_KEY][0].numpy(), ep.depth_mm[t])
        np.testing.assert_array_equal(frame["observation.state"].numpy(), ep.state[t])
        np.testing.assert_array_equal(frame["action"].numpy(), ep.action[t])
        assert frame["episode.family"] == "narrow" and frame["episode.phase"] == "teacher"
    assert bool(ds[row["to"] - 1]["next.done"]) and not bool(ds[row["from"]]["next.done"])
    assert validate(tiny_dataset) == []


def test_batched_embedding_writes_the_same_data_as_stock(tmp_path, g1_assets, monkeypatch):
    """The lerobot performance fixes must not change the data, statistics or schema of the files."""
    import contextlib
    import json

    import pyarrow.parquet as pq

    import dwmp_data.lerobot_io as io_mod
    from cli.policies import make_policy

    item = CollectPlan(("ceil",), "seen", 5).item(0)
    ep = simulate(item, G1ObstacleEnv(EnvConfig()), make_policy("teacher", "0"), "teacher")
    for name in ("fixed", "stock"):
        if name == "stock":  # lerobot's own per-row embedding and PIL TIFF writing
            monkeypatch.setattr(io_mod, "lerobot_fast_paths", contextlib.nullcontext)
        w = io_mod.EpisodeWriter(tmp_path / name, "local/x", log=lambda *_: None)
        w.write(ep)
        w.close()
    f, s = (tmp_path / n / "data/chunk-000/file-000.parquet" for n in ("fixed", "stock"))
    assert pq.read_table(f).equals(pq.read_table(s))

    def hf_meta(p):  # the footer's datasets metadata, minus its transformation fingerprint
        meta = json.loads(pq.read_schema(p).metadata[b"huggingface"])
        meta.pop("fingerprint", None)
        return meta

    assert hf_meta(f) == hf_meta(s)
    assert pq.read_schema(f).remove_metadata().equals(pq.read_schema(s).remove_metadata())
    # per-episode statistics (the depth ones from frames read back from disk) and meta/stats.json
    ep_f, ep_s = (pq.read_table(tmp_path / n / "meta/episodes/chunk-000/file-000.parquet") for n in ("fixed", "stock"))
    assert any(c.startswith(f"stats/{DEPTH_KEY}/") for c in ep_f.column_names)
    assert ep_f.equals(ep_s)
    assert (tmp_path / "fixed/meta/stats.json").read_text() == (tmp_path / "stock/meta/stats.json").read_text()


def test_template_tiff_is_byte_identical_to_pil(tmp_path):
    from lerobot.datasets.image_writer import write_image
    from lerobot.datasets.io_utils import load_image_as_numpy

    from dwmp_data.lerobot_io import _TiffTemplate

    fast = _TiffTemplate(write_image)
    rng = np.random.default_rng(0)
    for shape in ((64, 64, 1), (64, 64), (58, 87, 1)):
        for k in range(3):
            img = rng.integers(0, 65535, size=shape, dtype=np.uint16)
            write_image(img, tmp_path / f"stock{k}.tiff")
            fast(img, tmp_path / f"fast{k}.tiff")
            assert (tmp_path / f"fast{k}.tiff").read_bytes() == (tmp_path / f"stock{k}.tiff").read_bytes(), shape
            for cf in (True, False):  # and reads back what lerobot's own reader returns
                want = load_image_as_numpy(str(tmp_path / f"stock{k}.tiff"), dtype=np.uint8, channel_first=cf)
                got = fast.read(str(tmp_path / f"fast{k}.tiff"), dtype=np.uint8, channel_first=cf)
                assert got.dtype == want.dtype and np.array_equal(got, want), (shape, cf)
    assert fast.templates and all(t is not None for t in fast.templates.values())
    fast(np.zeros((4, 4, 3), np.uint8), tmp_path / "rgb.png")  # anything else goes to the stock writer
    assert (tmp_path / "rgb.png").read_bytes()[:4] == b"\x89PNG"


def test_same_arguments_same_data_with_parallel_workers(tiny_hash, tmp_path):
    r = subprocess.run(collect_cli(tmp_path, "--workers", "2"), capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    assert content_hash(tmp_path / "local" / "tiny") == tiny_hash


def _wait_for_episodes(path, n, proc, timeout=300):
    t0 = time.time()
    ck = path / "meta" / "dwmp_checkpoint.json"
    while time.time() - t0 < timeout:
        if proc.poll() is not None:
            pytest.fail(f"collect ended early: {proc.communicate()[1][-2000:]}")
        if ck.exists():
            # The checkpointed state, not the live info.json: lerobot rewrites that one in place, so a
            # poll can read it half-written; the record and its snapshot are committed by renames.
            try:
                snap = json.loads(ck.read_text())["snapshot"]
                info = json.loads((path / "meta" / "dwmp_checkpoint" / snap / "info.json").read_text())
            except FileNotFoundError:  # a newer checkpoint dropped that snapshot meanwhile: poll again
                continue
            if info.get("total_episodes", 0) >= n:
                return
        time.sleep(0.05)
    pytest.fail("collect made no progress")


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGKILL])
def test_interrupted_collection_keeps_episodes_and_resumes_exactly(sig, tiny_hash, tmp_path):
    path = tmp_path / "local" / "tiny"
    proc = subprocess.Popen(
        collect_cli(tmp_path, "--workers", "1", "--checkpoint-s", "0"), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    _wait_for_episodes(path, 1, proc)
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=120)
    if sig == signal.SIGINT:
        assert proc.returncode == 130, err[-2000:]
        assert "--resume" in err
        kept = _lerobot()("local/tiny", root=path, video_backend="pyav").num_episodes  # loads as it is
        assert 1 <= kept < TINY["episodes"] and validate(path) == []
    r = subprocess.run(collect_cli(tmp_path, "--resume"), capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    assert [row["plan_index"] for row in episode_table(path)] == list(range(TINY["episodes"]))
    assert content_hash(path) == tiny_hash


def test_resume_from_a_dataset_killed_before_its_first_episode(tiny_hash, tmp_path):
    """Killed between creation and the first checkpointed episode: the empty dataset resumes."""
    path = tmp_path / "local" / "tiny"
    EpisodeWriter(path, "local/tiny", "create")  # created, finalized empty, never closed
    assert episode_table(path) == []
    r = subprocess.run(collect_cli(tmp_path, "--resume"), capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    assert content_hash(path) == tiny_hash


def test_existing_dataset_is_never_overwritten(tiny_dataset, tiny_hash, tmp_path):
    root = tiny_dataset.parent.parent
    r = subprocess.run(collect_cli(root), capture_output=True, text=True, timeout=300)
    assert r.returncode == 2 and "already exists" in " ".join(r.stderr.split())
    r = subprocess.run(collect_cli(root, "--resume", "--seed", "1"), capture_output=True, text=True, timeout=300)
    assert r.returncode == 2
    assert content_hash(tiny_dataset) == tiny_hash


def test_other_schema_is_refused(tmp_path, g1_assets):
    other = tmp_path / "local" / "tiny"
    ds = _lerobot().create(
        "local/tiny", fps=30, features={"x": {"dtype": "float32", "shape": (2,), "names": None}}, root=other, use_videos=False
    )
    ds.add_frame({"x": np.zeros(2, np.float32), "task": "t"})
    ds.save_episode()
    ds.finalize()
    before = sorted((p.relative_to(other), p.stat().st_size) for p in other.rglob("*") if p.is_file())
    r = subprocess.run(collect_cli(tmp_path, "--resume"), capture_output=True, text=True, timeout=300)
    assert r.returncode == 2 and "fps" in r.stderr
    after = sorted((p.relative_to(other), p.stat().st_size) for p in other.rglob("*") if p.is_file())
    assert before == after


@pytest.mark.parametrize(
    "extra,message",
    [
        (("--scenes", "ceil,lava"), "unknown scene family"),
        (("--policy", "oracle"), "unknown policy"),
        (("--policy", "student"), "name the run"),
        (("--repo-id", "no-slash"), "owner/name"),
        (("--repo-id", "local/with space"), "not one the Hugging Face Hub accepts"),
        (("--repo-id", "local/a*?;b"), "not one the Hugging Face Hub accepts"),
        (("--repo-id", "local/new\nline"), "not one the Hugging Face Hub accepts"),
        (("--exploration", "5"), "exploration levels"),
        (("--label", "student:runs/x"), "expected a teacher spec"),
    ],
)
def test_bad_arguments_fail_before_anything_is_written(extra, message, tmp_path):
    r = subprocess.run([*collect_cli(tmp_path), *extra], capture_output=True, text=True, timeout=300)
    assert r.returncode == 2 and message in " ".join(r.stderr.split())
    assert not any(tmp_path.iterdir())


def test_workers_zero_and_resume_api(tmp_path, tiny_hash):
    path = tmp_path / "local" / "tiny"
    first = collect_tiny(path, episodes=2)
    assert first.written == 2 and not first.interrupted
    from cli.policies import policy_factory
    from dwmp_data.collect import collect_to_dataset

    plan = CollectPlan(TINY["families"], TINY["split"], TINY["seed"])
    res = collect_to_dataset(
        plan, 4, policy_factory("teacher", "all"), collect_env(), 0, path, "local/tiny", resume=True, log=lambda *_: None
    )
    assert (res.skipped, res.written) == (2, 2)
    assert content_hash(path) == tiny_hash
    assert os.environ.get("HF_HUB_OFFLINE") == "1"


def test_collect_ends_an_episode_at_the_first_contact_unless_told_not_to(tmp_path, g1_assets, monkeypatch):
    import dataclasses
    import types

    from typer.testing import CliRunner

    from cli.main import app
    from dwmp_data.collect import collect_to_dataset
    from dwmp_data.sim.contacts import events_from_json

    configs = []

    def fake_collect(plan, episodes, factory, env_cfg, *a, **kw):
        configs.append(env_cfg)
        return types.SimpleNamespace(skipped=0, written=0, frames=0, interrupted=False, total=0)

    monkeypatch.setattr("cli.collect_cmd.collect_to_dataset", fake_collect)
    for extra in ([], ["--no-contact-terminates"]):
        r = CliRunner().invoke(app, ["collect", "--root", str(tmp_path), *extra])
        assert r.exit_code == 0, r.output
    default, opt_out = (dataclasses.replace(c, max_time_s=8.0) for c in configs)
    assert default.contact_terminates and not opt_out.contact_terminates
    # what each does to a real episode, written by dwmp collect's own path
    plan = CollectPlan(("narrow",), "seen", 0)
    path = tmp_path / "local" / "blind"
    collect_to_dataset(plan, 1, BlindWalker, default, 0, path, "local/blind", log=lambda *_: None)
    row = episode_table(path)[0]
    events = events_from_json(row["contacts"])
    assert row["outcome"] == "contact" and row["contact_steps"] == 1 and row["contact_terminates"] is True
    assert events and all(e.first_step == e.last_step == row["length"] - 1 and e.steps == 1 for e in events)
    assert {e.obstacle for e in events} <= {"narrow0:wall_left", "narrow0:wall_right"} and all(
        e.body.endswith("_link") for e in events
    )
    assert validate(path) == []
    ep = simulate(plan.item(0), G1ObstacleEnv(opt_out), BlindWalker(), "teacher")
    assert ep.meta.outcome != "contact" and ep.meta.contact_steps > 1 and len(ep) > row["length"]
    assert ep.meta.contact_terminates is False and len(events_from_json(ep.meta.contacts)) > len(events)


def test_resume_refuses_another_contact_setting(tiny_dataset, tiny_hash):
    root = tiny_dataset.parent.parent
    r = subprocess.run(collect_cli(root, "--resume", "--no-contact-terminates"), capture_output=True, text=True, timeout=300)
    err = " ".join(r.stderr.split())
    assert r.returncode == 2 and "error: the dataset was collected with --contact-terminates" in err, r.stderr[-2000:]
    assert "this run has --no-contact-terminates" in err and "Traceback" not in r.stderr
    assert content_hash(tiny_dataset) == tiny_hash


@pytest.mark.parametrize(
    "extra, key",
    [
        (("--depth-latency",), "depth.noise.latency_frames: 0 -> 1"),
        (("--no-depth-noise",), "depth.noise.enabled: True -> False"),
        (("--exploration", "0"), "exploration: [0, 1, 2, 3] -> [0]"),
    ],
)
def test_resume_refuses_other_data_settings(extra, key, tiny_dataset, tiny_hash):
    """Issue 14 item 4: every setting that changes the data is recorded and compared, not only the plan."""
    root = tiny_dataset.parent.parent
    r = subprocess.run(collect_cli(root, "--resume", *extra, episodes=6), capture_output=True, text=True, timeout=300)
    err = " ".join(r.stderr.split())
    assert r.returncode == 2 and "was collected with other settings" in err and key in err, r.stderr[-2000:]
    assert "Traceback" not in r.stderr
    assert content_hash(tiny_dataset) == tiny_hash


def test_resume_with_fewer_episodes_reports_what_the_dataset_holds(tiny_dataset, tiny_hash):
    """Issue 14: `--resume --episodes 2` on a 4-episode dataset said "2 episodes (0 new)"."""
    root = tiny_dataset.parent.parent
    r = subprocess.run(collect_cli(root, "--resume", episodes=2), capture_output=True, text=True, timeout=300)
    out = " ".join((r.stdout + r.stderr).split())
    assert r.returncode == 0 and f"{TINY['episodes']} episodes (0 new, 0 frames)" in out and "already holds" in out, out
    assert content_hash(tiny_dataset) == tiny_hash


@pytest.mark.skipif(not Path("/proc/self/task").exists(), reason="reads the Linux process table")
def test_ctrl_c_while_the_workers_start_prints_no_traceback(tmp_path):
    """Issue 14: a terminal Ctrl-C reaches the whole process group, workers still importing included."""
    proc = subprocess.Popen(
        collect_cli(tmp_path, "--workers", "2", episodes=6),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    children = Path(f"/proc/{proc.pid}/task/{proc.pid}/children")
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and len(children.read_text().split()) < 3:  # 2 workers + resource tracker
        time.sleep(0.05)
    time.sleep(0.3)  # the workers are importing numpy / mujoco / onnxruntime now
    os.killpg(proc.pid, signal.SIGINT)
    _, err = proc.communicate(timeout=300)
    assert proc.returncode in (0, 130) and "Traceback" not in err and "KeyboardInterrupt" not in err, err[-3000:]


def test_collection_runs_at_most_a_few_episodes_ahead_of_its_writer(tmp_path, g1_assets):
    """Issue 14 item 5: workers simulated the whole plan while the writer was on episode 2, the
    episodes waiting as ~4 MB files in the system temp directory."""
    import dataclasses

    from cli.policies import policy_factory
    from dwmp_data.collect import AHEAD, run_plan

    cfg = dataclasses.replace(collect_env(), max_time_s=1.0)  # 50-step episodes: the plan is quick to finish
    items = CollectPlan(("ceil",), "seen", 0).items(0, 16)
    handoff = tmp_path / ".ds.handoff"
    it = run_plan(items, policy_factory("teacher", "0"), cfg, 1, handoff=handoff)
    first = next(it)
    time.sleep(8)  # unbounded, the one worker would have finished all 16 by now (~0.1 s each)
    waiting = list(handoff.glob("*.pkl"))
    assert 1 <= len(waiting) <= 1 + AHEAD, waiting
    rest = list(it)
    assert [e.meta.plan_index for e in [first, *rest]] == list(range(16))  # in plan order, nothing lost
    assert not handoff.exists()  # removed when the iterator ends


def test_a_killed_runs_handoff_is_removed_by_the_next_run(tiny_dataset, tiny_hash):
    root = tiny_dataset.parent.parent
    stale = tiny_dataset.with_name(f".{tiny_dataset.name}.handoff")
    stale.mkdir()
    (stale / "3.pkl").write_bytes(b"x" * 4096)  # what a SIGKILL left behind
    r = subprocess.run(collect_cli(root, "--resume", "--workers", "1"), capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    assert not stale.exists() and content_hash(tiny_dataset) == tiny_hash


def test_three_shards_merge_into_the_unsharded_dataset(tiny_hash, tmp_path):
    """Issue 14: `collect --shard K/N` writes complete datasets; `dataset merge` joins them (lerobot's
    aggregation) into one with the unsharded run's content hash."""
    shards = []
    for k in range(3):
        root = tmp_path / f"s{k}"
        r = subprocess.run(collect_cli(root, "--shard", f"{k}/3"), capture_output=True, text=True, timeout=600)
        assert r.returncode == 0, r.stderr[-2000:]
        shards.append(root / "local" / "tiny")
    assert [len(episode_table(s)) for s in shards] == [1, 1, 2]  # 4 plan items in 3 contiguous blocks
    out = tmp_path / "merged" / "local" / "tiny"
    r = subprocess.run([*CLI, "dataset", "merge", *map(str, shards[::-1]), "--out", str(out)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-2000:]
    assert validate(out) == [] and content_hash(out) == tiny_hash
    # Not one plan's shares: two copies of one shard overlap; a missing middle leaves a gap.
    import shutil

    copy = tmp_path / "copy" / "local" / "tiny"
    shutil.copytree(shards[0], copy)
    for bad, why in (([shards[0], copy], "overlap"), ([shards[0], shards[2]], "leave a gap"), ([shards[0]] * 2, "given twice")):
        r = subprocess.run(
            [*CLI, "dataset", "merge", *map(str, bad), "--out", str(tmp_path / "x" / "y")], capture_output=True, text=True
        )
        assert r.returncode == 2 and why in " ".join(r.stderr.split()) and "Traceback" not in r.stderr, r.stderr[-2000:]
