"""Real depth through its own camera (issue 13, part 3): import-mcap reads the depth camera's
intrinsics from ``camera_info`` (or ``depth_intrinsics`` in the map) and reprojects every image
into the dataset's camera; without intrinsics only images already at the dataset's size import,
and that assumption is recorded.

The logs are written with the real ROS 2 MCAP writer; the depth they carry is the simulator's own
render through a RealSense D435 decimated to 106x60, so the imported 64x64 depth can be compared
with what the simulator renders through the dataset's camera at the same instants.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from test_mcap import T0, Signals, invoke
from test_mcap_import_defaults import invoke_dataset

from dwmp_data.camera import Pinhole
from dwmp_data.episodes import depth_to_mm, import_record
from dwmp_data.errors import DatasetError
from dwmp_data.mcap_io.ros2_import import DATASET_CAMERA, convert_log, held
from dwmp_data.mcap_io.ros2_msgs import Ros2LogWriter
from dwmp_data.mcap_io.topic_map import TopicMap, parse_map
from dwmp_data.spec import DEFAULT_JOINT_POS, DEPTH_FAR, JOINT_NAMES

D435 = Pinhole.centred(106, 60, 87.0, 58.0)
DEPTH, INFO = "/camera/depth/image_rect_raw", "/camera/depth/camera_info"
CAMERA_NS = 100_000_000  # 10 Hz camera


@pytest.fixture(scope="module")
def views(g1_assets):
    """The simulator's depth through the D435 and through the dataset camera, for 12 instants of
    the G1 settling in a bar scene (noise off: the comparison is of geometry alone)."""
    from dwmp_data.sim.depth import DepthCamera, DepthConfig, DepthNoise
    from dwmp_data.sim.env import EnvConfig, G1ObstacleEnv
    from dwmp_data.sim.scenes import make_scene

    clean = DepthNoise(enabled=False)
    env = G1ObstacleEnv(EnvConfig(depth=DepthConfig(noise=clean)), seed=3)
    env.reset(make_scene("bar", "seen", 3))
    real = DepthCamera(env.camera.world, env.camera.cam_id, DepthConfig(height=60, width=106, intrinsics=D435, noise=clean))
    out = []
    for _ in range(12):
        for _ in range(5):
            env.step(DEFAULT_JOINT_POS.copy())
        out.append((depth_to_mm(real.render(env.d)), depth_to_mm(env.camera.render(env.d))))
    return out


def write_log(path: Path, images, camera: Pinhole | None = D435, info_topic: str = INFO, cameras=None) -> Path:
    """Joint states, IMU, odometry at their usual rates and one depth image (with its camera_info,
    or ``cameras[i]`` per image) every 100 ms."""
    sig = Signals()
    end = T0 + len(images) * CAMERA_NS
    with Ros2LogWriter(path) as w:
        for t in range(T0, end, 2_000_000):
            s = (t - T0) / 1e9
            w.joint_state("/joint_states", t, JOINT_NAMES, sig.joints(s), sig.joint_vel(s))
            w.imu("/imu", t, sig.q(s), sig.gyro_body())
            if (t - T0) % 20_000_000 == 0:
                w.odometry("/odom", t, sig.pos(s), sig.q(s), sig.v_body, sig.gyro_body())
            if (t - T0) % CAMERA_NS == 0:
                i = (t - T0) // CAMERA_NS
                w.image(DEPTH, t, images[i])
                cam = cameras[i] if cameras is not None else camera
                if cam is not None:
                    w.camera_info(info_topic, t, cam)
    return path


def test_d435_depth_imports_within_a_centimetre_of_the_simulated_dataset_camera(views, tmp_path):
    """The issue's bar: a simulated episode rendered at the real camera's resolution and intrinsics
    and imported: per-pixel error within 1 cm wherever both images are valid (the odd pixel on a
    thin bar's outline aside, as tests/test_camera.py explains)."""
    conv = convert_log(write_log(tmp_path / "d435.mcap", [r for r, _ in views]), TopicMap())
    assert conv.topics["camera_info"] == (INFO, "beside the depth topic")
    assert conv.camera == (D435, f"{INFO} (beside the depth topic)")
    (ep,) = conv.episodes
    ticks = ep.meta.seed * 1_000_000 + np.arange(len(ep), dtype=np.int64) * 20_000_000
    image_at = held(T0 + np.arange(len(views), dtype=np.int64) * CAMERA_NS, ticks)
    far = DEPTH_FAR * 1000
    errs, compared = [], 0
    for t, i in enumerate(image_at):
        got, want = ep.depth_mm[t], views[i][1]
        both = (got > 0) & (want > 0) & (got < far) & (want < far)
        errs.append(np.abs(got.astype(np.int64) - want.astype(np.int64))[both])
        compared += both.sum()
    err = np.concatenate(errs)
    assert compared > 0.3 * ep.depth_mm.size  # 58 of the 90 degrees high, less the far clip
    assert (err > 10).mean() < 5e-4 and np.percentile(err, 99.9) <= 10 and err.max() <= 40, err.max()
    rec = import_record(ep.meta.settings)
    assert rec["depth_camera"] == {"intrinsics": vars(D435), "from": f"{INFO} (beside the depth topic)"}
    assert "depth_intrinsics" not in rec["substitutions"]


def test_intrinsics_in_the_map_stand_in_for_a_missing_camera_info(views, tmp_path):
    images = [r for r, _ in views]
    bare = write_log(tmp_path / "bare.mcap", images, camera=None)
    with pytest.raises(DatasetError, match=r"106x60 and the log has no camera_info .* depth_intrinsics"):
        convert_log(bare, TopicMap())
    k = {"width": 106, "height": 60, "fx": D435.fx, "fy": D435.fy, "cx": D435.cx, "cy": D435.cy}
    by_map = convert_log(bare, parse_map({"depth_intrinsics": k}))
    by_info = convert_log(write_log(tmp_path / "info.mcap", images), TopicMap())
    np.testing.assert_array_equal(by_map.episodes[0].depth_mm, by_info.episodes[0].depth_mm)
    assert by_map.camera == (D435, "depth_intrinsics in the map")
    by_k = convert_log(bare, parse_map({"depth_intrinsics": {"width": 106, "height": 60, "k": D435.k.ravel().tolist()}}))
    np.testing.assert_array_equal(by_k.episodes[0].depth_mm, by_info.episodes[0].depth_mm)
    for bad, why in (
        ({"width": 106, "height": 60, "fx": 0.0, "fy": 1.0, "cx": 1.0, "cy": 1.0}, "focal lengths must be positive"),
        ({"width": 106, "height": 60, "k": [1, 2]}, "k must hold 9 numbers"),
        ({"width": 106, "fx": 50.0}, "depth_intrinsics must be"),
    ):
        with pytest.raises(DatasetError, match=why):
            parse_map({"depth_intrinsics": bad})
    with pytest.raises(DatasetError, match="not both"):
        parse_map({"depth_intrinsics": k, "topics": {"camera_info": INFO}})
    wrong = {**k, "width": 64, "height": 64}
    with pytest.raises(DatasetError, match="are 106x60 but their calibration"):
        convert_log(bare, parse_map({"depth_intrinsics": wrong}))


def test_dataset_sized_depth_without_camera_info_is_taken_as_the_dataset_camera_and_recorded(views, tmp_path):
    conv = convert_log(write_log(tmp_path / "sq.mcap", [s for _, s in views], camera=None), TopicMap())
    ep = conv.episodes[0]
    assert (ep.depth_mm[0] == views[0][1]).all()  # nothing reprojected
    assert import_record(ep.meta.settings)["substitutions"]["depth_intrinsics"].startswith("the dataset camera's (64x64)")
    assert conv.camera[0] == DATASET_CAMERA


def test_calibrations_dwmp_cannot_honour_are_refused_with_nothing_written(views, tmp_path):
    images = [r for r, _ in views]
    wider = Pinhole.centred(106, 60, 90.0, 58.0)
    changing = write_log(tmp_path / "change.mcap", images, cameras=[D435] * 5 + [wider] + [D435] * 6)
    with pytest.raises(DatasetError, match="camera_info changes during the log"):
        convert_log(changing, TopicMap())
    small = write_log(tmp_path / "small.mcap", images, camera=Pinhole.centred(80, 48, 87.0))
    with pytest.raises(DatasetError, match=r"are 106x60 but their calibration .* is for 80x48"):
        convert_log(small, TopicMap())
    # a distorted (unrectified) camera: refused by the CLI with one message, and no dataset made
    distorted = tmp_path / "distorted.mcap"
    sig = Signals()
    with Ros2LogWriter(distorted) as w:
        for t in range(T0, T0 + 1_200_000_000, 2_000_000):
            s = (t - T0) / 1e9
            w.joint_state("/joint_states", t, JOINT_NAMES, sig.joints(s), sig.joint_vel(s))
            w.imu("/imu", t, sig.q(s), sig.gyro_body())
            w.odometry("/odom", t, sig.pos(s), sig.q(s), sig.v_body, sig.gyro_body())
            if (t - T0) % CAMERA_NS == 0:
                w.image(DEPTH, t, images[0])
                w.camera_info(INFO, t, D435, distortion=[0.1, 0.0, 0.0, 0.0, 0.0])
    code, text = invoke("import-mcap", distorted, "--root", tmp_path / "ds")
    assert code == 2 and "distortion" in text and "image_rect_raw" in text and "Traceback" not in text, text
    assert not (tmp_path / "ds").exists()


def test_the_cli_says_which_camera_it_reprojected_from_and_dataset_info_shows_it(views, tmp_path):
    log = write_log(tmp_path / "d435.mcap", [r for r, _ in views])
    code, text = invoke("import-mcap", log, "--root", tmp_path / "ds")
    assert code == 0, text
    assert f"depth: 106x60 (fx {D435.fx:.1f}, fy {D435.fy:.1f}) from {INFO} (beside the depth topic), reprojected" in text
    code, text = invoke_dataset("info", tmp_path / "ds" / "local" / "real_g1", "--episode", 0)
    assert code == 0 and f"depth camera: 106x60 fx {D435.fx:.1f}" in text, text
