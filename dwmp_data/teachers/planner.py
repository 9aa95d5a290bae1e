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
    exit_margin: float = 0.45  # m past the obstacle's far face where the mode ends
    sideways_slit: float = 0.6  # slits narrower than this are crossed sideways with arms tucked
    tuck_slit: float = 1.0  # slits narrower than this are crossed with arms tucked
    deep_crouch_below: float = 1.1  # ceilings lower than this need the deep crouch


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


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


class DirectionField:
    def __init__(self, scene: SceneRecord, cfg: PlannerConfig = PlannerConfig()):
        self.scene, self.cfg = scene, cfg
        self.modes = [crossing_mode(c, cfg) for c in scene.components]
        self.target = np.asarray(scene.target[:2], float)

    def speed_for(self, mode: str) -> float:
        c = self.cfg
        return {"crouch": c.crouch_speed, "deep_crouch": c.crouch_speed * 0.8, "bar": c.bar_speed,
                "sideways": c.sideways_speed}.get(mode, c.cruise_speed)  # fmt: skip

    def __call__(self, pos: np.ndarray) -> Guidance:
        p = np.asarray(pos[:2], float)
        for k, comp in enumerate(self.scene.components):
            rel = p - comp.gate
            s = float(comp.normal @ rel)  # along the normal, 0 at the obstacle's mid-plane
            if s > comp.half_depth + self.cfg.exit_margin:
                continue  # this gate is behind us
            lat = float(comp.tangent @ rel)
            mode = self.modes[k]
            face = -s - comp.half_depth
            in_mode = face < self.cfg.lead
            steer = float(np.clip(-self.cfg.lateral_gain * lat, -self.cfg.max_lateral, self.cfg.max_lateral))
            direction = comp.normal + steer * comp.tangent
            direction /= np.linalg.norm(direction)
            speed = self.speed_for(mode) if in_mode else self.cfg.cruise_speed
            heading = comp.yaw
            if in_mode and mode == "sideways":
                heading = _wrap(comp.yaw - math.pi / 2)  # body +y along the normal: strafe through
            return Guidance(direction * speed, heading, mode if in_mode else "upright", mode, face, k)
        to_target = self.target - p
        dist = float(np.linalg.norm(to_target))
        speed = min(self.cfg.cruise_speed, max(0.15, dist))
        heading = math.atan2(to_target[1], to_target[0]) if dist > 0.2 else None
        v = to_target / max(dist, 1e-6) * speed
        return Guidance(v, heading if heading is not None else float("nan"), "upright", "upright", math.inf, -1)
