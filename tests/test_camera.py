"""One camera model (issue 13): the simulator renders any pinhole, and real depth reprojected into
the dataset's camera matches what the simulator renders there."""

from __future__ import annotations

import numpy as np
import pytest

from dwmp_data.camera import Pinhole, depth_noise_scale, reproject_depth
from dwmp_data.episodes import depth_to_mm
from dwmp_data.errors import UsageError
from dwmp_data.sim.depth import DepthCamera, DepthConfig, DepthNoise, apply_noise
from dwmp_data.sim.env import EnvConfig, G1ObstacleEnv
from dwmp_data.sim.scenes import make_scene
from dwmp_data.spec import DEFAULT_JOINT_POS, DEPTH_FAR

#: A RealSense D435 depth stream decimated to 106x60 (87 x 58 degrees), as onboard pipelines use it.
D435 = Pinhole.centred(106, 60, 87.0, 58.0)
CLEAN = DepthNoise(enabled=False)


def test_pinhole_conventions():
    cam = DepthConfig().camera
    assert (cam.width, cam.height) == (64, 64) and cam.cx == cam.cy == 31.5
    assert cam.fov_deg == pytest.approx((90.0, 90.0))
    rays = cam.rays()
    u, v = cam.project(rays)
    grid_u, grid_v = np.meshgrid(np.arange(64), np.arange(64))
    assert np.allclose(u, grid_u.ravel()) and np.allclose(v, grid_v.ravel())  # pixel centres at integers
    assert rays[0, 0] < 0 and rays[0, 1] < 0  # row 0, column 0: left and up (y down)
    assert np.allclose(Pinhole.from_k(106, 60, D435.k.ravel()).k, D435.k)
    assert D435.fov_deg == pytest.approx((87.0, 58.0))
    with pytest.raises(UsageError, match="focal"):
        Pinhole(10, 10, 0.0, 1.0, 5.0, 5.0)
    with pytest.raises(UsageError, match="intrinsics are for 106x60"):
        DepthConfig(height=64, width=64, intrinsics=D435)


def _views(family: str, seed: int, steps: int) -> tuple[np.ndarray, np.ndarray]:
    """The same simulator state rendered through the D435 and through the dataset's camera (mm)."""
    env = G1ObstacleEnv(EnvConfig(depth=DepthConfig(noise=CLEAN)), seed=seed)
    env.reset(make_scene(family, "seen", seed))
    for _ in range(steps):
        env.step(DEFAULT_JOINT_POS.copy())
    real = DepthCamera(env.camera.world, env.camera.cam_id, DepthConfig(height=60, width=106, intrinsics=D435, noise=CLEAN))
    return depth_to_mm(real.render(env.d)), depth_to_mm(env.camera.render(env.d))


@pytest.mark.parametrize("family", ["ceil", "narrow", "bar", "mceilbar"])
def test_reprojected_real_depth_matches_the_simulated_camera(family, g1_assets):
    """A simulated episode rendered at the real camera's resolution and intrinsics, then
    reprojected into the dataset's 64x64 camera: within 1 cm wherever both are valid."""
    real_mm, sim_mm = _views(family, 3, 20)
    out = reproject_depth(real_mm, D435, DepthConfig().camera)
    assert out.shape == sim_mm.shape == (64, 64) and out.dtype == np.uint16
    far_mm = DEPTH_FAR * 1000
    both = (out > 0) & (sim_mm > 0) & (sim_mm < far_mm) & (out < far_mm)
    err = np.abs(out.astype(np.int64) - sim_mm.astype(np.int64))[both]
    assert both.sum() > 0.33 * out.size, both.sum()  # 58 of 90 degrees vertically, less the far clip
    # Within 1 cm but for the odd pixel on a thin bar's outline whose samples happen to line up with
    # the surface behind it (no test on the samples can tell; 4 of ~57,000 over 30 frames, RESULTS).
    assert (err > 10).sum() <= 2 and err.max() <= 40 and np.percentile(err, 99) <= 2, (family, err.max())
    assert err.mean() < 1.0
    # The D435 sees 58 degrees vertically: the 90-degree camera's top and bottom rows lie outside it.
    u, v = D435.project(DepthConfig().camera.rays())
    inside = ((u >= 0) & (u <= D435.width - 1) & (v >= 0) & (v <= D435.height - 1)).reshape(64, 64)
    assert not inside[0].any() and not inside[-1].any() and not (out[~inside]).any()
    assert (out[inside] > 0).mean() > 0.88  # only outlines, creases and the far clip's edge are lost


@pytest.mark.parametrize("family", ["ceil", "bar"])
def test_reprojection_keeps_noisy_depth_and_reads_its_noise(family, g1_assets):
    """A stereo sensor's noise (the simulator's model: sigma 5 mm at 1 m, growing with z squared,
    with dropouts and holes) is estimated from the image itself and does not read as edges."""
    real_mm, _ = _views(family, 5, 20)
    rng = np.random.default_rng(0)
    clean = real_mm.astype(np.float32) / 1000
    gauss = DepthNoise(pixel_dropout=0.0, holes_per_frame=0.0)
    noisy = depth_to_mm(apply_noise(clean, gauss, DEPTH_FAR, rng))
    assert depth_noise_scale(noisy[None])[0] == pytest.approx(gauss.sigma, rel=0.2)
    assert depth_noise_scale(real_mm[None])[0] < 0.1 * gauss.sigma  # millimetre rounding only
    u, v = D435.project(DepthConfig().camera.rays())
    inside = ((u >= 0) & (u <= D435.width - 1) & (v >= 0) & (v <= D435.height - 1)).reshape(64, 64)
    ref = reproject_depth(real_mm, D435, DepthConfig().camera)
    for noise in (gauss, DepthNoise()):
        noisy = depth_to_mm(apply_noise(clean, noise, DEPTH_FAR, rng))
        out = reproject_depth(noisy, D435, DepthConfig().camera)
        kept = (out[inside] > 0).mean()
        lost = noisy == 0
        assert kept > 0.9 if not lost.any() else kept > 0.75, (noise, kept)
        both = (out > 0) & (ref > 0) & (out < DEPTH_FAR * 1000) & (ref < DEPTH_FAR * 1000)
        rel = (out.astype(np.float64) - ref)[both] / ref[both]
        z = ref[both] / 1000
        assert np.median(np.abs(rel / (noise.sigma * z))) < 1.0  # interpolation averages noise down


def test_reprojection_marks_holes_and_edges_invalid():
    src = Pinhole.centred(8, 8, 90.0)
    img = np.full((8, 8), 2000, np.uint16)
    img[:, 4:] = 1000  # a depth edge between columns 3 and 4
    img[6, 1] = 0  # a sensor hole
    dst = Pinhole.centred(15, 15, 90.0)  # every other ray between two source pixels
    out = reproject_depth(img, src, dst)
    u, _ = src.project(dst.rays().reshape(15, 15, 3)[0])
    assert ((u > 3) & (u < 4)).sum() == 1 and (out[:, (u > 3) & (u < 4)] == 0).all()  # straddles the edge
    assert (out[1:10, (u >= 0) & (u <= 3)] == 2000).all()  # a plane: exact (rows 11-13 are by the hole)
    assert (out[1:-1, (u >= 4) & (u <= 7)] == 1000).all()
    assert (out[:, (u < 0) | (u > 7)] == 0).all() and (out[[0, -1]] == 0).all()  # outside the source's pixel centres
    assert (out[11:14, 1:4] == 0).any()  # next to the hole
    # Identity intrinsics give the image back; a batch keeps its leading shape.
    batch = np.stack([img, img])
    assert np.array_equal(reproject_depth(batch, src, src), batch)
