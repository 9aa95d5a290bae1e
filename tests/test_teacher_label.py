"""DAgger labels: the privileged teacher acts from any state, its walking controller shadowing what
was executed (previous action, gait clock), closed loop in the real simulator."""

import math

import numpy as np
import pytest

from dwmp_data.rollout import run_episode
from dwmp_data.sim.env import EnvConfig, G1ObstacleEnv
from dwmp_data.sim.scenes import make_scene
from dwmp_data.spec import CONTROL_HZ, DEFAULT_JOINT_POS, STATE
from dwmp_data.teachers.teacher import PrivilegedTeacher
from dwmp_data.teachers.walking import ACTION_SCALE, CROUCH, GAIT_HZ, WalkingController

FAST = EnvConfig(render_depth=False)  # the teacher reads no depth


def _spy(teacher):
    """Record the walking controller's history as ``act`` sees it (after any shadowing)."""
    seen = []
    w, act = teacher.walker, teacher.walker.act

    def spy(state, command):
        seen.append(dict(raw=w.raw_action.copy(), phase=w.phase.copy(), offset=w.offset.copy(), standing=w.standing))
        return act(state, command)

    w.act = spy
    return seen


def _clock(phase):
    return np.concatenate([np.sin(phase), np.cos(phase)])


@pytest.fixture(scope="module")
def labelled_noisy_episode(g1_assets):
    """A level-2 exploring teacher executes on the env's own clock (as a student would); a second
    teacher labels every step. Returns the observations, executed actions, labels and spy records."""
    scene = make_scene("ceil", "seen", 0)
    env = G1ObstacleEnv(FAST)
    actor, labeler = PrivilegedTeacher(exploration_levels=(2,)), PrivilegedTeacher()
    obs = env.reset(scene, 0)
    actor.reset(scene, 0)
    labeler.reset(scene, 0)
    assert actor.exploration == 2
    seen = _spy(labeler)
    rows = dict(obs=[], action=[], label=[], own_phase=[])
    while True:
        rows["own_phase"].append(labeler.walker.phase.copy())  # the labeler's own clock before this step
        a, lab = actor.act(obs), labeler.label(obs)
        rows["obs"].append(obs)
        rows["action"].append(a)
        rows["label"].append(lab)
        obs, _, terminated, truncated, info = env.step(a, None)
        if terminated or truncated:
            break
    assert info.outcome == "success"
    return scene, rows, seen


def test_label_reproduces_the_executing_teacher_exactly(g1_assets):
    """Teacher at level 0 in the loop with its own clock: a second teacher labelling the same
    observations says the executed action at every step, and labelling never disturbs the actor."""
    scene = make_scene("ceil", "seen", 0)
    env = G1ObstacleEnv(FAST)
    actor, labeler = PrivilegedTeacher(), PrivilegedTeacher()
    obs = env.reset(scene, 0)
    actor.reset(scene, 0)
    labeler.reset(scene, 0)
    executed, labels, standing = [], [], 0
    while True:
        a = actor.act(obs)
        labels.append(labeler.label(obs))  # the same obs the action came from
        executed.append(a)
        standing += actor.walker.standing
        obs, _, terminated, truncated, info = env.step(a, actor.gait_phase)
        if terminated or truncated:
            break
    assert info.outcome == "success" and len(executed) > 100
    assert standing > 0, "the episode must include standing steps (the clock's standing rule is part of the shadow)"
    # float32 state -> previous raw action and clock: agreement to ~1e-6 rad, every step
    np.testing.assert_allclose(np.array(labels), np.array(executed), atol=1e-5, rtol=0)
    # the actor's own run is unchanged by a labeler beside it
    alone = []
    run_episode(G1ObstacleEnv(FAST), PrivilegedTeacher(), scene, 0, on_step=lambda o, a, r, i: alone.append(a))
    np.testing.assert_array_equal(np.array(alone), np.array(executed))


def test_labeler_follows_the_executed_history_not_its_own(labelled_noisy_episode):
    _, rows, seen = labelled_noisy_episode
    assert len(seen) == len(rows["obs"])
    own_clock_differed = 0
    for t, (obs, s) in enumerate(zip(rows["obs"], seen)):
        executed = STATE.get(obs.state, "prev_action")
        np.testing.assert_allclose(DEFAULT_JOINT_POS + s["offset"] + ACTION_SCALE * s["raw"], executed, atol=1e-5)
        np.testing.assert_allclose(_clock(s["phase"]), STATE.get(obs.state, "gait_clock"), atol=1e-6)
        own_clock_differed += not np.allclose(_clock(rows["own_phase"][t]), STATE.get(obs.state, "gait_clock"), atol=1e-5)
    # The executed targets were never the labeler's own: its previous label is not the history it is fed.
    own_prev = np.array([rows["label"][t - 1] for t in range(1, len(rows["label"]))])
    fed_prev = np.array([STATE.get(o.state, "prev_action") for o in rows["obs"][1:]])
    assert (np.abs(own_prev - fed_prev).max(axis=1) > 1e-3).mean() > 0.9
    # Where the labeler stood (clock at pi, pi) the env's clock ran on: the next step shadowed the env's.
    assert own_clock_differed > 0
    diff = np.abs(np.array(rows["label"]) - np.array(rows["action"])).max(axis=1)
    assert (diff > 1e-3).mean() > 0.9 and diff.max() > 0.02


def test_label_depends_only_on_the_observations(labelled_noisy_episode, g1_assets):
    """Two fresh labelers fed the same observations agree with the closed-loop labels bit for bit,
    even when one's walking history is scrambled before every step (only the posture ramp, which
    advances by the labeler's own decisions, carries over from step to step)."""
    scene, rows, _ = labelled_noisy_episode
    a, b = PrivilegedTeacher(), PrivilegedTeacher()
    a.reset(scene, 0)
    b.reset(scene, 0)
    rng = np.random.default_rng(0)
    for t, obs in enumerate(rows["obs"]):
        b.walker.raw_action = rng.normal(0, 5, 29).astype(np.float32)
        b.walker.phase = rng.uniform(-math.pi, math.pi, 2)
        b.walker.standing = bool(rng.integers(2))
        la, lb = a.label(obs), b.label(obs)
        np.testing.assert_array_equal(la, rows["label"][t])
        np.testing.assert_array_equal(lb, la)


def test_shadow_reads_raw_action_clock_and_standing_from_the_state(g1_assets):
    w = WalkingController("fastsac")
    w.offset, w.lean, w.posture = CROUCH.offset.copy(), CROUCH.lean, CROUCH  # settled in a crouch
    raw = np.random.default_rng(1).normal(0, 0.5, 29)
    parts = {b.name: np.zeros(b.size) for b in STATE.blocks}
    parts["prev_action"] = DEFAULT_JOINT_POS + CROUCH.offset + ACTION_SCALE * raw
    parts["gravity_b"] = np.array([0.0, 0.0, -1.0])
    parts["joint_pos"] = DEFAULT_JOINT_POS + CROUCH.offset
    for phase, standing in (([0.3, 0.3 - math.pi], False), ([math.pi, math.pi], True), ([0.0, math.pi], False)):
        parts["gait_clock"] = _clock(np.array(phase))
        w.shadow(STATE.pack(**parts))
        np.testing.assert_allclose(w.raw_action, raw, atol=1e-5)
        np.testing.assert_allclose(_clock(w.phase), _clock(np.array(phase)), atol=1e-6)
        assert w.standing is standing, phase
    # from a standing clock, moving restarts the gait at [0, pi] (docs/g1_facts.md §2.3)
    parts["gait_clock"] = _clock(np.array([math.pi, math.pi]))
    w.shadow(STATE.pack(**parts))
    w.act(STATE.pack(**parts), np.array([0.5, 0.0, 0.0]))
    step = 2 * math.pi * GAIT_HZ / CONTROL_HZ
    np.testing.assert_allclose(w.phase, [step, math.pi + step - 2 * math.pi], atol=1e-9)
