"""The privileged teacher: direction field -> velocity command + posture -> walking policy.

It reads the ground-truth scene and base pose (``Observation.privileged``), follows the
:mod:`planner` field, switches posture before each obstacle (standing still while a posture
ramps in when it must; before a slit, sliding back onto its line if it drifted off) and outputs
the 29 joint targets of the walking policy: the action the student imitates. An exploration level
perturbs it like a teacher still in training; ``label`` gives the unperturbed expert action for any
state, whoever acted (DAgger).
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass, field

import numpy as np

from dwmp_data.errors import UsageError
from dwmp_data.sim.env import Observation, yaw_of
from dwmp_data.sim.scenes import SceneRecord
from dwmp_data.spec import ACTION, PRIVILEGED, STATE
from dwmp_data.teachers import bar_residual as br
from dwmp_data.teachers.bar_search import BarSearch, BarSearchConfig
from dwmp_data.teachers.exploration import LEVELS, Explorer
from dwmp_data.teachers.planner import SLIT_MODES, DirectionField, PlannerConfig, _wrap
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


#: The default bar residual of each walking policy (``teachers/residuals/<name>.onnx``). None yet: the
#: shipped ``bar_wip`` is still in training: more clean bar crossings than the walking policy alone, but more falls (issue 12
#: note, RESULTS.md); name it here once it meets the issue's target.
BAR_RESIDUALS: dict[str, str] = {}


def default_bar_residual(walking_policy: str) -> str | None:
    """The shipped residual for ``walking_policy``, if one is shipped."""
    name = BAR_RESIDUALS.get(walking_policy)
    return name if name and br.residual_path(name).is_file() else None


@dataclass(frozen=True)
class TeacherConfig:
    planner: PlannerConfig = field(default_factory=PlannerConfig)
    walking_policy: str = "fastsac"
    yaw_gain: float = 1.5
    max_yaw_rate: float = 0.8
    turn_in_place: float = 0.6  # rad: heading errors above this stop translation
    ramp_s: float = 2.0
    #: A trained bar-crossing residual (``dwmp_data/teachers/residuals/<name>.onnx``), or None for the
    #: walking policy alone at bars.
    bar_residual: str | None = None
    residual: br.BarResidualConfig = field(default_factory=br.BarResidualConfig)
    #: Per step, how much of the residual's offset stays once the bar is behind (a smooth hand-back).
    residual_decay: float = 0.9
    #: Search over the residual's actions with the simulator (:mod:`bar_search`), or None: the
    #: residual's own action. Needs a ``bar_residual``.
    bar_search: BarSearchConfig | None = None

    def __post_init__(self):
        if self.bar_search is not None and not self.bar_residual:
            raise UsageError("the bar search perturbs a bar residual's actions: name one (e.g. teacher+bar_wip+search)")


def _across(vx: float, vy: float, normal: tuple[float, float]) -> tuple[float, float]:
    """The velocity less its component along ``normal``: sliding along a wall's face, not towards it."""
    along = vx * normal[0] + vy * normal[1]
    return vx - along * normal[0], vy - along * normal[1]


class PrivilegedTeacher:
    def __init__(self, cfg: TeacherConfig = TeacherConfig(), exploration_levels: tuple[int, ...] = (0,)):
        self.cfg = cfg
        self.levels = exploration_levels
        self.walker = WalkingController(cfg.walking_policy, ramp_s=cfg.ramp_s)
        self.policy_id = (
            f"teacher/{cfg.walking_policy}"
            + (f"+{br.residual_path(cfg.bar_residual).stem}" if cfg.bar_residual else "")
            + ("+search" if cfg.bar_search else "")
        )
        self.field: DirectionField | None = None
        self.explorer: Explorer | None = None
        self.last_command = np.zeros(3)
        self.mode = "upright"
        self.residual = br.ResidualPolicy(cfg.bar_residual) if cfg.bar_residual else None
        self._soles: br.SoleKinematics | None = None
        self.prev_residual = np.zeros(br.ACTION.size)
        self.search = BarSearch(cfg, cfg.bar_search) if cfg.bar_search else None

    def reset(self, scene: SceneRecord, seed: int) -> None:
        self.walker.reset()
        self.field = DirectionField(scene, self.cfg.planner)
        rng = np.random.default_rng([seed, 104729])
        level = LEVELS[int(rng.choice(self.levels))]
        self.explorer = Explorer(level, seed)
        self.mode = "upright"
        self.prev_residual = np.zeros(br.ACTION.size)
        if self.search is not None:
            self.search.reset(scene, seed)

    def controller_state(self) -> dict:
        """What the next actions depend on besides the observation (walking controller, residual,
        exploration): a copy, for :meth:`load_controller_state` on another teacher of the scene."""
        return {
            "walker": self.walker.controller_state(),
            "mode": self.mode,
            "last_command": self.last_command.copy(),
            "prev_residual": self.prev_residual.copy(),
            "explorer": copy.deepcopy(self.explorer),
        }

    def load_controller_state(self, state: dict) -> None:
        self.walker.load_controller_state(state["walker"])
        self.mode = state["mode"]
        self.last_command, self.prev_residual = state["last_command"].copy(), state["prev_residual"].copy()
        self.explorer = copy.deepcopy(state["explorer"])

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
        want = MODE_POSTURE[g.next_mode if g.dist_to_face < self.cfg.planner.lead_for(g.next_mode) else g.mode]
        self.walker.set_posture(want)
        self.mode = g.mode
        c, s = math.cos(yaw), math.sin(yaw)
        vwx, vwy = float(g.velocity_w[0]), float(g.velocity_w[1])
        p = self.cfg.planner
        slit = g.next_mode in SLIT_MODES
        if want is not UPRIGHT and g.dist_to_face < 0.45 and not self.walker.posture_settled:
            # wait for the posture ramp just before the obstacle; before a slit, still centring on
            # its gate line if well off it: a robot drifted sideways (under a ceiling) would wait
            # beside a wall
            if slit and abs(g.lateral) > p.wait_centring:
                vwx, vwy = _across(vwx, vwy, g.normal_w)
            else:
                vwx = vwy = 0.0
        elif slit and 0 < g.dist_to_face < p.centre_before and abs(g.lateral) > p.centre_tolerance:
            vwx, vwy = _across(vwx, vwy, g.normal_w)  # far off the line just before the wall: slide onto it first
        vx, vy = c * vwx + s * vwy, -s * vwx + c * vwy
        heading_err = 0.0 if math.isnan(g.heading) else _wrap(g.heading - yaw)
        wz = min(max(self.cfg.yaw_gain * heading_err, -self.cfg.max_yaw_rate), self.cfg.max_yaw_rate)
        if abs(heading_err) > self.cfg.turn_in_place:
            vx, vy = 0.2 * vx, 0.2 * vy
        return np.array([min(max(vx / TRACK_VX, -1.0), 1.0), min(max(vy / TRACK_VY, -1.0), 1.0), wz])

    def soles(self, obs: Observation) -> np.ndarray:
        """Both soles' capsule ends in the world (:class:`bar_residual.SoleKinematics`)."""
        if self._soles is None:
            self._soles = br.SoleKinematics(self.cfg.walking_policy)
        return self._soles(obs.state, obs.privileged)

    def feet(self) -> tuple[np.ndarray, np.ndarray]:
        """Every collision capsule of both feet at the state last given to :meth:`soles`
        (:meth:`bar_residual.SoleKinematics.feet`)."""
        assert self._soles is not None, "soles() first: feet() reads its kinematics"
        return self._soles.feet()

    def residual_input(self, obs: Observation, bar, soles: np.ndarray | None = None) -> np.ndarray:
        """The bar residual's observation (:data:`bar_residual.OBS`) of ``obs`` with respect to ``bar``."""
        soles = self.soles(obs) if soles is None else soles
        w = self.walker
        return br.residual_observation(obs.state, obs.privileged, bar, soles, w.nominal, w.phase, self.prev_residual)

    def _steer(self, obs: Observation, cmd: np.ndarray, residual: np.ndarray | None) -> np.ndarray:
        """Apply the bar residual near a bar (``residual`` given: that action, as in training)."""
        if self.residual is None and residual is None:
            return cmd
        w = self.walker
        bar = br.active_bar(obs.scene, PRIVILEGED.get(obs.privileged, "base_pos_w"), self.cfg.residual)
        if bar is None:
            w.extra = w.extra * self.cfg.residual_decay
            w.clock_gain = 1.0
            self.prev_residual = np.zeros(br.ACTION.size)
            if self.search is not None:
                self.search.drop()
            return cmd
        a = residual if residual is not None else self.residual(self.residual_input(obs, bar))
        if residual is None and self.search is not None:
            a = a + self.search.offset(obs, self, bar)
        eff = br.effect(a, self.cfg.residual)
        self.prev_residual = np.clip(np.asarray(a, float), -self.cfg.residual.clip, self.cfg.residual.clip)
        w.extra, w.clock_gain = eff.offset, eff.clock_gain
        out = cmd.copy()
        out[0] = min(max(out[0] + eff.dvx, -1.0), 1.0)
        return out

    def prepare(self, obs: Observation, residual: np.ndarray | None = None) -> np.ndarray:
        """The walking policy's input for this step (run it, then :meth:`finish`); ``residual``
        overrides the bar residual's own action (PPO training)."""
        assert self.field is not None, "call reset(scene, seed) first"
        cmd = self._steer(obs, self.explorer.command(self.command(obs)), residual)
        self.last_command = cmd
        return self.walker.prepare(obs.state, cmd)

    def finish(self, raw_action: np.ndarray) -> np.ndarray:
        """Joint targets from the walking policy's output for the prepared step."""
        return self.explorer.action(self.walker.finish(raw_action))

    def act(self, obs: Observation, residual: np.ndarray | None = None) -> np.ndarray:
        """Joint targets; ``residual`` overrides the bar residual's own action (PPO training)."""
        return self.finish(self.walker.run(self.prepare(obs, residual)))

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
        cmd = self._steer(obs, self.command(obs), None)
        self.last_command = cmd
        out = self.walker.act(obs.state, cmd)
        assert out.shape == (ACTION.size,)
        return out
