"""import-mcap without a map: defaults, presets and type matching find the topics; a signal taken
from another source is recorded, never silent (issue 13, parts 1 and 2).

The logs are written with the real ROS 2 MCAP writer, shaped as the G1 stacks record them:
JointState and Imu at 500 Hz, Odometry at 50 Hz, 16UC1 depth with its camera_info beside.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from test_mcap import GRID, T0, Signals, invoke

from dwmp_data.camera import Pinhole
from dwmp_data.episodes import import_record
from dwmp_data.mcap_io.ros2_import import convert_log
from dwmp_data.mcap_io.ros2_msgs import Ros2LogWriter
from dwmp_data.mcap_io.topic_map import PRESETS, TopicMap, load_map, parse_map
from dwmp_data.spec import JOINT_NAMES, STATE

DWMP = {"joint_states": "/joint_states", "imu": "/imu", "odometry": "/odom", "depth": "/camera/depth/image_rect_raw"}
UNITREE = {"joint_states": "/lowstate/joint_states", "imu": "/imu/data", "odometry": "/odometry", "depth": DWMP["depth"]}
PERIOD = {"joint_states": 2_000_000, "imu": 2_000_000, "odometry": 20_000_000, "depth": 100_000_000, "command": GRID}


def write_stack(
    path: Path, topics: dict[str, str], seconds: float = 2.0, sig: Signals = Signals(), late: dict[str, float] | None = None
) -> Path:
    """A G1 log on the given topics (role -> topic; a role left out is not logged); ``late``: role ->
    seconds its first message comes after the others'."""
    end, late = T0 + int(seconds * 1e9), late or {}
    events = sorted((t, role) for role in topics for t in range(T0 + 500_000 + int(late.get(role, 0) * 1e9), end, PERIOD[role]))
    with Ros2LogWriter(path) as w:
        for t, role in events:
            s, topic = (t - T0) / 1e9, topics[role]
            if role == "joint_states":
                w.joint_state(topic, t, JOINT_NAMES, sig.joints(s), sig.joint_vel(s))
            elif role == "command":
                w.joint_state(topic, t, JOINT_NAMES, sig.joints(s + 0.02))
            elif role == "imu":
                w.imu(topic, t, sig.q(s), sig.gyro_body())
            elif role == "odometry":
                w.odometry(topic, t, sig.pos(s), sig.q(s), sig.v_body, (0.0, 0.0, 0.0))  # leg odometry: no rates
            elif role == "depth":
                w.image(topic, t, np.full((48, 80), 800, np.uint16))
                w.camera_info(topic.rsplit("/", 1)[0] + "/camera_info", t, Pinhole.centred(80, 48, 90.0))
    return path


def record(ep) -> dict:
    rec = import_record(ep.meta.settings)
    assert rec is not None, ep.meta.settings
    return rec


@pytest.fixture(scope="module")
def dwmp_log(tmp_path_factory):
    return write_stack(tmp_path_factory.mktemp("dwmp") / "dwmp.mcap", DWMP)


# ------------------------------------------------------------------ part 1: defaults that find the topics
def test_a_unitree_ros2_log_imports_without_a_map_as_with_the_preset(tmp_path, dwmp_log):
    log = write_stack(tmp_path / "unitree.mcap", UNITREE)
    auto = convert_log(log, TopicMap())
    camera_info = "/camera/depth/camera_info"
    assert {r: t for r, (t, _) in auto.topics.items()} == {**UNITREE, "camera_info": camera_info}
    assert {how for _, how in auto.topics.values()} == {"known name", "default name", "beside the depth topic"}
    preset = convert_log(log, load_map("unitree-ros2"))
    same = convert_log(dwmp_log, TopicMap())  # the same signals under dwmp's own names
    for a, b, c in zip(auto.episodes, preset.episodes, same.episodes, strict=True):
        np.testing.assert_array_equal(a.state, c.state)
        np.testing.assert_array_equal(b.state, c.state)
        np.testing.assert_array_equal(a.depth_mm, c.depth_mm)
    rec = record(auto.episodes[0])
    assert rec["map"]["topics"]["imu"] == "/imu/data" and rec["found_by"]["imu"] == "known name"
    assert rec["found_by"]["joint_states"] == "known name" and record(preset.episodes[0])["found_by"]["imu"] == "map"


@pytest.mark.parametrize("depth", PRESETS["realsense"]["depth"])
def test_realsense_depth_topics_are_found_beside_their_camera_info(tmp_path, depth):
    log = write_stack(tmp_path / "rs.mcap", {**DWMP, "depth": depth})
    for tm in (TopicMap(), load_map("realsense")):
        conv = convert_log(log, tm)
        assert conv.topics["depth"][0] == depth and (conv.episodes[0].depth_mm[:, 32, 32] == 800).all()
        assert conv.topics["camera_info"] == (depth.rsplit("/", 1)[0] + "/camera_info", "beside the depth topic")


def test_roles_are_matched_by_type_when_no_known_name_is_present(tmp_path):
    topics = {"joint_states": "/g1/js", "imu": "/g1/imu", "odometry": "/g1/odom", "depth": "/d435/depth/image"}
    log = write_stack(tmp_path / "odd.mcap", topics)
    code, text = invoke("import-mcap", log, "--root", tmp_path / "ds")
    assert code == 0, text
    assert "imu /g1/imu (only sensor_msgs/Imu channel)" in text
    assert "joint_states /g1/js (only sensor_msgs/JointState channel)" in text
    code, text = invoke_dataset("info", tmp_path / "ds" / "local" / "real_g1", "--episode", 0)
    assert code == 0 and "/g1/odom" in text and "substitutions" in text


def invoke_dataset(*args):
    from typer.testing import CliRunner

    from cli.dataset_cmd import app

    r = CliRunner().invoke(app, [str(a) for a in args])
    return r.exit_code, " ".join(r.output.split())


def test_a_command_is_never_taken_for_the_joint_states_by_type(tmp_path):
    # a known command name beside one unknown JointState: each keeps its role
    log = write_stack(tmp_path / "cmd.mcap", {**DWMP, "joint_states": "/g1/js", "command": "/joint_command"})
    conv = convert_log(log, TopicMap())
    assert conv.topics["joint_states"] == ("/g1/js", "only sensor_msgs/JointState channel")
    assert conv.topics["command"] == ("/joint_command", "default name")
    # two JointStates of unknown names: ambiguous, whichever is the command
    log = write_stack(tmp_path / "two.mcap", {**DWMP, "joint_states": "/g1/js", "command": "/g1/targets"})
    code, text = invoke("import-mcap", log, "--root", tmp_path / "ds")
    assert code == 2 and text.count("error:") == 1 and "Traceback" not in text
    assert "ambiguous: joint_states is one of /g1/js, /g1/targets" in text and "--map" in text
    assert not (tmp_path / "ds").exists()
    # the map settles it, and the other stays unused (the command is not guessed either)
    conv = convert_log(log, parse_map({"topics": {"joint_states": "/g1/js"}}))
    assert "command" not in conv.topics and "joint_states" in conv.topics
    assert "no command topic" in record(conv.episodes[0])["substitutions"]["action"]


def test_the_default_name_wins_over_another_known_name(tmp_path):
    log = write_stack(tmp_path / "both.mcap", {**UNITREE, "odometry": "/odom"})
    with_both = write_stack(tmp_path / "both2.mcap", {**UNITREE, "odometry": "/odom", "command": "/odometry"})
    assert convert_log(log, TopicMap()).topics["odometry"] == ("/odom", "default name")
    # a known name of one role holding another type is no candidate (here a JointState on /odometry)
    conv = convert_log(with_both, TopicMap())
    assert conv.topics["odometry"] == ("/odom", "default name") and "command" not in conv.topics


def test_every_missing_role_is_listed_in_one_error(tmp_path):
    log = write_stack(tmp_path / "js.mcap", {"joint_states": "/lowstate/joint_states"})
    code, text = invoke("import-mcap", log, "--root", tmp_path / "ds")
    assert code == 2 and text.count("error:") == 1, text
    for role in ("imu (/imu, /imu/data or any sensor_msgs/Imu)", "odometry (/odom, /odometry", "depth (/camera/depth"):
        assert role in text, (role, text)
    assert "/lowstate/joint_states (sensor_msgs/msg/JointState)" in text and not (tmp_path / "ds").exists()


def test_a_preset_requires_its_topics_and_unknown_presets_are_refused(tmp_path, dwmp_log):
    code, text = invoke("import-mcap", dwmp_log, "--map", "unitree-ros2", "--root", tmp_path / "ds")
    assert code == 2 and "joint_states (/lowstate/joint_states)" in text and "imu (/imu/data)" in text, text
    code, text = invoke("import-mcap", dwmp_log, "--map", "unitree", "--root", tmp_path / "ds")
    assert code == 2 and "nor is it a preset: unitree-ros2, realsense" in text
    code, text = invoke("import-mcap", "--print-map", "--map", "unitree-ros2")
    assert code == 0 and "/lowstate/joint_states" in text and "- /odometry" in text


# ------------------------------------------------------------------ part 2: never substitute silently
def test_a_missing_imu_is_an_error_and_switching_it_off_is_a_recorded_substitution(tmp_path):
    from dwmp_data.dataset_check import dataset_info, validate

    log = write_stack(tmp_path / "noimu.mcap", {k: v for k, v in UNITREE.items() if k != "imu"})
    code, text = invoke("import-mcap", log, "--root", tmp_path / "ds")
    assert code == 2 and "missing topic(s) imu" in text and "switch imu off with null" in text, text
    mp = tmp_path / "m.yaml"
    mp.write_text("topics: {imu: null}\n")
    code, text = invoke("import-mcap", log, "--map", mp, "--root", tmp_path / "ds")
    assert code == 0, text
    assert "substituted: ang_vel_b <- odometry /odometry (imu switched off in the map)" in text
    ds = tmp_path / "ds" / "local" / "real_g1"
    assert validate(ds) == []
    subs = dataset_info(ds)["substitutions"]
    assert subs["ang_vel_b"] == {"odometry /odometry (imu switched off in the map)": 1}
    assert subs["gravity_b"] and "joint_vel" not in subs
    code, text = invoke_dataset("info", ds)
    assert code == 0 and "substitutions in imported episodes" in text and "ang_vel_b" in text


def test_the_gyro_is_used_when_the_imu_is_present(tmp_path):
    conv = convert_log(write_stack(tmp_path / "u.mcap", UNITREE), TopicMap())
    ep = conv.episodes[0]
    np.testing.assert_allclose(STATE.get(ep.state, "ang_vel_b"), np.broadcast_to(Signals().gyro_body(), (len(ep), 3)), atol=1e-6)
    subs = record(ep)["substitutions"]
    assert {"ang_vel_b", "gravity_b", "lin_vel_b", "joint_vel"}.isdisjoint(subs)
    assert set(subs) >= {"action", "prev_action", "target_h", "gait_clock"}  # no command, no target: recorded


def test_partial_substitutions_say_how_many_frames(tmp_path):
    # the command starts late: the first frames' action is the measured position, and says so
    log = write_stack(tmp_path / "c.mcap", {**DWMP, "command": "/joint_command"}, late={"command": 0.1})
    ep = convert_log(log, TopicMap()).episodes[0]
    subs = record(ep)["substitutions"]
    assert subs["prev_action"] == f"measured joint positions before the first command (5 of {len(ep)} frames)"
    assert subs["action"] == f"measured joint positions before the first command (4 of {len(ep)} frames)"


def test_older_episode_settings_read_as_no_import_record():
    assert import_record(None) is None and import_record("{}") is None and import_record("not json") is None
    assert import_record(json.dumps({"import": {"substitutions": {}}})) == {"substitutions": {}}
