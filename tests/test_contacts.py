"""Contact reporting: which robot body touched which obstacle, and when, in real MuJoCo episodes.

The robot stands on the walking policy (command zero) beside a slit wall and swings its left arm
out and back at 1 Hz, so the contacts are deterministic, intermittent, and made by a known side.
"""

import dataclasses
import math

import numpy as np
import pytest

from dwmp_data.rollout import EpisodeResult, contact_summary, run_episode, summarise
from dwmp_data.sim.contacts import ContactEvent, contact_breakdown, events_from_json, events_to_json
from dwmp_data.sim.env import EnvConfig, G1ObstacleEnv
from dwmp_data.sim.scenes import Component, SceneRecord, make_scene
from dwmp_data.spec import JOINT_NAMES
from dwmp_data.teachers.walking import WalkingController

FAST = EnvConfig(render_depth=False, max_time_s=3.0)  # 150 steps: three arm swings


class ArmWave:
    """Stands still and swings the left shoulder roll from 0.2 to 1.2 rad and back, once a second."""

    policy_id = "test/arm-wave"

    def __init__(self):
        self.walk = WalkingController()
        self.k = 0

    def reset(self, scene, seed):
        self.walk.reset()
        self.k = 0

    def act(self, obs):
        a = self.walk.act(obs.state, np.zeros(3))
        a[JOINT_NAMES.index("left_shoulder_roll_joint")] = 0.2 + 0.5 * (1 - math.cos(2 * math.pi * self.k / 50))
        self.k += 1
        return a

    @property
    def gait_phase(self):
        return self.walk.phase


def slit(width: float) -> SceneRecord:
    """A slit wall centred on the standing robot: walls beyond +-width/2, the left one at +y."""
    wall = Component("narrow", (0.0, 0.0), 0.0, {"slit": width, "slit_offset": 0.0, "thickness": 0.1})
    return SceneRecord("narrow", "seen", 0, 0.0, (wall,), (3.0, 0.0, 0.0))


@pytest.fixture(scope="module")
def policy(g1_assets):
    return ArmWave()


def _run(policy, scene, cfg=FAST):
    env = G1ObstacleEnv(cfg)
    flags = []
    res = run_episode(env, policy, scene, 0, on_step=lambda obs, a, r, info: flags.append(info.contact))
    return env, res, flags


def test_an_arm_hitting_a_wall_is_recorded_by_body_obstacle_and_steps(policy):
    env, res, flags = _run(policy, slit(0.7))
    touched = [t for t, f in enumerate(flags) if f]
    assert res.outcome == "timeout" and res.contact_steps == len(touched) > 0
    ev = res.contacts
    assert ev == env.contact_events() and ev, "the episode's events reach its result"
    assert {e.obstacle for e in ev} == {"narrow0:wall_left"}  # the left arm, the left wall
    assert all(e.body.startswith("left_") and e.body.endswith("_link") for e in ev)
    assert min(e.first_step for e in ev) == touched[0] and max(e.last_step for e in ev) == touched[-1]
    for e in ev:
        assert e.first_step in touched and e.last_step in touched
        assert 1 <= e.steps <= sum(flags[e.first_step : e.last_step + 1])  # a pair's steps are contact steps
    assert max(e.steps for e in ev) <= res.contact_steps <= sum(e.steps for e in ev)
    # the arm swings out and back: contact comes and goes, so the count is not the span
    longest = max(ev, key=lambda e: e.steps)
    assert longest.steps < longest.last_step - longest.first_step + 1
    assert events_from_json(events_to_json(ev)) == ev


def test_a_wide_slit_records_no_contact(policy):
    env, res, flags = _run(policy, slit(1.4))
    assert not any(flags) and res.contact_steps == 0 and res.contacts == () == env.contact_events()
    assert res.clean_success is False  # no contact, but no success either: it stood still


def test_contact_terminates_ends_at_the_first_touch_with_one_event_step(policy):
    _, free, _ = _run(policy, slit(0.7))
    _, res, flags = _run(policy, slit(0.7), dataclasses.replace(FAST, contact_terminates=True))
    first = min(e.first_step for e in free.contacts)
    assert res.outcome == "contact" and res.steps == first + 1 and flags[-1] and not any(flags[:-1])
    assert res.contacts and all(e.first_step == e.last_step == first and e.steps == 1 for e in res.contacts)


def test_events_are_reset_with_the_episode(policy):
    env, _, _ = _run(policy, slit(0.7))
    assert env.contact_events()
    env.reset(slit(1.4))
    assert env.contact_events() == ()


def test_obstacle_names_follow_components_and_walls():
    s = make_scene("mceilbar", "unseen", 3)
    names = s.obstacle_names()
    assert len(names) == len(s.primitives)
    assert sorted(names) == ["bar0", "ceil0", "narrow0:wall_left", "narrow0:wall_right"]
    wall = next(c for c in s.components if c.kind == "narrow")
    left = s.primitives[names.index("narrow0:wall_left")]
    # the left wall lies on the +tangent side of the slit (left, looking along the normal)
    assert np.dot(np.asarray(left["pos"][:2]) - wall.gate, wall.tangent) > 0


def test_breakdown_counts_episodes_per_body_and_obstacle_type():
    foot = ContactEvent("left_ankle_roll_link", "bar0", 10, 14, 3)
    shoulder = ContactEvent("right_shoulder_yaw_link", "narrow0:wall_right", 40, 40, 1)
    rows = contact_breakdown([(foot, dataclasses.replace(foot, first_step=20, last_step=21, steps=2)), (foot, shoulder), ()])
    assert rows == [
        {"obstacle": "bar", "body": "left_ankle_roll_link", "episodes": 2, "steps": 8},
        {"obstacle": "narrow:wall_right", "body": "right_shoulder_yaw_link", "episodes": 1, "steps": 1},
    ]
    base = EpisodeResult("bar", "seen", 0, "success", 100, 0, 1.0, None)
    touched = dataclasses.replace(base, contact_steps=3, contacts=(foot,))
    results = [base, touched, dataclasses.replace(base, family="ceil")]
    assert summarise(results)["bar"]["clean_success"] == 0.5 and summarise(results)["bar"]["success"] == 1.0
    assert contact_summary(results) == {"bar": [{"obstacle": "bar", "body": foot.body, "episodes": 1, "steps": 3}], "ceil": []}
