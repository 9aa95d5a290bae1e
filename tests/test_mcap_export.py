"""Foxglove export of a real collected episode: depth that Foxglove can place and project (issue 13,
part 4). Everything is read back from the MCAP file with the ``mcap`` reader and the protobuf
decoder, and checked against the simulator's own kinematics and depth camera."""

from __future__ import annotations

from collections import Counter

import numpy as np
import pytest
from test_mcap import _read_back

from dwmp_data.episodes import depth_to_m
from dwmp_data.mcap_io import geometry as geo
from dwmp_data.sim.depth import DepthConfig
from dwmp_data.sim.robot import replay_kinematics
from dwmp_data.spec import DEPTH_FAR, PRIVILEGED, STATE

NO_RETURN = 0.95  # depth beyond this share of the far clip hit nothing (as in rerun_episode)


@pytest.fixture(scope="module")
def exported(tiny_dataset, tmp_path_factory):
    from dwmp_data.mcap_io.foxglove_export import export_episode, read_dataset_episode

    work = tmp_path_factory.mktemp("export_camera")
    ep = read_dataset_episode(tiny_dataset, 1, cache_dir=work / "frames")
    res = export_episode(ep, work / "ep1.mcap")
    return ep, res, _read_back(res.path)


def _chain_to_world(tf_msg, frame: str) -> tuple[np.ndarray, np.ndarray]:
    """(R, p) of ``frame`` in the world, composed from one FrameTransforms message."""
    by_child = {t.child_frame_id: t for t in tf_msg.transforms}
    R, p = np.eye(3), np.zeros(3)
    seen = []
    while frame != "world":
        assert frame in by_child and frame not in seen, f"no transform chain from world to {frame} ({seen})"
        seen.append(frame)
        t = by_child[frame]
        r = geo.to_matrix(np.array([t.rotation.w, t.rotation.x, t.rotation.y, t.rotation.z]))
        R, p = r @ R, r @ p + [t.translation.x, t.translation.y, t.translation.z]
        frame = t.parent_frame_id
    return R, p


def test_each_schema_is_registered_once(exported):
    from mcap.reader import make_reader

    _, res, _ = exported
    with open(res.path, "rb") as f:
        summary = make_reader(f).get_summary()
    names = Counter(s.name for s in summary.schemas.values())
    assert names and all(n == 1 for n in names.values()), names
    assert names["foxglove.JointStates"] == 1 and len(summary.channels) == len(res.messages)


def test_depth_frames_have_a_transform_chain_and_matching_calibration(exported):
    ep, _, msgs = exported
    tf_at = {t: m for _, t, m in msgs["/tf"]}
    cal_at = {t: m for _, t, m in msgs["/depth/camera_info"]}
    cfg = DepthConfig(height=ep.depth_mm.shape[1], width=ep.depth_mm.shape[2])
    (fx, fy), cx, cy = cfg.focal_px, (cfg.width - 1) / 2, (cfg.height - 1) / 2
    assert {s for s, _, _ in msgs["/depth/camera_info"]} == {"foxglove.CameraCalibration"}
    kin = replay_kinematics(
        PRIVILEGED.get(ep.privileged, "base_pos_w").astype(np.float64),
        PRIVILEGED.get(ep.privileged, "base_quat_w").astype(np.float64),
        STATE.get(ep.state, "joint_pos").astype(np.float64),
    )
    optical = np.diag([1.0, -1.0, -1.0])  # optical axes (x right, y down, z forward) in MuJoCo's camera axes
    positions = []
    for _, t_ns, img in msgs["/depth"]:
        cal = cal_at[t_ns]
        assert cal.frame_id == img.frame_id and (cal.width, cal.height) == (img.width, img.height)
        np.testing.assert_allclose(cal.K, [fx, 0, cx, 0, fy, cy, 0, 0, 1])
        np.testing.assert_allclose(cal.P, [fx, 0, cx, 0, 0, fy, cy, 0, 0, 0, 1, 0])
        assert cal.distortion_model == "plumb_bob" and not any(cal.D)
        R, p = _chain_to_world(tf_at[t_ns], img.frame_id)
        t = t_ns // 20_000_000
        # the exported chain puts the optical frame where forward kinematics puts the camera
        np.testing.assert_allclose(p, kin.camera_pos[t], atol=1e-5)
        np.testing.assert_allclose(R, kin.camera_mat[t] @ optical, atol=1e-5)
        positions.append(p)
    assert np.ptp(np.array(positions)[:, 0]) > 0.1  # the camera moves with the robot


def test_back_projected_depth_puts_the_floor_at_z_zero(exported):
    """Only what the file holds: K, the transforms at each image's time and the 16UC1 pixels."""
    _, _, msgs = exported
    tf_at = {t: m for _, t, m in msgs["/tf"]}
    cal_at = {t: m for _, t, m in msgs["/depth/camera_info"]}
    clouds = []
    for _, t_ns, img in msgs["/depth"]:
        K = np.array(cal_at[t_ns].K).reshape(3, 3)
        z = depth_to_m(np.frombuffer(img.data, "<u2").reshape(img.height, img.width))
        v, u = np.mgrid[0 : img.height, 0 : img.width]
        ok = (z > 0) & (z < NO_RETURN * DEPTH_FAR)
        pix = np.stack([u[ok], v[ok], np.ones(ok.sum())])
        cam = (np.linalg.inv(K) @ pix) * z[ok]  # optical frame: z forward
        R, p = _chain_to_world(tf_at[t_ns], img.frame_id)
        clouds.append((R @ cam).T + p)
    pts = np.concatenate(clouds)
    assert len(clouds) > 1 and len(pts) > 1000
    assert np.percentile(pts[:, 2], 5) == pytest.approx(0.0, abs=0.05)  # the floor lands at z = 0
    assert np.percentile(pts[:, 2], 1) > -0.1  # nothing seen below the floor


def test_rerun_reads_the_camera_chain_and_calibration(exported, tmp_path):
    """Rerun's MCAP reader turns the chain into transforms between named frames, the calibration
    into a pinhole: the same file places the depth in both viewers."""
    import subprocess
    import sys
    from pathlib import Path

    _, res, _ = exported
    rerun, rrd = Path(sys.executable).with_name("rerun"), tmp_path / "ep.rrd"
    conv = subprocess.run(
        [str(rerun), "mcap", "convert", str(res.path), "-o", str(rrd)], capture_output=True, text=True, timeout=120
    )
    assert conv.returncode == 0, conv.stderr
    printed = subprocess.run([str(rerun), "rrd", "print", str(rrd)], capture_output=True, text=True, timeout=120)
    assert printed.returncode == 0, printed.stderr

    def rows(entity: str, column: str) -> int:
        lines = printed.stdout.splitlines()
        return sum(int(ln.split(" with ")[1].split()[0]) for ln in lines if f"- {entity} - " in ln and column in ln)

    assert rows("/tf", "Transform3D:child_frame") == 3 * res.frames  # world->pelvis->torso_link->depth_camera
    assert rows("/depth/camera_info", "Pinhole:image_from_camera") == res.messages["/depth"]
    assert rows("/depth", "CoordinateFrame:frame") == res.messages["/depth"]
