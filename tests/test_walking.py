"""Parity with the walking policy's training-time observation math, and closed-loop walking."""

import math

import numpy as np
import pytest

from dwmp_data.sim.env import EnvConfig, G1ObstacleEnv
from dwmp_data.sim.scenes import make_scene
from dwmp_data.spec import DEFAULT_JOINT_POS, STATE
from dwmp_data.teachers.walking import CROUCH, UPRIGHT, WalkingController, rot_y


@pytest.fixture(scope="module")
def walker(g1_assets):
    return WalkingController("fastsac")


def _fixed_state(rng):
    parts = {b.name: rng.normal(size=b.size) for b in STATE.blocks}
    parts["gravity_b"] = np.array([0.05, -0.02, -0.998])
    return STATE.pack(**parts), parts


def test_observation_matches_the_documented_layout(walker):
    """Re-derive the 100-float input from the table in docs/g1_facts.md §2.2, index by index."""
    rng = np.random.default_rng(0)
    state, p = _fixed_state(rng)
    walker.reset()
    walker.raw_action = rng.normal(size=29).astype(np.float32) * 50
    walker.raw_action[0] = 150.0  # beyond the +-100 clip
    walker.phase = np.array([0.3, -2.0])
    cmd = np.array([0.4, -0.2, 0.3])
    obs = walker.observation(state, cmd)
    f32 = lambda x: np.asarray(x, np.float32)
    expected = np.zeros(100, np.float32)
    expected[0:29] = np.clip(walker.raw_action, -100, 100)
    expected[29:32] = f32(p["ang_vel_b"]) * 0.25
    expected[32] = cmd[2]
    expected[33:35] = cmd[0:2]
    expected[35:37] = np.cos([0.3, -2.0])
    expected[37:66] = f32(p["joint_pos"]) - DEFAULT_JOINT_POS
    expected[66:95] = f32(p["joint_vel"]) * 0.05
    expected[95:98] = f32(p["gravity_b"])
    expected[98:100] = np.sin([0.3, -2.0])
    np.testing.assert_allclose(obs, expected, rtol=1e-6, atol=1e-6)
    assert obs[0] == 100.0


def test_posture_shifts_observation_and_targets_consistently(walker):
    rng = np.random.default_rng(1)
    state, p = _fixed_state(rng)
    walker.reset()
    walker.offset, walker.lean, walker.posture = CROUCH.offset.copy(), CROUCH.lean, CROUCH
    obs = walker.observation(state, np.zeros(3))
    np.testing.assert_allclose(obs[37:66], np.float32(p["joint_pos"]) - (DEFAULT_JOINT_POS + CROUCH.offset), atol=1e-6)
    np.testing.assert_allclose(obs[95:98], rot_y(CROUCH.lean) @ np.float32(p["gravity_b"]), atol=1e-6)
    # A pelvis pitched forward by exactly the hidden lean reads as upright.
    tilted = rot_y(CROUCH.lean).T @ np.array([0, 0, -1.0])
    parts = dict(p, gravity_b=tilted)
    np.testing.assert_allclose(walker.observation(STATE.pack(**parts), np.zeros(3))[95:98], [0, 0, -1], atol=1e-6)
    targets = walker.act(state, np.zeros(3))
    np.testing.assert_allclose(targets, DEFAULT_JOINT_POS + CROUCH.offset + 0.25 * walker.raw_action, atol=1e-6)


def test_action_is_default_plus_quarter_of_the_onnx_output(walker):
    state, _ = _fixed_state(np.random.default_rng(2))
    walker.reset()
    cmd = np.array([0.5, 0.0, 0.0])
    targets = walker.act(state, cmd)
    obs = walker.observation(state, cmd)  # the clock has advanced exactly as act() saw it
    obs[0:29] = 0.0  # act() fed the previous action, which was zero after reset
    raw = walker.session.run(None, {walker._input: obs[None]})[0][0]
    np.testing.assert_allclose(targets, DEFAULT_JOINT_POS + 0.25 * raw, atol=1e-6)


def test_gait_clock_rules(walker):
    walker.reset()
    state, _ = _fixed_state(np.random.default_rng(3))
    walker.act(state, np.zeros(3))
    np.testing.assert_allclose(walker.phase, [math.pi, math.pi])  # standing: both at pi
    walker.act(state, np.array([0.5, 0, 0]))  # standing -> moving resets to [0, pi], then advances
    step = 2 * math.pi * 0.02
    np.testing.assert_allclose(walker.phase, [step, math.pi + step - 2 * math.pi], atol=1e-12)
    for _ in range(100):
        walker.act(state, np.array([0.5, 0, 0]))
    assert np.all(walker.phase >= -math.pi) and np.all(walker.phase < math.pi)


def test_posture_ramps_linearly_over_ramp_time(walker):
    walker.reset()
    walker.set_posture(CROUCH)
    state, _ = _fixed_state(np.random.default_rng(4))
    walker.act(state, np.zeros(3))
    np.testing.assert_allclose(walker.offset, CROUCH.offset / 100, atol=1e-12)  # 2 s at 50 Hz
    for _ in range(99):
        walker.act(state, np.zeros(3))
    assert walker.posture_settled
    walker.set_posture(UPRIGHT)
    walker.act(state, np.zeros(3))
    assert not walker.posture_settled


def test_closed_loop_walks_three_metres_in_ten_seconds(g1_assets):
    env = G1ObstacleEnv(EnvConfig(render_depth=False, max_time_s=20))
    obs = env.reset(make_scene("ceil", "seen", 0))
    env.m.geom_conaffinity[env.idx.obstacle_geoms] = 0  # walk straight through: this tests gait only
    env._target_w[:] = (100.0, 0.0, 0.0)
    walker = WalkingController("fastsac")
    for _ in range(500):
        obs, _, term, _, info = env.step(walker.act(obs.state, (0.5, 0.0, 0.0)), walker.phase)
        assert not term, info.outcome
    assert env.d.qpos[0] >= 3.0
    assert env.d.qpos[2] > 0.6 and abs(env.d.qpos[1]) < 0.5
