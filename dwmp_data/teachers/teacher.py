"""The privileged teacher: direction field -> velocity command + posture -> walking policy.

It reads the ground-truth scene and base pose (``Observation.privileged``), follows the
:mod:`planner` field, switches posture before each obstacle (standing still while a posture
ramps in when it must) and outputs the 29 joint targets of the walking policy: the action the
student imitates. An exploration level perturbs it like a teacher still in training; ``label``
gives the unperturbed expert action for any state, whoever acted (DAgger).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from dwmp_data.sim.env import Observation, yaw_of
from dwmp_data.sim.scenes import SceneRecord
from dwmp_data.spec import ACTION, PRIVILEGED, STATE
from dwmp_data.teachers.exploration import LEVELS, Explorer
from dwmp_data.teachers.planner import DirectionField, PlannerConfig, _wrap
from dwmp_data.teachers.walking import CROUCH, DEEP_CROUCH, TUCKED, UPRIGHT, WalkingController

#: Walking-policy tracking ratios measured on flat ground (docs/g1_facts.md §3): commands are scaled
#: up so that the achieved velocity matches the planner's.
TRACK_VX, TRACK_VY = 0.8, 0.5
MODE_POSTURE = {
    "upright": UPRIGHT,
    "bar": UPRIGHT,
    "crouch": CROUCH,
    "deep_crouch": DEEP_CROUCH,
    "tucked": TUCKED,
    "sideways": TUCKED,
}


@dataclass(frozen=True)
class TeacherConfig:
    planner: PlannerConfig = field(default_factory=PlannerConfig)
    walking_policy: str = "fastsac"
    yaw_gain: float = 1.5
    max_yaw_rate: float = 0.8
    turn_in_place: float = 0.6  # rad: heading errors above this stop translation
    ramp_s: float = 2.0


class PrivilegedTeacher:
    def __init__(self, cfg: TeacherConfig = TeacherConfig(), exploration_levels: tuple[int, ...] = (0,)):
        self.cfg = cfg
        self.levels = exploration_levels
        self.walker = WalkingController(cfg.walking_policy, ramp_s=cfg.ramp_s)
        self.policy_id = f"teacher/{cfg.walking_policy}"
        self.field: DirectionField | None = None
        self.explorer: Explorer | None = None
        self.last_command = np.zeros(3)
        self.mode = "upright"

    def reset(self, scene: SceneRecord, seed: int) -> None:
        self.walker.reset()
        self.field = DirectionField(scene, self.cfg.planner)
        rng = np.random.default_rng([seed, 104729])
        level = LEVELS[int(rng.choice(self.levels))]
        self.explorer = Explorer(level, seed)
        self.mode = "upright"

    @property
    def exploration(self) -> int:
        return self.explorer.level.level

    @property
    def gait_phase(self) -> np.ndarray:
        return self.walker.phase

    def command(self, obs: Observation) -> np.ndarray:
        """Velocity command (vx, vy, wz) in the base frame, and the posture to hold."""
        pos = PRIVILEGED.get(obs.privileged, "base_pos_w")
        yaw = yaw_of(PRIVILEGED.get(obs.privileged, "base_quat_w"))
        g = self.field(pos)
        # Prepare the next obstacle's posture while approaching it; hold still if it is not ready.
        want = MODE_POSTURE[g.next_mode if g.dist_to_face < self.cfg.planner.lead else g.mode]
        self.walker.set_posture(want)
        self.mode = g.mode
        c, s = math.cos(yaw), math.sin(yaw)
        vwx, vwy = float(g.velocity_w[0]), float(g.velocity_w[1])
        vx, vy = c * vwx + s * vwy, -s * vwx + c * vwy
        heading_err = 0.0 if math.isnan(g.heading) else _wrap(g.heading - yaw)
        wz = min(max(self.cfg.yaw_gain * heading_err, -self.cfg.max_yaw_rate), self.cfg.max_yaw_rate)
        if abs(heading_err) > self.cfg.turn_in_place:
            vx, vy = 0.2 * vx, 0.2 * vy
        if want is not UPRIGHT and g.dist_to_face < 0.45 and not self.walker.posture_settled:
            vx = vy = 0.0  # wait for the posture ramp just before the obstacle
        return np.array([min(max(vx / TRACK_VX, -1.0), 1.0), min(max(vy / TRACK_VY, -1.0), 1.0), wz])

    def act(self, obs: Observation) -> np.ndarray:
        assert self.field is not None, "call reset(scene, seed) first"
        cmd = self.explorer.command(self.command(obs))
        self.last_command = cmd
        return self.explorer.action(self.walker.act(obs.state, cmd))

    def label(self, obs: Observation) -> np.ndarray:
        """The expert's 29 joint targets for this state, with no exploration: a DAgger label.

        The walking controller first shadows the executed history (its previous action and gait
        clock from ``obs.state``, :meth:`WalkingController.shadow`), so the label answers what was
        actually done, whoever did it. Call it on every step of the episode from ``reset`` on (the
        posture ramp advances once per call) and on an instance of its own: labelling with the
        teacher that is also acting would advance its ramp twice and overwrite its history.
        """
        assert self.field is not None, "call reset(scene, seed) first"
        assert obs.state.shape == (STATE.size,), f"state must be ({STATE.size},), got {obs.state.shape}"
        self.walker.shadow(obs.state)
        cmd = self.command(obs)
        self.last_command = cmd
        out = self.walker.act(obs.state, cmd)
        assert out.shape == (ACTION.size,)
        return out
