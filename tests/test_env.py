import math

import mujoco
import numpy as np
import pytest

from dwmp_data.sim.depth import DepthConfig, DepthNoise, apply_noise
from dwmp_data.sim.env import EnvConfig, G1ObstacleEnv
from dwmp_data.sim.rewards import RewardConfig, task_reward
from dwmp_data.sim.robot import CAMERA_PITCH, build_model
from dwmp_data.sim.scenes import make_scene
from dwmp_data.spec import DEFAULT_JOINT_POS, PRIVILEGED, STATE, TARGET

CLEAN = DepthConfig(noise=DepthNoise(enabled=False))


@pytest.fixture()
def env(g1_assets):
    return G1ObstacleEnv(EnvConfig(depth=CLEAN), seed=0)


def test_model_timing_actuators_and_no_self_collision(g1_assets):
    m = build_model(make_scene("bar", "seen", 0))
    assert m.opt.timestep == pytest.approx(0.005)
    assert m.nu == 29 and np.all(m.actuator_biastype == mujoco.mjtBias.mjBIAS_AFFINE)
    assert np.all(m.geom_conaffinity[m.geom_bodyid > 0] == 0)  # robot geoms accept nothing: no self-contact
    assert m.actuator_forcerange[1, 1] == 139  # hip roll widened to its effort limit


def test_reset_observation_shapes_and_frames(env):
    obs = env.reset(make_scene("ceil", "seen", 0))
    assert obs.state.shape == (STATE.size,) and obs.target.shape == (TARGET.size,)
    assert obs.privileged.shape == (PRIVILEGED.size,) and obs.depth.shape == (64, 64)
    np.testing.assert_allclose(STATE.get(obs.state, "joint_pos"), DEFAULT_JOINT_POS, atol=1e-6)
    np.testing.assert_allclose(STATE.get(obs.state, "gravity_b"), [0, 0, -1], atol=1e-6)
    tgt = np.asarray(env.scene.target)
    base = env.d.qpos[:3]
    np.testing.assert_allclose(TARGET.get(obs.target, "target_h")[:2], (tgt - base)[:2], atol=1e-5)  # yaw = 0


def test_depth_matches_the_floor_plane_and_never_sees_the_robot(env):
    """With no obstacle in view every pixel is the analytic floor depth: no robot pixel anywhere."""
    scene = make_scene("ceil", "seen", 0)
    env.reset(scene)
    env.camera.world.geom_group[1:] = 5  # hide the ceiling from the camera (geom 0 is the floor)
    depth = env.camera.render(env.d)
    cam_h = env.d.cam_xpos[env.idx.camera][2]
    xmat = env.d.cam_xmat[env.idx.camera].reshape(3, 3)
    rays = env.camera.pixel_rays() @ xmat.T  # z-component of the camera ray is 1 along -z_cam
    with np.errstate(divide="ignore"):
        t = np.where(rays[:, 2] < 0, cam_h / -rays[:, 2], np.inf)
    expected = np.minimum(t, 3.0).reshape(64, 64)
    np.testing.assert_allclose(depth, expected, atol=1e-4)
    # The optical axis points 47.6 deg down: the centre of the image sees the floor at h / sin(pitch).
    centre = depth[31:33, 31:33].mean()
    assert centre == pytest.approx(cam_h / math.sin(CAMERA_PITCH), rel=0.03)


def test_depth_sees_obstacles_and_is_held_at_10hz(env):
    obs = env.reset(make_scene("narrow", "seen", 0))
    frames = [obs.depth]
    for _ in range(5):
        obs, *_ = env.step(DEFAULT_JOINT_POS.copy())
        frames.append(obs.depth)
    assert all(f is frames[0] for f in frames[1:5]) and frames[5] is not frames[0]
    assert frames[0].min() < 3.0 and frames[0].max() <= 3.0


def test_depth_noise_model():
    rng = np.random.default_rng(0)
    clean = np.full((64, 64), 2.0, np.float32)
    assert apply_noise(clean, DepthNoise(enabled=False), 3.0, rng) is clean
    noisy = apply_noise(clean, DepthNoise(), 3.0, rng)
    valid = noisy > 0
    assert 0.9 < valid.mean() < 1.0  # holes read 0
    assert abs(float((noisy[valid] - 2.0).std()) - 0.005 * 4) < 0.005  # sigma grows with z^2


def test_depth_latency_shows_the_previous_frame(g1_assets):
    lag = DepthConfig(noise=DepthNoise(sigma=0, pixel_dropout=0, holes_per_frame=0, latency_frames=1))
    env_lag, env_now = G1ObstacleEnv(EnvConfig(depth=lag)), G1ObstacleEnv(EnvConfig(depth=CLEAN))
    scene = make_scene("bar", "seen", 1)
    o_lag, o_now = env_lag.reset(scene), env_now.reset(scene)
    now = [o_now.depth]
    lagged = [o_lag.depth]
    for _ in range(10):
        o_now, *_ = env_now.step(DEFAULT_JOINT_POS.copy())
        o_lag, *_ = env_lag.step(DEFAULT_JOINT_POS.copy())
        now.append(o_now.depth)
        lagged.append(o_lag.depth)
    np.testing.assert_array_equal(lagged[10], now[5])


def test_fall_terminates(env):
    env.reset(make_scene("bar", "seen", 0))
    for _ in range(400):
        _, _, term, trunc, info = env.step(np.zeros(29))  # limp: falls
        if term or trunc:
            break
    assert info.outcome == "fall" and info.fell


def test_timeout_truncates(g1_assets):
    env = G1ObstacleEnv(EnvConfig(max_time_s=0.2, render_depth=False))
    env.reset(make_scene("bar", "seen", 0))
    for _i in range(10):
        _, _, term, trunc, info = env.step(DEFAULT_JOINT_POS.copy())
    assert trunc and not term and info.outcome == "timeout" and env.step_count == 10


def test_bad_actions_are_rejected(env):
    env.reset(make_scene("bar", "seen", 0))
    with pytest.raises(AssertionError):
        env.step(np.zeros(12))
    bad = DEFAULT_JOINT_POS.copy()
    bad[3] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        env.step(bad)


def test_reward_terms():
    cfg = RewardConfig()
    assert task_reward(cfg, 2.0, 1.9, False, False) == pytest.approx(cfg.w_progress * 0.1 + cfg.w_alive)
    assert task_reward(cfg, 1.0, 1.0, True, False) == pytest.approx(cfg.w_alive - cfg.w_contact)
    assert task_reward(cfg, 1.0, 1.0, False, True) == pytest.approx(cfg.w_alive + cfg.w_success)


def test_physics_is_identical_without_the_visual_meshes(g1_assets):
    """The simulation drops the link meshes for speed; contacts, masses and motion must not change."""
    scene = make_scene("bar", "seen", 4)
    models = [build_model(scene, visual_meshes=v) for v in (True, False)]
    full, lean = models
    assert lean.nmesh == 0 and full.nmesh > 0 and lean.nbody == full.nbody
    np.testing.assert_array_equal(full.body_mass, lean.body_mass)
    np.testing.assert_array_equal(full.body_inertia, lean.body_inertia)
    rng = np.random.default_rng(0)
    ctrl = DEFAULT_JOINT_POS + 0.3 * rng.standard_normal((300, len(DEFAULT_JOINT_POS)))
    traj = []
    for m in models:
        d = mujoco.MjData(m)
        d.qpos[2] = 0.8
        d.qpos[3] = 1.0
        out = []
        for u in ctrl:  # flail for 1.5 s: the robot falls and hits the floor
            d.ctrl[:] = u
            mujoco.mj_step(m, d)
            out.append(d.qpos.copy())
        assert d.ncon > 0
        traj.append(np.array(out))
    np.testing.assert_array_equal(traj[0], traj[1])
