"""The teacher's search over its bar residual's actions (issue 12): the planning world, the
controller copies it relies on, and the closed loop."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from cli.policies import teacher_config_of
from dwmp_data.errors import UsageError
from dwmp_data.rollout import run_episode
from dwmp_data.sim.env import EnvConfig, G1ObstacleEnv
from dwmp_data.sim.scenes import make_scene
from dwmp_data.spec import PRIVILEGED, STATE
from dwmp_data.teachers.bar_residual import ACTION
from dwmp_data.teachers.bar_search import CONTACT_COST, FALL_COST
from dwmp_data.teachers.teacher import PrivilegedTeacher, TeacherConfig

NO_DEPTH = EnvConfig(render_depth=False)


def test_a_world_restored_from_an_observation_steps_like_the_original(g1_assets):
    scene = make_scene("bar", "seen", 4)
    env, twin = G1ObstacleEnv(NO_DEPTH), G1ObstacleEnv(NO_DEPTH)
    teacher = PrivilegedTeacher()
    obs = env.reset(scene, 4)
    teacher.reset(scene, 4)
    twin.reset(scene, 4)
    for _ in range(60):  # walking, mid-stride
        obs, *_ = env.step(teacher.act(obs), teacher.gait_phase)
    exact = G1ObstacleEnv(NO_DEPTH)
    exact.reset(scene, 4)
    twin_obs, exact_obs = twin.restore(dataclasses.replace(obs, sim=None)), exact.restore(obs)
    back = twin_obs
    np.testing.assert_allclose(back.state, obs.state, atol=1e-6)
    np.testing.assert_allclose(back.privileged, obs.privileged, atol=1e-6)
    assert back.t == obs.t
    for _ in range(10):  # the same targets from the restored state: the same motion, within float32
        q = teacher.act(obs)
        obs, _, _, _, info = env.step(q, teacher.gait_phase)
        back, *_ = twin.step(q, teacher.gait_phase)
        exact_obs, _, _, _, exact_info = exact.step(q, teacher.gait_phase)
        # restored from the observation's exact simulator state: bit for bit
        np.testing.assert_array_equal(exact_obs.state, obs.state)
        np.testing.assert_array_equal(exact_obs.privileged, obs.privileged)
        np.testing.assert_array_equal(exact_obs.sim.physics, obs.sim.physics)
        assert exact_info == info
    assert not np.array_equal(back.state, obs.state)  # from the float32 observation alone: close only
    pos = PRIVILEGED.get(obs.privileged, "base_pos_w")
    assert np.abs(PRIVILEGED.get(back.privileged, "base_pos_w") - pos).max() < 1e-3
    assert np.abs(STATE.get(back.state, "joint_pos") - STATE.get(obs.state, "joint_pos")).max() < 1e-2
    with pytest.raises(AssertionError, match="scene"):
        twin.reset(make_scene("ceil", "seen", 0))
        twin.restore(obs)


def test_a_teacher_given_anothers_controller_state_acts_like_it(g1_assets):
    scene = make_scene("mceilbar", "seen", 1)  # a ceiling first: a posture ramping in
    env = G1ObstacleEnv(NO_DEPTH)
    cfg = teacher_config_of("teacher+bar_wip")
    a, b = PrivilegedTeacher(cfg), PrivilegedTeacher(cfg)
    obs = env.reset(scene, 1)
    a.reset(scene, 1)
    b.reset(scene, 1)
    for _ in range(120):
        obs, *_ = env.step(a.act(obs), a.gait_phase)
    b.load_controller_state(a.controller_state())
    for _ in range(30):
        qa, qb = a.act(obs), b.act(obs)
        np.testing.assert_array_equal(qa, qb)
        obs, *_ = env.step(qa, a.gait_phase)


def test_the_search_crosses_cleanly_where_the_residual_alone_touches(g1_assets):
    """Bar seen scene 4: the residual alone touches the bar; the search finds a clean crossing.
    Away from bars the searching teacher is the residual teacher, step for step."""
    env = G1ObstacleEnv(NO_DEPTH)
    alone = PrivilegedTeacher(teacher_config_of("teacher+bar_wip"))
    searching = PrivilegedTeacher(teacher_config_of("teacher+bar_wip+search"))
    assert searching.policy_id == "teacher/fastsac+bar_wip+search"
    scene = make_scene("bar", "seen", 4)
    before = run_episode(env, alone, scene, 4)
    after = run_episode(env, searching, scene, 4)
    assert before.outcome == "success" and before.contact_steps > 0
    assert after.outcome == "success" and after.contact_steps == 0
    # restored from the world's exact state, the clean future found is what happened: carried out to
    # its end with no second search; searching every `replan` steps crosses cleanly too
    s = searching.search
    assert s.searches == 1 and s.futures > 1 and s.followed > 2 * s.cfg.replan, (s.searches, s.futures, s.followed)
    cfg = teacher_config_of("teacher+bar_wip+search")
    replanning = PrivilegedTeacher(dataclasses.replace(cfg, bar_search=dataclasses.replace(cfg.bar_search, follow=False)))
    again = run_episode(env, replanning, scene, 4)
    assert again.outcome == "success" and again.contact_steps == 0
    assert replanning.search.searches > 2 and replanning.search.followed == 0

    ceil = make_scene("ceil", "seen", 0)
    steps = {}
    for name, t in (("alone", alone), ("searching", searching)):
        steps[name] = []
        run_episode(env, t, ceil, 0, on_step=lambda o, a, r, i, into=steps[name]: into.append(a))
    np.testing.assert_array_equal(steps["alone"], steps["searching"])


def _at_first_search(**search):
    """A searching teacher (search settings overridden) in bar seen scene 4, right after its first search."""
    scene = make_scene("bar", "seen", 4)
    env = G1ObstacleEnv(NO_DEPTH)
    cfg = teacher_config_of("teacher+bar_wip+search")
    teacher = PrivilegedTeacher(dataclasses.replace(cfg, bar_search=dataclasses.replace(cfg.bar_search, **search)))
    obs = env.reset(scene, 4)
    teacher.reset(scene, 4)
    while teacher.search.searches == 0:
        obs, *_ = env.step(teacher.act(obs), teacher.gait_phase)
    return teacher, obs


def test_a_future_that_stops_short_of_the_bar_is_not_a_clean_crossing(g1_assets):
    """Touching nothing is not enough: a future has to get past the bar's hand-back to end the
    search early, else a robot that stalls before the bar would count as the clean way across."""
    teacher, obs = _at_first_search(horizon=5, candidates=3)
    assert teacher.search.futures == 3  # no 5-step future crosses: every candidate was tried
    score, clean, _, _ = teacher.search._simulate(obs, teacher.controller_state(), np.zeros((5, ACTION.size)), teacher.search.bar)
    assert not clean and score > -CONTACT_COST  # no contact, no fall, and not across


def test_the_search_tries_the_rest_of_its_plan_first(g1_assets, monkeypatch):
    """MPC's warm start: the plan being carried out (clean a moment ago) before the residual's mean."""
    teacher, obs = _at_first_search(candidates=3)
    search, tried = teacher.search, []
    simulate = search._simulate
    monkeypatch.setattr(
        search, "_simulate", lambda o, st, noise, bar, beat: (tried.append(noise.copy()), simulate(o, st, noise, bar, beat))[1]
    )
    rest = np.random.default_rng(0).normal(0.0, 0.25, (search.cfg.horizon - 10, ACTION.size))  # a plan 10 steps in
    search._search(obs, teacher, search.bar, rest)
    np.testing.assert_array_equal(tried[0][: len(rest)], rest)
    assert not tried[0][len(rest) :].any() and (len(tried) == 1 or not tried[1].any())


def test_held_noise_is_one_offset_per_block():
    """``hold``: each noise sample lasts that many steps (1: white; the horizon: one offset a future)."""
    from dwmp_data.teachers.bar_search import BarSearch, BarSearchConfig

    search = BarSearch.__new__(BarSearch)  # only the noise: no planning world needed
    for hold, blocks in ((1, 300), (20, 15), (300, 1), (7, 43)):
        search.cfg, search.rng = BarSearchConfig(hold=hold, horizon=300), np.random.default_rng(0)
        noise = search._noise()
        assert noise.shape == (300, ACTION.size)
        assert len(np.unique(noise[:, 0])) == blocks and (noise[:hold] == noise[0]).all()
    search.cfg, search.rng = BarSearchConfig(), np.random.default_rng(0)  # white: the draw it always was
    np.testing.assert_array_equal(search._noise(), np.random.default_rng(0).normal(0.0, 0.25, (search.cfg.horizon, ACTION.size)))


def test_the_searching_teacher_labels_a_students_states(g1_assets):
    """DAgger: the label of a state someone else reached, from the search too, with no effect on
    the world that is being labelled."""
    scene = make_scene("bar", "seen", 4)
    env = G1ObstacleEnv(NO_DEPTH)
    actor, labeller = (
        PrivilegedTeacher(teacher_config_of("teacher+bar_wip")),
        PrivilegedTeacher(teacher_config_of("teacher+bar_wip+search")),
    )
    obs = env.reset(scene, 4)
    actor.reset(scene, 4)
    labeller.reset(scene, 4)
    for _ in range(80):
        label = labeller.label(obs)
        assert label.shape == (29,) and np.isfinite(label).all()
        obs, *_ = env.step(actor.act(obs), actor.gait_phase)
    assert labeller.search.searches > 0


def test_search_specs():
    cfg = teacher_config_of("teacher+bar_wip+search")
    assert cfg.bar_residual == "bar_wip" and cfg.bar_search is not None
    assert teacher_config_of("teacher+bar_wip").bar_search is None
    with pytest.raises(UsageError, match="name one"):
        teacher_config_of("teacher+search")  # no residual to search around
    with pytest.raises(UsageError, match="one bar residual"):
        teacher_config_of("teacher+bar_wip+bar_wip+search")
    with pytest.raises(UsageError, match="name one"):
        TeacherConfig(bar_search=teacher_config_of("teacher+bar_wip+search").bar_search)


def test_a_touching_future_is_cut_at_its_contact_with_a_bound_on_its_score(g1_assets):
    """Branch and bound: once a future has touched it is no clean crossing, and its score can be no
    higher than a bound, given where it is cut; gone on with, it is the future it was."""
    teacher, obs = _at_first_search()
    search, state = teacher.search, teacher.controller_state()
    search.rng = np.random.default_rng(0)
    for _ in range(10):  # the 4th of these futures touches the bar (and does not fall first)
        noise = search._noise()
        full, clean, (states, _), future = search._simulate(obs, state, noise, search.bar)
        if -FALL_COST < full < -CONTACT_COST / 2:
            break
    assert not clean and future is None and -FALL_COST < full < -CONTACT_COST / 2
    cuts = search.cut
    bound, clean, (cut_states, _), future = search._simulate(obs, state, noise, search.bar, cut=True)
    assert future is not None and not clean and bound >= full and len(cut_states) < len(states) and search.cut == cuts + 1
    # gone on with from where it was cut, it ends as it would have without the cut
    assert search._finish(future, search.bar) == full
    np.testing.assert_array_equal(np.array(future.states), np.array(states))


@pytest.mark.parametrize("sigma,seed,clean", [(0.25, 2, True), (0.6, 3, False)])
def test_cutting_touching_futures_leaves_the_choice_as_it_was(g1_assets, sigma, seed, clean):
    """With or without the cut the search chooses the same future (a clean one, or with none clean
    the best scored), the cut simulating fewer steps where a clean one came after touching ones
    and no more where none is clean (cut ones are gone on with, not simulated again)."""
    teacher, obs = _at_first_search(horizon=300)
    search, picks = teacher.search, {}
    for cut in (False, True):
        # horizon 300: the seeds were chosen for its draws (one clean future after touching ones / none clean)
        search.cfg = dataclasses.replace(search.cfg, cut=cut, candidates=5, sigma=sigma, horizon=300)
        search.rng, before, cuts = np.random.default_rng(seed), search.simulated, search.cut
        noise, track = search._search(obs, teacher, search.bar)
        picks[cut] = noise, track is not None, search.simulated - before, search.cut - cuts
    np.testing.assert_array_equal(picks[False][0], picks[True][0])
    assert picks[False][1] == picks[True][1] == clean
    assert picks[True][3] >= 2 and (picks[True][2] < picks[False][2] if clean else picks[True][2] == picks[False][2]), picks
