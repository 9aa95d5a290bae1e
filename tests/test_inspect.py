"""``dwmp inspect episode``: recordings read back with the Rerun SDK, open-loop imagination over
an episode, the web viewer, and the refusals (one line, exit 2, nothing written)."""

from __future__ import annotations

import contextlib
import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from cli.main import app
from dwmp_data import rerun_episode as rre
from dwmp_data.errors import UsageError
from dwmp_data.sampler import read_dataset_episode
from dwmp_data.spec import JOINT_GROUPS, PRIVILEGED, STATE, wire_signature
from dwmp_models import inspect as mi
from dwmp_models.checkpoint import load_checkpoint, load_world_model, save_checkpoint
from dwmp_models.config import WorldModelConfig
from dwmp_models.evaluate import EvalConfig
from dwmp_models.factory import build_world_model
from dwmp_models.imagination import episode_batch, imagine_episode
from dwmp_models.pretrain import PretrainConfig, pretrain

SMALL = dict(latent_dim=4, deter_dim=32, hidden=32, channels=(4, 8, 8, 8))
RERUN = Path(sys.executable).with_name("rerun")
EPISODE, CONTEXT, HORIZON = 0, 6, 10


@pytest.fixture(scope="module")
def runs(tiny_dataset, tmp_path_factory):
    """Tiny dwmp and dreamer models pretrained for 2 steps."""
    root = tmp_path_factory.mktemp("inspect_runs")
    cfg = PretrainConfig(steps=2, batch=2, seq_len=8, val_every=100, ckpt_every=100, log_every=1, val_fraction=0.5)
    ev = EvalConfig(context=2, horizon=2, windows=1, val_fraction=0.5)
    for kind in ("dwmp", "dreamer"):
        pretrain(tiny_dataset, root / kind, WorldModelConfig(kind=kind, **SMALL), cfg, ev, log=lambda *_: None)
    return root


def invoke(*args):
    r = CliRunner().invoke(app, ["inspect", "episode", *map(str, args)])
    return r.exit_code, " ".join(r.output.split())


def read_rrd(path: Path) -> dict[str, list]:
    """Chunks per entity path (leading slash dropped), the recording store only."""
    from rerun.chunk import RrdReader

    out = defaultdict(list)
    for c in RrdReader(str(path)).stream().to_chunks():
        out[c.entity_path.lstrip("/")].append(c)
    return out


def temporal(chunks: list, column: str) -> tuple[np.ndarray, list]:
    """(frame indices, values of ``column``) over an entity's non-static rows, sorted by frame."""
    frames, values = [], []
    for c in chunks:
        rb = c.to_record_batch()
        if c.is_static or column not in rb.schema.names:
            continue
        frames += rb.column("frame").to_pylist()
        values += rb.column(column).to_pylist()
    order = np.argsort(frames, kind="stable")
    return np.asarray(frames)[order], [values[i] for i in order]


def depth_images(chunks: list, shape) -> tuple[np.ndarray, np.ndarray]:
    frames, blobs = temporal(chunks, "DepthImage:buffer")
    return frames, np.stack([np.frombuffer(bytes(b[0]), "<u2").reshape(shape) for b in blobs])


def static_value(chunks: list, column: str):
    for c in chunks:
        rb = c.to_record_batch()
        if c.is_static and column in rb.schema.names:
            return rb.column(column).to_pylist()[0]
    raise KeyError(column)


def blueprint_views(path: Path) -> dict[str, str | None]:
    """Display name -> origin of every view and container in the recording's blueprint."""
    from rerun.chunk import RrdReader

    reader = RrdReader(str(path))
    (bp,) = reader.blueprints()
    out = {}
    for c in reader.stream(store=bp).to_chunks():
        rb = c.to_record_batch()
        names = [n for n in rb.schema.names if n.endswith(":display_name")]
        if names:
            origin = [n for n in rb.schema.names if n.endswith(":space_origin")]
            out[rb.column(names[0]).to_pylist()[0][0]] = rb.column(origin[0]).to_pylist()[0][0] if origin else None
    return out


def blueprint_records(path: Path) -> dict[str, dict]:
    """Blueprint entity path -> its components (first row), the recording's blueprint store."""
    from rerun.chunk import RrdReader

    reader = RrdReader(str(path))
    (bp,) = reader.blueprints()
    out: dict[str, dict] = defaultdict(dict)
    for c in reader.stream(store=bp).to_chunks():
        rb = c.to_record_batch()
        out[c.entity_path].update({n: rb.column(n).to_pylist()[0] for n in rb.schema.names if ":" in n})
    return out


def blueprint_plots(path: Path) -> list[dict]:
    """Every view: its title, class, origin, content queries and legend visibility (None: no legend)."""
    rec = blueprint_records(path)
    views = []
    for ent, comps in rec.items():
        if "ViewBlueprint:class_identifier" not in comps:
            continue
        legend = rec.get(f"{ent}/PlotLegend", {}).get("PlotLegend:visible")
        views.append(
            dict(
                name=comps["ViewBlueprint:display_name"][0],
                kind=comps["ViewBlueprint:class_identifier"][0],
                origin=comps["ViewBlueprint:space_origin"][0],
                contents=rec.get(f"{ent}/ViewContents", {}).get("ViewContents:query", ["$origin/**"]),
                legend=None if legend is None else legend[0],
            )
        )
    return views


def series_names(ent: dict[str, list], path: str) -> list[str]:
    for column in ("SeriesLines:names", "SeriesPoints:names"):
        with contextlib.suppress(KeyError):
            return static_value(ent[path], column)
    return []


def in_view(view: dict, path: str) -> bool:
    """Whether a view's content queries include an entity (exact paths and ``$origin/**``)."""
    origin = view["origin"].rstrip("/")
    for q in view["contents"]:
        q = q.replace("$origin", origin)
        if q.endswith("/**") and f"/{path}/".startswith(q[:-3].rstrip("/") + "/"):
            return True
        if q == "/" + path:
            return True
    return False


def verify(path: Path) -> None:
    r = subprocess.run([str(RERUN), "rrd", "verify", str(path)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr


RAW_ENTITIES = {
    rre.DEPTH_TRUTH,
    rre.REWARD,
    rre.RETURN,
    rre.METADATA,
    rre.FLOOR,
    rre.TARGET_POINT,
    rre.TRAJECTORY,
    rre.ROBOT,
    rre.CAMERA,
    rre.PINHOLE,
    rre.DEPTH_POINTS,
    "proprio/lin_vel_b",
    "proprio/target_h",
    *(f"{root}/{g}" for root in ("proprio/joint_pos", "proprio/joint_vel", "action/joint_target") for g in JOINT_GROUPS),
}


def test_raw_episode_recording(tiny_dataset, tmp_path):
    out = tmp_path / "raw.rrd"
    code, text = invoke("--dataset", tiny_dataset, "--episode", EPISODE, "--save", out)
    assert code == 0, text
    assert f"rerun {out}" in text
    verify(out)
    ent = read_rrd(out)
    assert set(ent) >= RAW_ENTITIES, RAW_ENTITIES - set(ent)
    assert not any(p.startswith(("depth/reconstruction", "prediction", "imagination_error")) for p in ent)
    ep = read_dataset_episode(tiny_dataset, EPISODE)
    T = len(ep)
    # Stored depth pixels round-trip exactly, on the frame timeline, as millimetres.
    frames, imgs = depth_images(ent[rre.DEPTH_TRUTH], ep.depth_mm.shape[1:])
    assert np.array_equal(frames, np.arange(T)) and np.array_equal(imgs, ep.depth_mm)
    assert static_value(ent[rre.DEPTH_TRUTH], "DepthImage:meter") == [1000.0]
    # Plots carry the wire-format values, the time timeline is in seconds at 50 Hz.
    fr, vals = temporal(ent["proprio/joint_pos/left_leg"], "Scalars:scalars")
    cols = [STATE.slices["joint_pos"].start + i for i in range(len(JOINT_GROUPS["left_leg"]))]
    assert np.allclose(np.array(vals), ep.state[:, cols], atol=1e-6)
    rb = next(c for c in ent[rre.REWARD] if not c.is_static).to_record_batch()
    assert rb.column("time").cast("int64").to_numpy()[1] == 20_000_000  # frame 1 at 20 ms
    # Markers where the episode ends; the camera moves with the robot; the target is where stored.
    assert temporal(ent[rre.DONE], "Scalars:scalars")[0].tolist() == np.flatnonzero(ep.done).tolist()
    assert len(temporal(ent[rre.CAMERA], "Transform3D:translation")[0]) == T
    fr, pts = temporal(ent[rre.TARGET_POINT], "Points3D:positions")
    assert np.allclose(pts[0][0], PRIVILEGED.get(ep.privileged[0], "target_w"), atol=1e-6)
    fr, pts = temporal(ent[rre.DEPTH_POINTS], "Points3D:positions")
    assert 0 < len(fr) < T and all(len(p) > 100 for p in pts)  # one cloud per 10 Hz camera frame
    floor = np.concatenate([np.array(p) for p in pts])
    assert np.percentile(floor[:, 2], 5) == pytest.approx(0.0, abs=0.05)  # the floor lands at z = 0
    doc = static_value(ent[rre.METADATA], "TextDocument:text")[0]
    assert doc.startswith("# ") and "| outcome | success |" in doc and "matches the stored primitives" in doc
    views = blueprint_views(out)
    assert views["scene"] == rre.WORLD and views["depth (stored)"] == rre.DEPTH_TRUTH and "joint positions" in views


def test_model_recording(tiny_dataset, runs, tmp_path):
    out = tmp_path / "model.rrd"
    code, text = invoke(
        "--dataset",
        tiny_dataset,
        "--episode",
        EPISODE,
        "--checkpoint",
        runs / "dwmp",
        "--context",
        CONTEXT,
        "--horizon",
        HORIZON,
        "--save",
        out,
    )
    assert code == 0, text
    assert "open-loop depth MSE" in text
    verify(out)
    ent = read_rrd(out)
    model = {
        mi.RECON,
        mi.OPENLOOP,
        mi.ROLLING,
        *(f"{mi.ERROR}/{m}" for m in mi.MODES),
        f"{mi.PRED}/error/joint_pos",
        *(f"{mi.PRED}/error/{q}/{m}" for q in ("depth_mse", "prop_mse") for m in mi.MODES),
        *(f"{mi.PRED}/{m}/joint_pos/{g}" for m in ("rolling", "openloop") for g in JOINT_GROUPS),
        mi.HORIZON_DEPTH,
        mi.HORIZON_PROP,
        mi.MODEL_META,
    }
    assert RAW_ENTITIES | model <= set(ent), (RAW_ENTITIES | model) - set(ent)
    ep = read_dataset_episode(tiny_dataset, EPISODE)
    T, shape = len(ep), ep.depth_mm.shape[1:]
    assert np.array_equal(depth_images(ent[rre.DEPTH_TRUTH], shape)[1], ep.depth_mm)
    # The reconstruction covers every frame; imagination starts only after the context.
    assert np.array_equal(depth_images(ent[mi.RECON], shape)[0], np.arange(T))
    ol, _ = depth_images(ent[mi.OPENLOOP], shape)
    assert np.array_equal(ol, np.arange(CONTEXT, CONTEXT + HORIZON))
    roll, _ = depth_images(ent[mi.ROLLING], shape)
    assert np.array_equal(roll, np.arange(CONTEXT + HORIZON - 1, T))
    for path in ent:
        if "openloop" in path or "rolling" in path or path == f"{mi.PRED}/error/joint_pos":
            frames = [f for c in ent[path] if not c.is_static for f in c.to_record_batch().column("frame").to_pylist()]
            assert min(frames) >= CONTEXT, path
    # The blueprint lays the depth modes out side by side and opens on the joint positions.
    views = blueprint_views(out)
    for origin in (rre.DEPTH_TRUTH, mi.RECON, mi.OPENLOOP, mi.ROLLING, f"{mi.ERROR}/rolling", mi.HORIZON_DEPTH, rre.WORLD):
        assert origin in views.values(), (origin, views)
    assert {"joint positions", "model errors", "metadata"} <= set(views)
    # The error-vs-horizon plots are images; their numbers, the model's k-step errors for
    # k = 1..horizon, are in the model's document.
    model, norm, _ = load_world_model(runs / "dwmp")
    im = imagine_episode(model, episode_batch(ep, norm), CONTEXT, HORIZON)
    for path in (mi.HORIZON_DEPTH, mi.HORIZON_PROP):
        (fmt,) = static_value(ent[path], "Image:format")
        assert fmt["width"] > 200 and fmt["height"] > 150, (path, fmt)
    doc = static_value(ent[mi.MODEL_META], "TextDocument:text")[0]
    rows = [line for line in doc.splitlines() if re.match(r"\| \d+ \|", line)]
    table = np.array([[float(x) for x in r.strip("|").split("|")] for r in rows])
    assert table.shape == (HORIZON, 4) and np.array_equal(table[:, 0], np.arange(1, HORIZON + 1))
    for col, want, decimals in ((1, im.depth_mse_k, 5), (2, im.copy_last_mse_k, 5), (3, im.prop_mse_k, 4)):
        assert np.allclose(table[:, col], want, atol=0.6 * 10**-decimals), col


def _latest_at(chunks: list, frame: int) -> bool:
    """Whether an entity shows something at ``frame``: data logged at or before it, not cleared since."""
    logged, cleared = [], []
    for c in chunks:
        if c.is_static:
            continue
        rb = c.to_record_batch()
        (cleared if "Clear:is_recursive" in rb.schema.names else logged).extend(rb.column("frame").to_pylist())
    last = max((f for f in logged if f <= frame), default=None)
    return last is not None and not any(last < f <= frame for f in cleared)


def test_first_glance(tiny_dataset, runs, tmp_path):
    """What the viewer shows on opening (issue 15): every depth and prediction panel has data at the
    frame it opens on, titles fit, legends do not cover the plots, series carry readable names,
    truth and prediction differ in colour and style, obstacles are labelled by kind."""
    out = tmp_path / "glance.rrd"
    args = ("--dataset", tiny_dataset, "--episode", EPISODE, "--checkpoint", runs / "dwmp")
    code, text = invoke(*args, "--context", CONTEXT, "--horizon", HORIZON, "--save", out)
    assert code == 0, text
    ent = read_rrd(out)
    T = len(read_dataset_episode(tiny_dataset, EPISODE))
    bp = blueprint_records(out)
    # It opens following the recording to its end, with the open-loop window selected ...
    assert bp["/time_panel"]["TimePanelBlueprint:play_state"] == [3]  # following (Rerun's PlayState enum)
    ns = 1_000_000_000 // 50
    window = bp["/time_panel"]["TimePanelBlueprint:time_selection"][0]
    assert (window["min"], window["max"]) == (CONTEXT * ns, (CONTEXT + HORIZON - 1) * ns)
    # ... where every depth and prediction panel holds a picture.
    views = blueprint_plots(out)
    grid = [v for v in views if v["kind"] == "2D" and v["origin"].lstrip("/").startswith(("depth/", mi.HORIZON_DEPTH))]
    assert {v["origin"].lstrip("/") for v in grid} == {
        rre.DEPTH_TRUTH,
        mi.RECON,
        mi.OPENLOOP,
        mi.ROLLING,
        mi.HORIZON_DEPTH,
        *(f"{mi.ERROR}/{m}" for m in mi.MODES),
    }
    for v in grid:
        path = v["origin"].lstrip("/")
        if path == mi.HORIZON_DEPTH:  # a static image: there at every frame
            assert static_value(ent[path], "Image:buffer")
        else:
            assert _latest_at(ent[path], T - 1), f"{v['name']} is blank at the opening frame"
        assert len(v["name"]) <= rre.MAX_TITLE, v["name"]
    for mode in ("rolling", "openloop"):
        assert _latest_at(ent[f"{mi.PRED}/{mode}/joint_pos/left_leg"], T - 1), mode
    # Legends: shown for a few series, hidden where they would cover the curves.
    for v in views:
        if v["kind"] != "TimeSeries":
            continue
        n = sum(len(series_names(ent, p)) for p in ent if in_view(v, p))
        assert n > 0, v["name"]
        assert v["legend"] == (1 < n <= rre.LEGEND_MAX_SERIES), (v["name"], n, v["legend"])
    # Series are named in words, never by entity path, and no bar chart names its series by path.
    for path in ent:
        for name in series_names(ent, path):
            assert "/" not in name, name
            assert not name.startswith(("prediction", "proprio", "imagination", "episode")), name
        assert not any("BarChart:values" in c.to_record_batch().schema.names for c in ent[path]), path
    # Truth is lines, predictions markers, in distinct colours.
    truth = ent["proprio/joint_pos/left_leg"]
    truth_colors = {tuple(np.atleast_1d(c)) for c in static_value(truth, "SeriesLines:colors")}
    for mode in rre.PREDICTION_MARKERS:
        pred = ent[f"{mi.PRED}/{mode}/joint_pos/left_leg"]
        colors = {tuple(np.atleast_1d(c)) for c in static_value(pred, "SeriesPoints:colors")}
        assert colors and not colors & truth_colors, mode
        assert len(static_value(pred, "SeriesPoints:markers")) == len(JOINT_GROUPS["left_leg"])
    # The reward plot keeps the per-step scale: the success bonus is not in it.
    ep = read_dataset_episode(tiny_dataset, EPISODE)
    _, reward = temporal(ent[rre.REWARD], "Scalars:scalars")
    assert np.abs(np.ravel(reward)).max() < 5.0 and ep.reward.max() >= 10.0 * ep.success.any()
    _, ret = temporal(ent[rre.RETURN], "Scalars:scalars")
    assert np.ravel(ret)[-1] == pytest.approx(float(ep.reward.astype(np.float64).sum()), rel=1e-6)
    # Obstacles are labelled by what they are, and the model's document says what each panel shows.
    labels = static_value(ent[rre.LABELS], "Points3D:labels")
    assert labels and all(re.fullmatch(r"(ceiling|bar|slit) \d\.\d\d m|wall", lb) for lb in labels), labels
    doc = static_value(ent[mi.MODEL_META], "TextDocument:text")[0]
    assert "## The panels" in doc and f"open-loop {CONTEXT}-{CONTEXT + HORIZON - 1}" in doc


def test_obstacle_labels_follow_the_scene_generator():
    """Labels read from the stored geometry agree with the generator's own parameters."""
    from dwmp_data.sim.scenes import make_scene

    for family in ("ceil", "bar", "narrow", "mceilbar"):
        for split in ("seen", "unseen"):
            scene = make_scene(family, split, 5, 0.3)
            prims = [p for c in scene.components for p in c.primitives()]
            kinds, labels = rre.describe_obstacles(prims)
            want = {
                "ceil": lambda p: f"ceiling {p['underside']:.2f} m",
                "bar": lambda p: f"bar {p['axis_z'] + p['radius']:.2f} m",
                "narrow": lambda p: f"slit {p['slit']:.2f} m",
            }
            assert sorted(lb.text for lb in labels) == sorted(want[c.kind](c.params) for c in scene.components)
            assert len(kinds) == len(prims) and "" not in kinds
    # A lone wall (no partner) is a wall.
    wall = {"kind": "box", "pos": [1.0, 0.0, 0.75], "size": [0.06, 0.5, 0.75], "yaw": 0.0}
    assert [lb.text for lb in rre.describe_obstacles([wall])[1]] == ["wall"]


@pytest.mark.parametrize("kind", ["dwmp", "dreamer"])
def test_imagination_over_an_episode_is_open_loop(kind, tiny_dataset, runs):
    """Observations after a prediction's start cannot change it: perturbing frames from t0 on
    leaves the open-loop rollout and every rolling prediction started before t0 bit-identical."""
    model, norm, _ = load_world_model(runs / kind)
    ep = read_dataset_episode(tiny_dataset, EPISODE)
    torch.manual_seed(0)
    im = imagine_episode(model, episode_batch(ep, norm), CONTEXT, HORIZON)
    T = len(ep)
    assert im.openloop_depth.shape == (HORIZON, *ep.depth_mm.shape[1:])
    assert im.rolling_depth.shape[0] == T - CONTEXT - HORIZON + 1 == len(im.rolling_frames)
    # The first rolling prediction saw what the open-loop rollout saw: frames [0, context).
    assert np.allclose(im.rolling_depth[0], im.openloop_depth[-1], atol=1e-5)
    assert np.allclose(im.rolling_prop[0], im.openloop_prop[-1], atol=1e-4)

    t0 = CONTEXT + 15
    ep.state[t0:] += 3.0
    ep.target[t0:] -= 2.0
    ep.depth_mm[t0:] = 3000 - ep.depth_mm[t0:]
    im2 = imagine_episode(model, episode_batch(ep, norm), CONTEXT, HORIZON)
    assert np.array_equal(im.openloop_depth, im2.openloop_depth) and np.array_equal(im.openloop_prop, im2.openloop_prop)
    before = im.rolling_frames < t0 + HORIZON  # started at s = t - horizon < t0
    assert before.sum() > 0 and (~before).sum() > 0
    assert np.array_equal(im.rolling_depth[before], im2.rolling_depth[before])
    assert np.array_equal(im.rolling_prop[before], im2.rolling_prop[before])
    assert np.array_equal(im.recon_depth[:t0], im2.recon_depth[:t0])
    assert not np.array_equal(im.rolling_depth[~before], im2.rolling_depth[~before])  # later starts do see it
    # Perturbing the context does change the open-loop rollout.
    ep.depth_mm[:CONTEXT] = 0
    assert not np.array_equal(imagine_episode(model, episode_batch(ep, norm), CONTEXT, HORIZON).openloop_depth, im.openloop_depth)


def test_vae_shows_its_reconstruction_only(tiny_dataset, runs, tmp_path):
    """A model without a prior (the per-frame VAE) gets the reconstruction and no imagination."""
    ck = load_checkpoint(runs / "dwmp")
    cfg = WorldModelConfig(kind="vae", **SMALL)
    save_checkpoint(tmp_path / "vae.pt", dict(ck, model_config=cfg.to_dict(), model=build_world_model(cfg).state_dict()))
    out = tmp_path / "vae.rrd"
    code, text = invoke("--dataset", tiny_dataset, "--episode", 0, "--checkpoint", tmp_path / "vae.pt", "--save", out)
    assert code == 0 and "reconstruction only" in text, text
    ent = read_rrd(out)
    assert mi.RECON in ent and mi.OPENLOOP not in ent and mi.ROLLING not in ent


def _no_file(tmp_path, *args) -> tuple[int, str]:
    out = tmp_path / "refused.rrd"
    code, text = invoke(*args, "--save", out)
    assert code == 2, text
    assert "Traceback" not in text and text.startswith("error:") and not out.exists()
    assert not list(tmp_path.glob(".refused*")), "no partial file either"
    return code, text


def test_refusals_are_one_line_and_write_nothing(tiny_dataset, runs, tmp_path):
    ds = ("--dataset", tiny_dataset)
    assert "has no episode 9 (it holds episodes 0..3)" in _no_file(tmp_path, *ds, "--episode", 9)[1]
    long = ("--context", 8, "--horizon", 5000)
    assert "must fit in it" in _no_file(tmp_path, *ds, "--episode", 0, "--checkpoint", runs / "dwmp", *long)[1]
    assert "no checkpoint" in _no_file(tmp_path, *ds, "--episode", 0, "--checkpoint", tmp_path / "none")[1]
    # A checkpoint of another wire format: another depth size (the dataset is 64x64) ...
    ck = load_checkpoint(runs / "dwmp")
    cfg = WorldModelConfig(kind="dwmp", depth_shape=(32, 32), **SMALL)
    save_checkpoint(
        tmp_path / "d32.pt",
        dict(ck, model_config=cfg.to_dict(), wire=wire_signature((32, 32)), model=build_world_model(cfg).state_dict()),
    )
    text = _no_file(tmp_path, *ds, "--episode", 0, "--checkpoint", tmp_path / "d32.pt")[1]
    assert "wire format" in text and "(32, 32)" in text and "(64, 64)" in text
    # ... or other slot names.
    save_checkpoint(tmp_path / "wire.pt", dict(ck, wire="0000"))
    assert "wire format" in _no_file(tmp_path, *ds, "--episode", 0, "--checkpoint", tmp_path / "wire.pt")[1]
    # A dataset without a feature the episode is read with, with and without a checkpoint.
    broken = tmp_path / "broken"
    shutil.copytree(tiny_dataset / "meta", broken / "meta")
    info = json.loads((broken / "meta" / "info.json").read_text())
    del info["features"]["observation.privileged"]
    (broken / "meta" / "info.json").write_text(json.dumps(info))
    for extra in ((), ("--checkpoint", runs / "dwmp")):
        assert (
            "lacks the feature(s) ['observation.privileged']"
            in _no_file(tmp_path, "--dataset", broken, "--episode", 0, *extra)[1]
        )
    assert "choose one of" in invoke(*ds, "--episode", 0, "--spawn", "--serve")[1]
    with socket.socket() as busy:
        busy.bind(("0.0.0.0", 0))
        busy.listen()
        code, text = invoke(*ds, "--episode", 0, "--serve", "--grpc-port", busy.getsockname()[1])
        assert code == 2 and f"port {busy.getsockname()[1]} is in use" in text, text


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _listening_on(port: int) -> set[str]:
    """The IPv4 addresses a TCP port listens on, from the kernel's own table."""
    out = set()
    for line in Path("/proc/net/tcp").read_text().splitlines()[1:]:
        local, state = line.split()[1], line.split()[3]
        addr, p = local.split(":")
        if state == "0A" and int(p, 16) == port:  # 0A: LISTEN
            out.add(socket.inet_ntoa(bytes.fromhex(addr)[::-1]))
    return out


def test_sink_bind_is_checked_and_public_addresses_are_told_apart():
    from dwmp_data.rerun_episode import Sink

    assert not Sink("serve").public and Sink("serve", bind="0.0.0.0").public
    with pytest.raises(UsageError, match="not an address"):
        Sink("serve", bind="no such host")


@pytest.mark.skipif(not Path("/proc/net/tcp").exists(), reason="reads the Linux kernel's socket table")
@pytest.mark.parametrize("stop", ["interrupt", "kill"])
def test_serve_prints_the_web_viewer_address(tiny_dataset, stop):
    """Served on this machine only, analytics off; stopped by Ctrl-C, or killed outright, the server
    goes with it (a SIGKILLed dwmp once left an orphaned server spinning a core)."""
    web, grpc = _free_port(), _free_port()
    cmd = [
        sys.executable,
        "-X",
        "faulthandler",
        "-m",
        "cli.main",
        "inspect",
        "episode",
        "--dataset",
        str(tiny_dataset),
        "--episode",
        "0",
        "--serve",
        "--web-port",
        str(web),
        "--grpc-port",
        str(grpc),
    ]
    env = dict(os.environ, COLUMNS="300")
    proc = subprocess.Popen(
        cmd,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env=env,
        cwd=Path(__file__).parents[1],
        # A test run started in the background (`pytest &`) ignores SIGINT, and so would the command
        # it starts: Python installs no KeyboardInterrupt handler for an inherited SIG_IGN.
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    try:
        deadline, seen = time.monotonic() + 120, ""
        while time.monotonic() < deadline and "serving" not in seen:
            line = proc.stdout.readline()
            if not line and proc.poll() is not None:
                break
            seen += line
        m = re.search(r"(http://localhost:(\d+)/\?url=\S+)", seen)
        assert m, seen
        assert int(m.group(2)) == web and f"{grpc}" in m.group(1)
        page = urllib.request.urlopen(f"http://127.0.0.1:{web}/", timeout=10).read().decode()
        assert "rerun" in page.lower()
        # Both the page and the gRPC stream listen on this machine only (issue 14), not on 0.0.0.0.
        assert _listening_on(web) == {"127.0.0.1"} and _listening_on(grpc) == {"127.0.0.1"}
        from dwmp_data.rerun_episode import viewer_env

        config = Path(viewer_env()["XDG_CONFIG_HOME"]) / "rerun" / "analytics.json"
        assert json.loads(config.read_text())["analytics_enabled"] is False  # the viewers dwmp starts: analytics off
        assert proc.poll() is None  # still serving
        if stop == "interrupt":
            proc.send_signal(signal.SIGINT)
            try:
                assert proc.wait(timeout=60) == 0
            except subprocess.TimeoutExpired:  # say where it hangs: faulthandler dumps every thread on SIGABRT
                proc.send_signal(signal.SIGABRT)
                pytest.fail(f"no exit 60 s after Ctrl-C; its threads:\n{proc.communicate(timeout=30)[0][-6000:]}")
        else:
            proc.kill()
            proc.wait()
        deadline = time.monotonic() + 15
        while time.monotonic() < deadline and (_listening_on(web) or _listening_on(grpc)):
            time.sleep(0.2)
        assert not _listening_on(web) and not _listening_on(grpc)  # the server went with it
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_plot_worker_draws_what_the_process_would_and_falls_back():
    """The child process draws the same pixels as this process; a dead child costs time, not plots."""
    from dwmp_models.horizon_plot import PlotWorker, plot_vs_k

    specs = [([("model", np.linspace(0.01, 0.02, 8), np.array([214, 39, 40]))], "depth MSE")]
    here = plot_vs_k(*specs[0])
    worker = PlotWorker()
    (there,) = worker.draw(specs)
    assert there.dtype == np.uint8 and there.shape == here.shape and np.array_equal(there, here)
    dead = PlotWorker()
    dead.proc.kill()
    dead.proc.wait()
    (fallback,) = dead.draw(specs)
    assert np.array_equal(fallback, here)
