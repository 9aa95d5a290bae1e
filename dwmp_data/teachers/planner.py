"""A privileged direction field to the target through the scene's passages (after HumanoidPF).

HumanoidPF guides a humanoid with a field of desired velocity directions built from the
obstacle geometry. Every dwmp obstacle spans the path, so the field is built from *gates*: for
each component in the order the robot meets it, the line through its passage along the
obstacle's normal. Before a gate the field points along the normal and pulls the robot onto the
gate line (lateral gain, saturating), and slows it near obstacles that need a posture change;
past the last gate it points at the target. The field also says which crossing *mode* applies
(upright, crouch, deep crouch, fast bar step, sideways with tucked arms) and where.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from dwmp_data.sim.scenes import Component, SceneRecord


@dataclass(frozen=True)
class PlannerConfig:
    cruise_speed: float = 0.5  # m/s desired, upright
    crouch_speed: float = 0.35
    bar_speed: float = 0.4
    sideways_speed: float = 0.3
    lateral_gain: float = 2.0  # 1/m: lateral error -> lateral direction component
    max_lateral: float = 0.8  # cap on the lateral component
    lead: float = 0.8  # m before the obstacle face where its mode starts
    #: The same for a ceiling crossed in the (plain) crouch: a student's crouch lags its teacher's by
    #: ~0.15 m (benchmarks/student_ceil.py), so it starts earlier and ramps in while walking. Not for
    #: the deep crouch: ramped in while walking from 1.1 m it fell 10/10 under the 1.0 m ceiling
    #: (teacher_eval), so that one keeps ``lead`` and ramps in standing.
    crouch_lead: float = 1.1
    #: The same for a slit crossed sideways: the 90° turn is what a student does late (its heading at
    #: the wall is off by 10-25° in half of the crossings, benchmarks/student_slit.py).
    sideways_lead: float = 0.8
    exit_margin: float = 0.45  # m past the obstacle's far face where the mode ends
    sideways_slit: float = 0.6  # slits narrower than this are crossed sideways with arms tucked
    tuck_slit: float = 1.0  # slits narrower than this are crossed with arms tucked
    deep_crouch_below: float = 1.1  # ceilings lower than this need the deep crouch
    wait_centring: float = 0.1  # m off a slit's gate line beyond which waiting for a posture still centres
    #: Inside ``centre_before`` m of a slit's face, a robot more than ``centre_tolerance`` m off its gate
    #: line stops advancing and slides onto it: the field's saturated steer (``max_lateral``) leaves a
    #: robot that drifted ~1 m sideways under a ceiling (bar_wip's hand-back) at the wall, not the slit.
    #: With the searching teacher, 40 mceilbar scenes a split: clean 0.93 / 0.98 against 0.88 / 0.98
    #: without (horizon 450; benchmarks/RESULTS.md). At a 0.1 m tolerance it did as well on mceilbar
    #: (0.95 / 0.95) but fired on 12 of 40 seen plain-narrow approaches and cost one of them its clean
    #: crossing; at 0.25 m narrow is as without it (38 / 40 of 40). 0: off.
    centre_before: float = 1.0
    centre_tolerance: float = 0.25

    def lead_for(self, mode: str) -> float:
        """How far before its near face an obstacle crossed in ``mode`` starts that mode (m)."""
        return {"crouch": self.crouch_lead, "sideways": self.sideways_lead}.get(mode, self.lead)


#: The modes that cross a slit in a posture (the robot's width matters, not only its height).
SLIT_MODES = ("tucked", "sideways")


def crossing_mode(c: Component, cfg: PlannerConfig) -> str:
    if c.kind == "ceil":
        return "deep_crouch" if c.params["underside"] < cfg.deep_crouch_below else "crouch"
    if c.kind == "bar":
        return "bar"
    if c.kind == "narrow":
        if c.params["slit"] < cfg.sideways_slit:
            return "sideways"
        return "tucked" if c.params["slit"] < cfg.tuck_slit else "upright"
    raise ValueError(c.kind)


@dataclass(frozen=True)
class Guidance:
    velocity_w: np.ndarray  # desired planar velocity, world frame (m/s)
    heading: float  # desired yaw (rad)
    mode: str  # crossing mode now in force
    next_mode: str  # the mode of the next gate (to prepare a posture in time)
    dist_to_face: float  # along-normal distance to the next obstacle's near face (<0 once inside)
    gate: int  # index of the component being crossed, or -1 past the last one
    normal_w: tuple[float, float] = (0.0, 0.0)  # that gate's normal (the way through), world frame
    lateral: float = 0.0  # m off that gate's line


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


@dataclass(frozen=True)
class _Gate:
    """A component's passage geometry as plain floats (the field runs every control step)."""

    gx: float
    gy: float
    nx: float
    ny: float
    half_depth: float
    yaw: float
    mode: str


class DirectionField:
    def __init__(self, scene: SceneRecord, cfg: PlannerConfig = PlannerConfig()):
        self.scene, self.cfg = scene, cfg
        self.modes = [crossing_mode(c, cfg) for c in scene.components]
        self.gates = [
            _Gate(*(float(v) for v in c.gate), math.cos(c.yaw), math.sin(c.yaw), c.half_depth, c.yaw, mode)
            for c, mode in zip(scene.components, self.modes)
        ]
        self.target = (float(scene.target[0]), float(scene.target[1]))

    def speed_for(self, mode: str) -> float:
        c = self.cfg
        return {
            "crouch": c.crouch_speed,
            "deep_crouch": c.crouch_speed * 0.8,
            "bar": c.bar_speed,
            "sideways": c.sideways_speed,
        }.get(mode, c.cruise_speed)

    def __call__(self, pos) -> Guidance:
        px, py = float(pos[0]), float(pos[1])
        cfg = self.cfg
        for k, g in enumerate(self.gates):
            rx, ry = px - g.gx, py - g.gy
            s = g.nx * rx + g.ny * ry  # along the normal, 0 at the obstacle's mid-plane
            if s > g.half_depth + cfg.exit_margin:
                continue  # this gate is behind us
            lat = -g.ny * rx + g.nx * ry
            face = -s - g.half_depth
            in_mode = face < cfg.lead_for(g.mode)
            steer = min(max(-cfg.lateral_gain * lat, -cfg.max_lateral), cfg.max_lateral)
            dx, dy = g.nx - steer * g.ny, g.ny + steer * g.nx  # normal + steer * tangent
            speed = (self.speed_for(g.mode) if in_mode else cfg.cruise_speed) / math.hypot(dx, dy)
            heading = g.yaw
            if in_mode and g.mode == "sideways":
                heading = _wrap(g.yaw - math.pi / 2)  # body +y along the normal: strafe through
            mode = g.mode if in_mode else "upright"
            return Guidance(np.array([dx * speed, dy * speed]), heading, mode, g.mode, face, k, (g.nx, g.ny), lat)
        tx, ty = self.target[0] - px, self.target[1] - py
        dist = math.hypot(tx, ty)
        speed = min(cfg.cruise_speed, max(0.15, dist)) / max(dist, 1e-6)
        heading = math.atan2(ty, tx) if dist > 0.2 else float("nan")
        return Guidance(np.array([tx * speed, ty * speed]), heading, "upright", "upright", math.inf, -1)
