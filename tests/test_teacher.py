"""The privileged teacher crosses each obstacle family in its posture mode; upright fails a ceiling."""

import dataclasses

import numpy as np
import pytest

from dwmp_data.rollout import run_episode, summarise
from dwmp_data.sim.env import EnvConfig, G1ObstacleEnv, yaw_of
from dwmp_data.sim.scenes import make_scene
from dwmp_data.spec import PRIVILEGED
from dwmp_data.teachers import planner
from dwmp_data.teachers.exploration import LEVELS, Explorer, parse_levels
from dwmp_data.teachers.teacher import TRACK_VX, TRACK_VY, PrivilegedTeacher, TeacherConfig
from dwmp_data.teachers.walking import CROUCH

FAST = EnvConfig(render_depth=False)


@pytest.fixture(scope="module")
def teacher(g1_assets):
    return PrivilegedTeacher()


def _run(teacher, family, seed=0, cfg=FAST, split="seen"):
    modes = []
    env = G1ObstacleEnv(cfg)
    res = run_episode(env, teacher, make_scene(family, split, seed), seed, on_step=lambda *a: modes.append(teacher.mode))
    return res, set(modes)


@pytest.mark.parametrize("family,mode,clean", [("ceil", "crouch", True), ("narrow", "sideways", True), ("bar", "bar", False)])
def test_teacher_crosses_each_family_in_its_mode(teacher, family, mode, clean):
    res, modes = _run(teacher, family)
    assert res.outcome == "success", res
    assert mode in modes
    if clean:
        assert res.contact_steps == 0


def test_teacher_crosses_a_multi_obstacle_unseen_layout(teacher):
    res, modes = _run(teacher, "mbar", seed=1, split="unseen")
    assert res.outcome == "success" and {"bar", "upright"} <= modes


def test_upright_robot_jams_under_the_ceiling(g1_assets, monkeypatch):
    """The posture is what makes the ceiling passable: forced upright, the head hits it."""
    monkeypatch.setattr(planner, "crossing_mode", lambda c, cfg: "upright")
    cfg = dataclasses.replace(FAST, contact_terminates=True, max_time_s=15)
    res, modes = _run(PrivilegedTeacher(), "ceil", cfg=cfg)
    assert modes == {"upright"}
    assert res.outcome in ("contact", "fall", "timeout")


def test_exploration_levels_are_drawn_per_episode_and_reproducible(g1_assets):
    t = PrivilegedTeacher(TeacherConfig(), exploration_levels=parse_levels("all"))
    drawn = []
    for seed in range(12):
        t.reset(make_scene("bar", "seen", seed), seed)
        drawn.append(t.exploration)
    assert len(set(drawn)) > 1
    t.reset(make_scene("bar", "seen", 3), 3)
    assert t.exploration == drawn[3]
    e1, e2 = Explorer(LEVELS[3], 5), Explorer(LEVELS[3], 5)
    cmds = [e1.command(np.zeros(3)) for _ in range(200)]
    np.testing.assert_array_equal(cmds, [e2.command(np.zeros(3)) for _ in range(200)])
    assert np.std(cmds) > 0.1
    with pytest.raises(ValueError, match="exploration levels"):
        parse_levels("7")


def test_summary_rates(teacher):
    res, _ = _run(teacher, "ceil", seed=1)
    s = summarise([res, dataclasses.replace(res, outcome="fall", contact_steps=3)])["ceil"]
    assert s["episodes"] == 2 and s["success"] == 0.5 and s["fall"] == 0.5 and s["contact"] == 0.5


def _world_command(teacher, obs, pos) -> np.ndarray:
    """The teacher's planar velocity command at ``pos`` (world frame, m/s)."""
    priv = obs.privileged.copy()
    priv[PRIVILEGED.slices["base_pos_w"]][:2] = pos
    cmd = teacher.command(dataclasses.replace(obs, privileged=priv))
    yaw = yaw_of(PRIVILEGED.get(priv, "base_quat_w").astype(float))
    rot = np.array([[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]])
    return rot @ (cmd[:2] * [TRACK_VX, TRACK_VY])


@pytest.mark.parametrize("family, lateral, centres", [("narrow", 0.25, True), ("narrow", 0.05, False), ("ceil", 0.25, False)])
def test_waiting_for_its_posture_the_teacher_centres_on_a_slit_only(g1_assets, family, lateral, centres):
    """Just before an obstacle whose posture has not ramped in, the teacher holds its ground; well
    off a slit's gate line it still slides onto it (a robot drifted sideways under a ceiling would
    otherwise wait beside the wall and touch it); before a ceiling it stands."""
    cfg = planner.PlannerConfig()
    wanted = planner.SLIT_MODES if family == "narrow" else ("crouch", "deep_crouch")
    scene = next(s for k in range(50) if planner.crossing_mode((s := make_scene(family, "seen", k)).components[0], cfg) in wanted)
    c = scene.components[0]
    obs = G1ObstacleEnv(EnvConfig(render_depth=False)).reset(scene, 0)
    teacher = PrivilegedTeacher()
    teacher.reset(scene, 0)
    pos = np.asarray(c.gate[:2]) - (c.half_depth + 0.3) * c.normal + lateral * c.tangent
    v_w = _world_command(teacher, obs, pos)
    assert 0 < teacher.field(pos).dist_to_face < 0.45 and not teacher.walker.posture_settled
    if centres:
        assert abs(v_w @ c.normal) < 1e-9 and v_w @ c.tangent < -0.01  # sideways, back to the line
    else:
        np.testing.assert_array_equal(v_w, 0.0)


@pytest.mark.parametrize(
    "centre_before, lateral, slides", [(1.0, 0.3, True), (1.0, 0.05, False), (0.5, 0.3, False), (0.0, 0.3, False)]
)
def test_far_off_a_slits_line_before_its_wall_the_teacher_slides_onto_it(g1_assets, centre_before, lateral, slides):
    """Inside ``centre_before`` of a slit's face (beyond the posture wait), a robot more than
    ``centre_tolerance`` off the gate line stops advancing and slides onto it; near the line, or with
    the rule off, it walks on."""
    cfg = planner.PlannerConfig(centre_before=centre_before)
    scene = make_scene("mbar", "seen", 0)  # bar, then the 0.9 m slit (tucked arms)
    c = scene.components[1]
    assert c.kind == "narrow" and planner.crossing_mode(c, cfg) in planner.SLIT_MODES
    obs = G1ObstacleEnv(FAST).reset(scene, 0)
    teacher = PrivilegedTeacher(TeacherConfig(planner=cfg))
    teacher.reset(scene, 0)
    pos = np.asarray(c.gate[:2]) - (c.half_depth + 0.6) * c.normal + lateral * c.tangent
    g = teacher.field(pos)
    assert g.gate == 1 and abs(g.dist_to_face - 0.6) < 1e-9  # beyond the posture wait (0.45 m)
    v_w = _world_command(teacher, obs, pos)
    if slides:
        assert abs(v_w @ c.normal) < 1e-9 and v_w @ c.tangent < -0.01  # along the wall, back to the line
    else:
        assert v_w @ c.normal > 0.1  # on towards the slit


def _starts_before_the_lead(scene, cfg) -> bool:
    c = scene.components[0]
    face = float(np.asarray(c.gate[:2]) @ c.normal) - c.half_depth  # the robot starts at the origin
    return planner.crossing_mode(c, cfg) == "crouch" and face > cfg.crouch_lead + 0.15


def _crouch_approach(teacher, scene):
    """Per control step before the ceiling's face: (distance to it, posture, settled, |command|)."""
    rows = []

    def on_step(obs, action, reward, info):
        g, w = teacher.field(PRIVILEGED.get(obs.privileged, "base_pos_w")), teacher.walker
        if g.gate == 0 and g.dist_to_face > 0:
            rows.append((g.dist_to_face, w.posture, w.posture_settled, float(np.abs(teacher.last_command[:2]).max())))

    res = run_episode(G1ObstacleEnv(FAST), teacher, scene, 0, on_step=on_step)
    assert res.outcome == "success" and res.contact_steps == 0, res
    return rows


def test_the_crouch_starts_at_its_own_lead_and_ramps_in_walking(teacher):
    """A plain crouch starts ``crouch_lead`` before the ceiling's face (earlier than other modes: a
    student lags it) and is down before the face with (almost) no stop to wait for it, where at
    the other modes' lead the teacher stood for about a second."""
    cfg = teacher.cfg.planner
    assert cfg.crouch_lead > cfg.lead and cfg.lead_for("deep_crouch") == cfg.lead == cfg.lead_for("bar")
    # a scene that starts well before the lead (ceilings are 0.9-1.6 m ahead of the start)
    scene = next(s for k in range(50) if _starts_before_the_lead((s := make_scene("ceil", "unseen", k)), cfg))
    rows = _crouch_approach(teacher, scene)
    dist = np.array([r[0] for r in rows])
    crouching = np.array([r[1] is CROUCH for r in rows])
    assert cfg.crouch_lead - 0.05 < dist[np.argmax(crouching)] <= cfg.crouch_lead
    settled = np.array([r[2] for r in rows]) & crouching
    assert dist[np.argmax(settled)] > 0.3  # down well before the face
    stood = sum(r[3] < 0.05 for r in rows)
    late = PrivilegedTeacher(dataclasses.replace(teacher.cfg, planner=dataclasses.replace(cfg, crouch_lead=cfg.lead)))
    stood_late = sum(r[3] < 0.05 for r in _crouch_approach(late, scene))
    assert stood <= 15 and stood_late >= 40, (stood, stood_late)  # control steps (50 Hz): 12 and 54 measured


@pytest.mark.parametrize("lead", [0.8, 1.2])
def test_a_sideways_slit_is_turned_for_at_its_own_lead(lead):
    """The field's sideways mode (turned 90 degrees off the slit's normal) starts ``sideways_lead``
    before the wall's face: a student turns late, so its teacher may turn earlier."""
    cfg = planner.PlannerConfig(sideways_lead=lead)
    scene = next(
        s for k in range(50) if planner.crossing_mode((s := make_scene("narrow", "seen", k)).components[0], cfg) == "sideways"
    )
    c = scene.components[0]
    field = planner.DirectionField(scene, cfg)
    gate, n = np.asarray(c.gate[:2], float), np.asarray(c.normal, float)
    for face in (lead + 0.05, lead - 0.05):
        g = field(gate - (c.half_depth + face) * n)  # on the gate line, ``face`` before the wall
        assert g.gate == 0 and g.dist_to_face == pytest.approx(face) and g.next_mode == "sideways"
        assert g.mode == ("sideways" if face < lead else "upright"), (face, g)
        assert abs(abs(planner._wrap(g.heading - c.yaw)) - (np.pi / 2 if face < lead else 0.0)) < 1e-9
