"""MCAP bridge: real ROS 2 logs in (resampled onto the 50 Hz wire format), Foxglove MCAP out.

The logs are written here with the real mcap ROS 2 writer and the standard message definitions,
from analytic signals, so every imported number is checked against what was logged.
"""

from __future__ import annotations

import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
import typer
from typer.testing import CliRunner

from dwmp_data.camera import Pinhole
from dwmp_data.episodes import import_record
from dwmp_data.mcap_io import geometry as geo
from dwmp_data.mcap_io.ros2_import import ImportOptions, convert_log, import_logs
from dwmp_data.mcap_io.ros2_msgs import Ros2LogWriter
from dwmp_data.mcap_io.topic_map import TopicMap, load_map, parse_map
from dwmp_data.sim.depth import DepthConfig
from dwmp_data.spec import ACTION, DEPTH_FAR, DEPTH_SHAPE, JOINT_NAMES, PRIVILEGED, STATE, TARGET

GRID = 20_000_000  # ns between dataset frames
T0 = 1_700_000_000_012_345_678  # log start, off the grid
FIRST_TICK = -(-T0 // GRID) * GRID
CMD_DELAY = 3_000_000  # the controller publishes its targets 3 ms after each tick
DEPTH_TOPIC = "/camera/depth/image_rect_raw"
CAMERA_INFO_TOPIC = "/camera/depth/camera_info"
CLI = [sys.executable, "-m", "cli.main"]


# ------------------------------------------------------------------ a log written from known signals
@dataclass
class Signals:
    """What the synthetic robot does; the log samples it, the test re-derives every slot from it."""

    amp: np.ndarray = field(default_factory=lambda: np.linspace(0.1, 0.5, len(JOINT_NAMES)))
    freq: np.ndarray = field(default_factory=lambda: np.linspace(0.5, 1.5, len(JOINT_NAMES)))
    phase: np.ndarray = field(default_factory=lambda: np.linspace(0.0, 3.0, len(JOINT_NAMES)))
    yaw_rate: float = 0.3
    tilt: float = 0.1  # constant pitch of the pelvis
    v_body: tuple = (0.4, 0.05, 0.0)
    target_a: tuple = (3.0, 0.5, 0.0)
    target_b: tuple = (4.0, -0.5, 0.2)
    target_switch_s: float = 1.5

    def q(self, s):
        return geo.multiply(
            geo.from_axis_angle([0, 0, 1], self.yaw_rate * np.asarray(s)),
            np.broadcast_to(geo.from_axis_angle([0, 1, 0], self.tilt), np.shape(s) + (4,)),
        )

    def joints(self, s):
        return self.amp * np.sin(2 * np.pi * self.freq * np.asarray(s)[..., None] + self.phase)

    def joint_vel(self, s):
        return self.amp * 2 * np.pi * self.freq * np.cos(2 * np.pi * self.freq * np.asarray(s)[..., None] + self.phase)

    def gyro_body(self):  # R_z(ωt) R_y(β): body rate = R_y(β)ᵀ (0, 0, ω)
        return geo.to_body(geo.from_axis_angle([0, 1, 0], self.tilt), np.array([0, 0, self.yaw_rate]))

    def pos(self, s):
        s = np.asarray(s)[..., None]
        return np.concatenate([0.4 * s, 0.1 * s, np.full_like(s, 0.75)], -1)

    def target(self, s):
        return np.where(np.asarray(s)[..., None] >= self.target_switch_s, self.target_b, self.target_a)

    def command(self, k):  # the k-th grid command
        return 0.01 * k + 0.001 * np.arange(len(JOINT_NAMES))


@dataclass
class LogSpec:
    seconds: float = 3.0
    names: tuple = JOINT_NAMES
    gap: tuple | None = None  # (start s, length s): every stream silent
    depth_encoding: str = "16UC1"
    depth_shape: tuple = (48, 80)  # not 64x64: the importer reprojects it through its camera_info
    camera_info: bool = True
    imu_orientation: bool = True
    joint_velocity: bool = True
    command: bool = True
    target: bool = True
    swap_joint_stamps: int | None = None  # swap two consecutive joint messages at this index


STARTS = {"joints": 0, "imu": 1_000_000, "odom": 3_000_000, "depth": 4_000_000, "target": 500_000}
PERIODS = {"joints": 2_000_000, "imu": 5_000_000, "odom": 10_000_000, "depth": 33_333_333}


def log_camera(spec: LogSpec) -> Pinhole:
    """The logged camera: 90 degrees across, square pixels (so 62 degrees high at 48x80)."""
    h, w = spec.depth_shape
    return Pinhole.centred(w, h, 90.0)


def cmd_index(t: int) -> int:
    return (t - CMD_DELAY - FIRST_TICK) // GRID


def depth_value(i: int) -> int:
    return 500 + 7 * i  # mm, distinct per camera frame


def stamps(spec: LogSpec) -> dict[str, list[int]]:
    end = T0 + int(spec.seconds * 1e9)
    out = {k: list(range(T0 + STARTS[k], end, p)) for k, p in PERIODS.items()}
    out["command"] = list(range(FIRST_TICK + CMD_DELAY, end, GRID)) if spec.command else []
    out["target"] = [T0 + STARTS["target"], T0 + int(Signals().target_switch_s * 1e9)] if spec.target else []
    if spec.gap:
        g0, g1 = T0 + int(spec.gap[0] * 1e9), T0 + int((spec.gap[0] + spec.gap[1]) * 1e9)
        out = {k: [t for t in v if not g0 <= t < g1] for k, v in out.items()}
    return out


def write_log(path: Path, spec: LogSpec = LogSpec(), sig: Signals = Signals()) -> dict[str, list[int]]:
    st = stamps(spec)
    events = sorted((t, kind, i) for kind, ts in st.items() for i, t in enumerate(ts))
    if spec.swap_joint_stamps is not None:  # file order differs from stamp order
        js = [e for e in events if e[1] == "joints"]
        a, b = js[spec.swap_joint_stamps], js[spec.swap_joint_stamps + 1]
        ia, ib = events.index(a), events.index(b)
        events[ia], events[ib] = b, a
    depth_idx = {t: i for i, t in enumerate(range(T0 + STARTS["depth"], T0 + int(spec.seconds * 1e9), PERIODS["depth"]))}
    with Ros2LogWriter(path, chunk_size=64 * 1024) as w:  # small chunks: a cut file keeps most of its data
        for t, kind, _i in events:
            s = (t - T0) / 1e9
            if kind == "joints":
                vel = sig.joint_vel(s) if spec.joint_velocity else ()
                w.joint_state("/joint_states", t, spec.names, sig.joints(s), vel)
            elif kind == "imu":
                w.imu("/imu", t, sig.q(s), sig.gyro_body(), has_orientation=spec.imu_orientation)
            elif kind == "odom":
                w.odometry("/odom", t, sig.pos(s), sig.q(s), sig.v_body, sig.gyro_body())
            elif kind == "depth":
                v = depth_value(depth_idx[t])
                if spec.depth_encoding == "32FC1":
                    img = np.full(spec.depth_shape, v / 1000.0, np.float32)
                    img[0, 0], img[0, 1], img[0, 2] = np.nan, np.inf, 9.0  # invalid, invalid, beyond the far clip
                else:
                    img = np.full(spec.depth_shape, v, np.uint16)
                w.image(DEPTH_TOPIC, t, img, encoding=None if spec.depth_encoding in ("16UC1", "32FC1") else spec.depth_encoding)
                if spec.camera_info:
                    w.camera_info(CAMERA_INFO_TOPIC, t, log_camera(spec))
            elif kind == "command":
                w.joint_state("/joint_command", t, spec.names, sig.command(cmd_index(t)))
            elif kind == "target":
                w.point("/target", t, sig.target(s))
    return st


def expected_ticks(st: dict[str, list[int]], max_gap_ns: int = 500_000_000) -> np.ndarray:
    """Re-derived here: frames on the absolute 20 ms grid where every sensor stream is live."""
    a = max(st[k][0] for k in PERIODS)
    b = min([st[k][-1] for k in ("joints", "imu", "odom")] + [st["depth"][-1] + max_gap_ns])
    first = -(-a // GRID) * GRID
    return np.arange(first, b + 1, GRID, dtype=np.int64)


@pytest.fixture(scope="module")
def base_log(tmp_path_factory):
    path = tmp_path_factory.mktemp("logs") / "g1.mcap"
    return path, write_log(path)


# ------------------------------------------------------------------ import: values, clock, resampling
def test_resampled_values_match_the_signals_the_log_was_written_from(base_log):
    path, st = base_log
    sig = Signals()
    res = convert_log(path, TopicMap())
    assert len(res.episodes) == 1 and res.dropped == 0 and res.damage is None
    ep = res.episodes[0]
    ticks = expected_ticks(st)
    assert len(ep) == len(ticks) and ep.meta.seed == ticks[0] // 1_000_000  # first frame's UNIX time in ms
    assert (ep.meta.phase, ep.meta.family, ep.meta.plan_index) == ("real", "real", -1)
    s = (ticks - T0) / 1e9
    # 500 Hz sinusoids, linearly interpolated: error <= A (2πf)² dt² / 8 ≈ 2e-5 rad
    np.testing.assert_allclose(STATE.get(ep.state, "joint_pos"), sig.joints(s), atol=1e-4)
    np.testing.assert_allclose(STATE.get(ep.state, "joint_vel"), sig.joint_vel(s), atol=1e-3)
    assert np.abs(STATE.get(ep.state, "joint_pos") - sig.joints(s)).max() > 1e-7  # really interpolated, not sampled
    # orientation: slerp is exact for a constant body rate
    np.testing.assert_allclose(STATE.get(ep.state, "gravity_b"), geo.gravity_in_body(sig.q(s)), atol=1e-6)
    np.testing.assert_allclose(STATE.get(ep.state, "ang_vel_b"), np.broadcast_to(sig.gyro_body(), (len(s), 3)), atol=1e-6)
    np.testing.assert_allclose(STATE.get(ep.state, "lin_vel_b"), np.broadcast_to(sig.v_body, (len(s), 3)), atol=1e-6)
    np.testing.assert_allclose(PRIVILEGED.get(ep.privileged, "base_pos_w"), sig.pos(s), atol=1e-5)
    q = PRIVILEGED.get(ep.privileged, "base_quat_w")
    np.testing.assert_allclose(np.abs(np.sum(q * sig.q(s), -1)), 1.0, atol=1e-6)
    # target: held, turned into the base heading frame
    rel = sig.target(s) - sig.pos(s)
    yaw = sig.yaw_rate * s
    want_h = np.stack(
        [np.cos(yaw) * rel[:, 0] + np.sin(yaw) * rel[:, 1], -np.sin(yaw) * rel[:, 0] + np.cos(yaw) * rel[:, 1], rel[:, 2]], 1
    )
    np.testing.assert_allclose(TARGET.get(ep.target, "target_h"), want_h, atol=1e-5)
    np.testing.assert_allclose(PRIVILEGED.get(ep.privileged, "target_w"), sig.target(s), atol=1e-6)
    # depth: the latest camera frame at or before each tick, reprojected 48x80 -> 64x64 through the
    # logged camera_info: a wall facing the camera (one z-depth) stays one z-depth where the logged
    # camera sees (its 62 degrees of the dataset's 90 vertically), and is invalid beyond
    assert ep.depth_mm.shape == (len(s), *DEPTH_SHAPE)
    latest = np.searchsorted(np.array(st["depth"]), ticks, side="right") - 1
    np.testing.assert_array_equal(ep.depth_mm[:, 32, 32], [depth_value(i) for i in latest])
    seen = (ep.depth_mm > 0).all(0)
    assert seen[32].all() and not seen[0].any() and not seen[-1].any()  # 90 degrees across, 62 high
    assert 0.55 < seen.mean() < 0.75  # 2 atan(24 / 40) = 62 degrees: 38 or so of the 64 rows
    assert (ep.depth_mm[:, seen] == ep.depth_mm[:, 32:33, 32]).all()
    rec = import_record(ep.meta.settings)
    assert rec["depth_camera"]["intrinsics"] == vars(log_camera(LogSpec()))
    assert rec["depth_camera"]["from"] == f"{CAMERA_INFO_TOPIC} (beside the depth topic)"
    # actions: the command in force at the end of each step; prev_action the one just before it
    cmd_t = np.array(st["command"])
    k_act = np.searchsorted(cmd_t, ticks + GRID - 1, side="right") - 1
    k_prev = np.searchsorted(cmd_t, ticks - 1, side="right") - 1
    want_act = np.stack([sig.command(cmd_index(cmd_t[k])) for k in k_act])
    np.testing.assert_allclose(ACTION.get(ep.action, "joint_target"), want_act, atol=1e-6)
    prev = STATE.get(ep.state, "prev_action")
    for i, k in enumerate(k_prev):
        want = sig.command(cmd_index(cmd_t[k])) if k >= 0 else STATE.get(ep.state, "joint_pos")[i]
        np.testing.assert_allclose(prev[i], want, atol=1e-6)
    np.testing.assert_allclose(prev[1:], ep.action[:-1], atol=1e-6)
    # not logged: the free-running gait clock from [0, π]; no reward, done at the end
    np.testing.assert_allclose(STATE.get(ep.state, "gait_clock")[0], [0, 0, 1, -1], atol=1e-12)
    assert not ep.reward.any() and ep.done[-1] and not ep.done[:-1].any() and not ep.success.any()
    assert res.messages["joint_states"] == len(st["joints"])


def test_fast_paths_equal_decoding_every_message(base_log, tmp_path):
    """Selective decoding + offsets learned from mcap_ros2 give the same episode as decoding everything."""
    for path in (base_log[0], tmp_path / "no_vel.mcap"):
        if not path.exists():
            write_log(path, LogSpec(joint_velocity=False, seconds=2.0))
        fast, full = convert_log(path, TopicMap()).episodes[0], convert_log(path, TopicMap(), fast=False).episodes[0]
        for k in ("state", "target", "depth_mm", "action", "privileged"):
            np.testing.assert_array_equal(getattr(fast, k), getattr(full, k), err_msg=k)


def test_missing_joint_velocities_become_the_slope_of_positions(tmp_path):
    write_log(tmp_path / "a.mcap", LogSpec(joint_velocity=False, seconds=2.0))
    ep = convert_log(tmp_path / "a.mcap", TopicMap()).episodes[0]
    s = (ep.meta.seed * 1_000_000 + np.arange(len(ep)) * GRID - T0) / 1e9
    sig = Signals()
    bound = (sig.amp * (2 * np.pi * sig.freq) ** 2).max() * PERIODS["joints"] / 1e9 / 2  # |q''| dt / 2
    np.testing.assert_allclose(STATE.get(ep.state, "joint_vel"), sig.joint_vel(s), atol=1.05 * bound)


def test_stamps_out_of_file_order_are_read_again_in_full(tmp_path, base_log):
    path = tmp_path / "swapped.mcap"
    write_log(path, LogSpec(swap_joint_stamps=300))
    res = convert_log(path, TopicMap())
    assert any("backwards" in n for n in res.notes)
    np.testing.assert_array_equal(res.episodes[0].state, convert_log(base_log[0], TopicMap()).episodes[0].state)


def test_gaps_split_episodes_and_long_ones_are_cut(tmp_path):
    path = tmp_path / "gap.mcap"
    st = write_log(path, LogSpec(seconds=5.0, gap=(1.2, 1.0)))
    eps = convert_log(path, TopicMap()).episodes
    assert len(eps) == 2
    before = {k: [t for t in v if t < T0 + 1_200_000_000] for k, v in st.items()}
    assert len(eps[0]) == len(expected_ticks(before))
    assert eps[1].meta.seed * 1_000_000 >= T0 + 2_200_000_000 and len(eps[1]) > len(eps[0])
    cut = convert_log(path, TopicMap(), ImportOptions(episode_s=1.0, min_episode_s=0.0))
    assert [len(e) for e in cut.episodes] == [50, len(eps[0]) - 50, 50, 50, len(eps[1]) - 100]
    long = convert_log(path, TopicMap(), ImportOptions(min_episode_s=1.5))
    assert [len(e) for e in long.episodes] == [len(eps[1])] and long.dropped == 1
    merged = convert_log(path, TopicMap(), ImportOptions(max_gap_s=1.5))
    assert len(merged.episodes) == 1  # the 1 s gap is now bridged by interpolation


def test_32fc1_depth_in_metres_and_imu_without_orientation(tmp_path):
    path = tmp_path / "f32.mcap"
    write_log(path, LogSpec(depth_encoding="32FC1", depth_shape=DEPTH_SHAPE, imu_orientation=False, seconds=2.0))
    ep = convert_log(path, TopicMap()).episodes[0]
    assert ep.depth_mm[0, 0, 0] == 0 and ep.depth_mm[0, 0, 1] == 0  # NaN, inf -> invalid
    assert ep.depth_mm[0, 0, 2] == round(DEPTH_FAR * 1000)  # 9 m -> the far clip
    assert ep.depth_mm[0, 5, 5] == depth_value(0)  # metres -> millimetres
    s = (ep.meta.seed * 1_000_000 + np.arange(len(ep)) * GRID - T0) / 1e9
    np.testing.assert_allclose(STATE.get(ep.state, "gravity_b"), geo.gravity_in_body(Signals().q(s)), atol=1e-6)
    tm = parse_map({"topics": {"odometry": None}})
    with pytest.raises(ValueError, match="reports no orientation"):
        convert_log(path, tm)


def test_joint_names_of_the_log_are_mapped(tmp_path, base_log):
    names = tuple(f"j{i:02d}" for i in range(len(JOINT_NAMES)))
    path = tmp_path / "renamed.mcap"
    write_log(path, LogSpec(names=names[::-1]))  # another order too
    with pytest.raises(ValueError, match=r"joint names on /joint_states do not match.*29 missing.*left_hip_pitch_joint.*j28"):
        convert_log(path, TopicMap())
    mp = tmp_path / "map.yaml"
    mp.write_text("joints:\n" + "".join(f"  - {n}\n" for n in names))
    ep = convert_log(path, load_map(mp)).episodes[0]
    # the log sent joint i's signal under name names[::-1][i] = j(28-i)
    want = convert_log(base_log[0], TopicMap()).episodes[0]
    np.testing.assert_array_equal(STATE.get(ep.state, "joint_pos"), STATE.get(want.state, "joint_pos")[:, ::-1])


def test_map_file_errors_are_readable(tmp_path):
    bad = tmp_path / "bad.yaml"
    for text, msg in [
        ("topicz: {}", "unknown key"),
        ("topics: {lidar: /x}", "unknown role"),
        ("clock: gps", "clock must be"),
        ("joints: {knee: k}", "unknown dataset joint"),
        ("topics: [", "not valid YAML"),
        ("topics: {imu: null, odometry: null}", "imu or an odometry"),
    ]:
        bad.write_text(text)
        with pytest.raises(ValueError, match=msg):
            load_map(bad)


def test_print_map_shows_the_defaults_merged_with_the_file(tmp_path):
    import yaml

    mp = tmp_path / "map.yaml"
    mp.write_text("clock: log\ntopics: {depth: /d435/depth, command: null}\njoints: {left_knee_joint: L_KNEE}\n")
    r = CliRunner().invoke(_app(), ["import-mcap", "--print-map", "--map", str(mp)])
    shown = yaml.safe_load(r.stdout)
    assert r.exit_code == 0 and shown["clock"] == "log" and shown["joints"] == {"left_knee_joint": "L_KNEE"}
    assert shown["topics"]["depth"] == "/d435/depth" and shown["topics"]["command"] is None
    assert shown["topics"]["joint_states"] == "/joint_states"  # a default
    assert parse_map(shown).topics == load_map(mp).topics  # what is printed reads back as the same map


# ------------------------------------------------------------------ errors through the command
def _app():
    from cli.mcap_cmd import export_mcap_command, import_mcap_command

    app = typer.Typer()
    app.command("import-mcap")(import_mcap_command)
    app.command("export-mcap")(export_mcap_command)
    return app


def invoke(*args):
    r = CliRunner().invoke(_app(), [str(a) for a in args])
    return r.exit_code, " ".join(r.output.split())


def _json_log(path: Path) -> None:
    from mcap.writer import Writer

    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        sid = w.register_schema("sensor_msgs/msg/JointState", "jsonschema", b"{}")
        cid = w.register_channel("/joint_states", "json", sid)
        w.add_message(cid, T0, b"{}", T0)
        w.finish()


@pytest.mark.parametrize("case", ["missing_topic", "bad_encoding", "json", "wrong_type", "not_mcap", "joint_mismatch"])
def test_bad_logs_are_one_clear_error_and_write_nothing(case, tmp_path, base_log):
    log = base_log[0]
    args, want = [], []
    if case == "missing_topic":
        mp = tmp_path / "m.yaml"
        mp.write_text("topics: {depth: /camera/depth}\n")
        args, want = (
            ["--map", mp],
            [
                "missing topic(s) depth (/camera/depth)",
                "/joint_states (sensor_msgs/msg/JointState)",
                f"{DEPTH_TOPIC} (sensor_msgs/msg/Image)",
            ],
        )
    elif case == "bad_encoding":
        log = tmp_path / "rgb.mcap"
        write_log(log, LogSpec(depth_encoding="rgb8", seconds=1.0))
        want = ["image encoding 'rgb8' is not a depth image", "16UC1"]
    elif case == "json":
        log = tmp_path / "json.mcap"
        _json_log(log)
        want = ["message encoding 'json' with schema encoding 'jsonschema' is not supported"]
    elif case == "wrong_type":
        mp = tmp_path / "m.yaml"
        mp.write_text("topics: {imu: /joint_command, command: null}\n")
        args, want = ["--map", mp], ["/joint_command is sensor_msgs/msg/JointState; the imu role needs sensor_msgs/Imu"]
    elif case == "not_mcap":
        log = tmp_path / "x.mcap"
        log.write_bytes(b"SQLite format 3\x00" + bytes(100))
        want = ["is not an MCAP file"]
    elif case == "joint_mismatch":
        log = tmp_path / "names.mcap"
        write_log(log, LogSpec(names=tuple(f"motor{i}" for i in range(len(JOINT_NAMES))), seconds=1.0))
        want = ["do not match the map", "motor0", "joints:"]
    code, text = invoke("import-mcap", log, *args, "--root", tmp_path / "ds")
    assert code == 2, text
    assert text.count("error:") == 1 and "Traceback" not in text
    for w in want:
        assert w in text, (w, text)
    assert not (tmp_path / "ds").exists()


def test_truncated_log_is_refused_unless_a_partial_import_is_asked(base_log, tmp_path):
    full = convert_log(base_log[0], TopicMap()).episodes[0]
    cut = tmp_path / "cut.mcap"
    data = base_log[0].read_bytes()
    cut.write_bytes(data[: int(len(data) * 0.6)])
    r = subprocess.run([*CLI, "import-mcap", str(cut), "--root", str(tmp_path / "ds")], capture_output=True, text=True)
    err = " ".join(r.stderr.split())
    assert r.returncode == 2 and "truncated or corrupt" in err and "--allow-partial" in err and "Traceback" not in err
    assert not (tmp_path / "ds").exists()
    part = convert_log(cut, TopicMap(), ImportOptions(allow_partial=True))
    ep = part.episodes[0]
    assert part.damage is not None and any("damaged at byte" in n for n in part.notes)
    assert 0.3 * len(full) < len(ep) < len(full) and ep.meta.seed == full.meta.seed
    np.testing.assert_array_equal(ep.state[:-1], full.state[: len(ep) - 1])  # the intact part is imported as it was
    np.testing.assert_array_equal(ep.depth_mm, full.depth_mm[: len(ep)])


def test_corrupt_chunk_is_refused_unless_partial(base_log, tmp_path):
    data = bytearray(base_log[0].read_bytes())
    bad = tmp_path / "bad.mcap"
    data[len(data) // 2 : len(data) // 2 + 64] = bytes(64)  # a damaged chunk, footer intact
    bad.write_bytes(bytes(data))
    code, text = invoke("import-mcap", bad, "--root", tmp_path / "ds")
    assert code == 2 and "is corrupt near byte" in text and "--allow-partial" in text
    part = convert_log(bad, TopicMap(), ImportOptions(allow_partial=True))
    full = convert_log(base_log[0], TopicMap()).episodes[0]
    assert part.damage is not None and 0 < part.frames < len(full)


def test_cli_import_writes_a_valid_dataset_and_refuses_to_overwrite(base_log, tmp_path):
    from dwmp_data.dataset_check import content_hash, validate
    from dwmp_data.lerobot_io import episode_table
    from dwmp_data.sampler import FrameStore

    second = tmp_path / "second.mcap"
    write_log(second, LogSpec(seconds=2.0, command=False, target=False))
    root, ds = tmp_path / "datasets", tmp_path / "datasets" / "local" / "real_g1"
    code, text = invoke("import-mcap", base_log[0], second, "--root", root)
    assert code == 0, text
    assert "2 episode(s) written" in text and "no /joint_command (command)" in text
    assert validate(ds) == []
    rows = episode_table(ds)
    assert [r_["phase"] for r_ in rows] == ["real", "real"] and rows[0]["policy_id"] == "mcap:g1.mcap"
    store = FrameStore.open(ds, cache_dir=tmp_path / "frames")
    want = convert_log(base_log[0], TopicMap()).episodes[0]
    sl = slice(rows[0]["from"], rows[0]["to"])
    np.testing.assert_array_equal(store.arrays["observation.state"][sl], want.state)
    np.testing.assert_array_equal(store.arrays["observation.depth"][sl], want.depth_mm)
    np.testing.assert_array_equal(store.arrays["action"][sl], want.action)
    before = content_hash(ds)
    code, text = invoke("import-mcap", second, "--root", root)
    assert code == 2 and "--append" in text and content_hash(ds) == before
    res = import_logs([second], TopicMap(), ds, "local/real_g1", append=True, log=lambda *_: None)
    assert res.written == 1 and len(episode_table(ds)) == 3 and validate(ds) == []


# ------------------------------------------------------------------ export, round trip, Rerun
EXPORT_MAP = (
    "topics: {joint_states: /joint_states, command: /joint_targets, odometry: /odom, depth: /depth, target: /target, imu: null,"
    " camera_info: /depth/camera_info}\n"
)


@pytest.fixture(scope="module")
def exported(tiny_dataset, tmp_path_factory):
    from dwmp_data.mcap_io.foxglove_export import export_episode, read_dataset_episode

    work = tmp_path_factory.mktemp("export")
    ep = read_dataset_episode(tiny_dataset, 1, cache_dir=work / "frames")
    res = export_episode(ep, work / "ep1.mcap")
    return ep, res, work


def _read_back(path: Path) -> dict[str, list]:
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory

    out: dict[str, list] = {}
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for schema, channel, message, decoded in reader.iter_decoded_messages():
            out.setdefault(channel.topic, []).append((schema.name, message.log_time, decoded))
        out["__metadata"] = list(reader.iter_metadata())
    return out


def test_export_holds_the_dataset_episode_in_foxglove_schemas(exported):
    from dwmp_data.sim.scenes import make_scene

    ep, res, _ = exported
    msgs = _read_back(res.path)
    T = len(ep)
    schemas = {t: v[0][0] for t, v in msgs.items() if not t.startswith("__")}
    assert schemas == {
        "/joint_states": "foxglove.JointStates",
        "/joint_targets": "foxglove.JointStates",
        "/tf": "foxglove.FrameTransforms",
        "/odom": "foxglove.Odometry",
        "/depth": "foxglove.RawImage",
        "/depth/camera_info": "foxglove.CameraCalibration",
        "/target": "foxglove.Point3InFrame",
        "/scene": "foxglove.SceneUpdate",
        "/step": "dwmp.Step",
    }
    for topic in ("/joint_states", "/joint_targets", "/tf", "/odom", "/step"):
        assert len(msgs[topic]) == T
        assert [m[1] for m in msgs[topic]] == [t * GRID for t in range(T)]  # a simulated episode starts at 0
    t = 7
    js = msgs["/joint_states"][t][2]
    assert [j.name for j in js.joints] == list(JOINT_NAMES)
    np.testing.assert_array_equal([j.position for j in js.joints], STATE.get(ep.state[t], "joint_pos"))
    np.testing.assert_array_equal([j.velocity for j in js.joints], STATE.get(ep.state[t], "joint_vel"))
    np.testing.assert_array_equal([j.position for j in msgs["/joint_targets"][t][2].joints], ep.action[t])
    tf = msgs["/tf"][t][2].transforms[0]
    assert (tf.parent_frame_id, tf.child_frame_id) == ("world", "pelvis")
    np.testing.assert_array_equal(
        [tf.translation.x, tf.translation.y, tf.translation.z], PRIVILEGED.get(ep.privileged[t], "base_pos_w")
    )
    # depth: one image per change of the held camera frame, 16UC1 millimetres
    changes = [0] + [i for i in range(1, T) if not np.array_equal(ep.depth_mm[i], ep.depth_mm[i - 1])]
    assert [m[1] // GRID for m in msgs["/depth"]] == changes and len(changes) < T
    img = msgs["/depth"][1][2]
    assert (img.encoding, img.width, img.height, img.step) == ("16UC1", DEPTH_SHAPE[1], DEPTH_SHAPE[0], 2 * DEPTH_SHAPE[1])
    np.testing.assert_array_equal(np.frombuffer(img.data, "<u2").reshape(DEPTH_SHAPE), ep.depth_mm[changes[1]])
    steps = msgs["/step"]
    np.testing.assert_allclose([m[2].reward for m in steps], ep.reward, rtol=1e-7)
    assert steps[-1][2].done and steps[-1][2].success == bool(ep.success[-1]) and steps[5][2].frame_index == 5
    # the scene: the episode's obstacles, as boxes and cylinders, plus the target
    scene = make_scene(ep.meta.family, ep.meta.split, int(ep.meta.seed), float(ep.meta.difficulty))
    ents = {e.id: e for e in msgs["/scene"][0][2].entities}
    assert set(ents) == {f"obstacle{i}" for i in range(len(scene.primitives))} | {"target"}
    for i, prim in enumerate(scene.primitives):
        e = ents[f"obstacle{i}"]
        shape = e.cubes[0] if prim["kind"] == "box" else e.cylinders[0]
        np.testing.assert_allclose([shape.pose.position.x, shape.pose.position.y, shape.pose.position.z], prim["pos"], atol=1e-6)
        size = [shape.size.x, shape.size.y, shape.size.z]
        want = np.multiply(2, prim["size"]) if prim["kind"] == "box" else [2 * prim["size"][0]] * 2 + [2 * prim["size"][1]]
        np.testing.assert_allclose(size, want, atol=1e-6)
    sp = ents["target"].spheres[0].pose.position
    np.testing.assert_allclose([sp.x, sp.y, sp.z], scene.target, atol=1e-6)
    meta = msgs["__metadata"][0]
    assert meta.name == "dwmp.episode" and meta.metadata["family"] == ep.meta.family
    assert msgs["__metadata"][1].name == "dwmp.import_map" and "imu: null" in msgs["__metadata"][1].metadata["yaml"]


@pytest.mark.parametrize("how", ["no map", "hand-written map"])
def test_export_then_import_gives_the_episode_back(exported, tmp_path, how):
    """Round trip with no --map: the export carries the map that reads it back (dwmp.import_map)."""
    ep, res, _ = exported
    mp = tmp_path / "map.yaml"
    mp.write_text(EXPORT_MAP)
    back = convert_log(res.path, TopicMap() if how == "no map" else load_map(mp))
    assert len(back.episodes) == 1 and back.notes == []
    got = back.episodes[0]
    rec = import_record(got.meta.settings)
    assert rec["depth_camera"]["intrinsics"] == vars(DepthConfig().camera)  # 64x64 in, nothing reprojected
    assert rec["found_by"]["camera_info"] == "map" and rec["found_by"]["command"] == "map"
    assert rec["substitutions"]["ang_vel_b"].startswith("odometry /odom (imu switched off")
    assert len(got) == len(ep) and got.meta.seed == 0
    for block in ("joint_pos", "joint_vel", "lin_vel_b", "ang_vel_b", "prev_action"):
        np.testing.assert_array_equal(STATE.get(got.state, block), STATE.get(ep.state, block), err_msg=block)
    np.testing.assert_allclose(STATE.get(got.state, "gravity_b"), STATE.get(ep.state, "gravity_b"), atol=1e-6)
    np.testing.assert_allclose(got.target, ep.target, atol=1e-5)
    np.testing.assert_array_equal(got.action, ep.action)
    np.testing.assert_array_equal(got.depth_mm, ep.depth_mm)
    for block in ("base_pos_w", "base_quat_w", "target_w"):
        np.testing.assert_array_equal(PRIVILEGED.get(got.privileged, block), PRIVILEGED.get(ep.privileged, block))


def test_export_command_refuses_to_overwrite_and_writes_with_force(tiny_dataset, tmp_path, monkeypatch):
    import dwmp_data.sampler as sampler

    out = tmp_path / "ep0.mcap"
    out.write_bytes(b"keep me")
    r = subprocess.run(
        [*CLI, "export-mcap", "--dataset", str(tiny_dataset), "--episode", "0", "--out", str(out)], capture_output=True, text=True
    )
    assert r.returncode == 2 and "--force" in r.stderr and "Traceback" not in r.stderr and out.read_bytes() == b"keep me"
    monkeypatch.setattr(sampler, "cache_root", lambda: tmp_path / "frames")  # keep the frame cache in tmp
    code, text = invoke("export-mcap", "--dataset", tiny_dataset, "--episode", "99", "--out", tmp_path / "x.mcap")
    assert code == 2 and "has no episode 99" in text and not (tmp_path / "x.mcap").exists()
    code, text = invoke("export-mcap", "--dataset", tiny_dataset, "--episode", "0", "--out", out, "--force")
    assert code == 0, text
    assert "episode 0" in text and "Foxglove" in text
    assert len(_read_back(out)["/joint_states"]) > 10


def test_rerun_reads_the_export(exported):
    _, res, work = exported
    rerun = Path(sys.executable).with_name("rerun")
    info = subprocess.run([str(rerun), "mcap", "info", str(res.path)], capture_output=True, text=True, timeout=120)
    assert info.returncode == 0, info.stderr
    assert f"Messages                 {sum(res.messages.values())}" in info.stdout
    rrd = work / "ep1.rrd"
    conv = subprocess.run(
        [str(rerun), "mcap", "convert", str(res.path), "-o", str(rrd)], capture_output=True, text=True, timeout=120
    )
    assert conv.returncode == 0, conv.stderr
    printed = subprocess.run([str(rerun), "rrd", "print", str(rrd)], capture_output=True, text=True, timeout=120)
    assert printed.returncode == 0, printed.stderr
    lines = printed.stdout.splitlines()

    def rows(entity: str, column: str) -> int:
        return sum(int(ln.split(" with ")[1].split()[0]) for ln in lines if f"- {entity} - " in ln and column in ln)

    # world -> pelvis -> torso_link -> depth_camera per frame, understood as transforms
    assert rows("/tf", "Transform3D:translation") == 3 * res.frames
    assert rows("/depth", "Image:buffer") == res.messages["/depth"]  # depth understood as images
    assert rows("/joint_states", "foxglove.JointStates:message") == res.frames


@pytest.mark.parametrize("size", [8, 30])
def test_a_log_cut_to_a_few_bytes_is_one_error_with_or_without_allow_partial(size, base_log, tmp_path):
    """Issue 14: 8 or 30 bytes of a real log (magic, part of a header) ended in an OSError traceback."""
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(base_log[0].read_bytes()[:size])
    for extra in ((), ("--allow-partial",)):
        code, text = invoke("import-mcap", cut, *extra, "--root", tmp_path / "ds")
        assert code == 2 and text.count("error:") == 1 and "Traceback" not in text, text
        assert not (tmp_path / "ds").exists()
    assert f"{size} bytes, too short for any complete MCAP" in " ".join(
        invoke("import-mcap", cut, "--root", tmp_path / "ds")[1].split()
    )


def test_a_directory_is_not_an_mcap_file(tmp_path):
    d = tmp_path / "log.mcap"
    d.mkdir()
    code, text = invoke("import-mcap", d, "--root", tmp_path / "ds")
    assert code == 2 and "is a directory, not an MCAP file" in " ".join(text.split()), text
