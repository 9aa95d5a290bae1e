"""The G1 obstacle-traversal environment: 50 Hz control, 5 ms physics, decimation 4.

One env is one scene at a time; ``reset(scene)`` recompiles the model with the scene's obstacles
(~75 ms) and ``step(action)`` applies 29 absolute joint targets to the PD position actuators.
Observations follow the wire format in :mod:`dwmp_data.spec`.

Terminations (checked after every control step): fall (pelvis below ``fall_height`` or tilt over
``fall_tilt_deg``), target reached (planar distance under ``success_radius``), timeout
(``max_time_s``); obstacle contact is counted every step and ends the episode only when
``contact_terminates`` is set. Which robot body touched which obstacle, and when, is kept per
episode (:meth:`G1ObstacleEnv.contact_events`, :mod:`dwmp_data.sim.contacts`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import mujoco
import numpy as np

from dwmp_data.sim.contacts import ContactEvent, ContactLog
from dwmp_data.sim.depth import DepthCamera, DepthConfig, apply_noise
from dwmp_data.sim.rewards import RewardConfig, task_reward
from dwmp_data.sim.robot import ModelIndex, build_model, build_world_model, reset_data, set_pose
from dwmp_data.sim.scenes import SceneRecord
from dwmp_data.spec import ACTION, CONTROL_HZ, DECIMATION, PRIVILEGED, STATE, TARGET

OUTCOMES = ("success", "contact", "fall", "timeout")
#: What :class:`SimState` keeps of MuJoCo's data: everything ``mj_step`` reads, the solver's warm start included.
SIM_STATE = mujoco.mjtState.mjSTATE_INTEGRATION


@dataclass(frozen=True)
class EnvConfig:
    depth: DepthConfig = field(default_factory=DepthConfig)
    reward: RewardConfig = field(default_factory=RewardConfig)
    max_time_s: float = 30.0
    success_radius: float = 0.3
    fall_height: float = 0.35
    fall_tilt_deg: float = 60.0
    contact_terminates: bool = False
    render_depth: bool = True
    walking_policy: str = "fastsac"  # whose PD gains the actuators use


@dataclass
class Observation:
    """One step's observation. ``privileged`` and ``scene`` are for the teacher and evaluation only."""

    state: np.ndarray  # (STATE.size,)
    target: np.ndarray  # (TARGET.size,)
    depth: np.ndarray | None  # (H, W) metres, held between camera frames
    privileged: np.ndarray  # (PRIVILEGED.size,)
    scene: SceneRecord
    t: float
    sim: SimState | None = None  # the world exactly, for the privileged teacher's planning; never stored


@dataclass(frozen=True)
class SimState:
    """The simulated world exactly: MuJoCo's integration state and the env's own clock, targets and
    step count. A planning copy restored from it steps bit for bit like the world it came from, where
    one restored from the (float32) observation drifts by ~1e-3 m in 10 steps."""

    physics: np.ndarray
    gait_phase: np.ndarray
    prev_action: np.ndarray
    step_count: int


@dataclass
class StepInfo:
    contact: bool
    contact_steps: int
    success: bool
    fell: bool
    timeout: bool
    outcome: str | None  # set on the terminating step


def yaw_of(quat_wxyz: np.ndarray) -> float:
    w, x, y, z = quat_wxyz
    return math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


class G1ObstacleEnv:
    def __init__(self, config: EnvConfig = EnvConfig(), seed: int = 0):
        self.cfg = config
        self._noise_rng = np.random.default_rng(seed)
        self.m: mujoco.MjModel | None = None
        self.scene: SceneRecord | None = None
        self._cos_tilt = math.cos(math.radians(config.fall_tilt_deg))
        self._max_steps = int(round(config.max_time_s * CONTROL_HZ))

    # ---------------------------------------------------------------- lifecycle
    def reset(self, scene: SceneRecord, seed: int | None = None) -> Observation:
        if seed is not None:
            self._noise_rng = np.random.default_rng(seed)
        self.scene = scene
        self.m = build_model(scene, self.cfg.walking_policy)
        self.d = mujoco.MjData(self.m)
        self.idx = ModelIndex.of(self.m)
        self._state_size = mujoco.mj_stateSize(self.m, SIM_STATE)
        reset_data(self.m, self.d, self.idx)
        self.camera = DepthCamera(build_world_model(scene), self.idx.camera, self.cfg.depth)
        self._target_w = np.asarray(scene.target, float)
        self._prim_table = scene.primitive_table().reshape(-1)
        self._obstacle_mask = np.zeros(self.m.ngeom, bool)
        self._obstacle_mask[self.idx.obstacle_geoms] = True
        self._contacts = ContactLog(self.m, self.idx.obstacle_geoms, scene.obstacle_names())
        self.step_count = 0
        self.contact_steps = 0
        self.prev_action = self.d.qpos[self.idx.qpos_adr].astype(np.float32)
        self.gait_phase = np.array([0.0, math.pi])
        self._frames: list[np.ndarray] = []
        self._depth = None
        self._update_depth()
        self._dist = self._planar_dist()
        return self._observe()

    def restore(self, obs: Observation) -> Observation:
        """Put the world in the state ``obs`` describes (after a ``reset`` to its scene): base pose
        and velocity, joints, the last targets as the actuators' controls, the gait clock, the step
        count; the contact count starts again. For planning from any observation (the bar search).
        An observation of this simulator carries its exact state (``obs.sim``): the steps that follow
        are the original world's, bit for bit. Without it (an observation from elsewhere) the values
        are the observation's float32 ones and the solver starts cold: close, not bit for bit."""
        assert self.scene is not None and obs.scene == self.scene, "reset to the observation's scene first"
        self.contact_steps = 0
        self._contacts = ContactLog(self.m, self.idx.obstacle_geoms, self.scene.obstacle_names())
        if obs.sim is not None:
            assert obs.sim.physics.shape == (self._state_size,), "the observation's simulator state is another model's"
            mujoco.mj_setState(self.m, self.d, obs.sim.physics, SIM_STATE)
            self.gait_phase, self.prev_action = obs.sim.gait_phase.copy(), obs.sim.prev_action.copy()
            self.step_count = obs.sim.step_count
            self._dist = self._planar_dist()
            return self._observe()
        d, idx = self.d, self.idx
        mujoco.mj_resetData(self.m, d)
        set_pose(d, idx, obs.state, obs.privileged)
        d.qpos[3:7] /= np.linalg.norm(d.qpos[3:7])  # a float32 quaternion, made unit again
        d.qvel[0:3] = self.base_rotation() @ STATE.get(obs.state, "lin_vel_b")
        d.qvel[3:6] = STATE.get(obs.state, "ang_vel_b")  # the free joint's angular velocity is in the body frame
        d.qvel[idx.qvel_adr] = STATE.get(obs.state, "joint_vel")
        self.prev_action = STATE.get(obs.state, "prev_action").astype(np.float32)
        d.ctrl[:] = self.prev_action
        mujoco.mj_forward(self.m, d)
        clock = STATE.get(obs.state, "gait_clock")
        self.gait_phase = np.arctan2(clock[0:2], clock[2:4])
        self.step_count = int(round(obs.t * CONTROL_HZ))
        self._dist = self._planar_dist()
        return self._observe()

    # ---------------------------------------------------------------- step
    def step(self, action: np.ndarray, gait_phase: np.ndarray | None = None):
        """Apply joint targets for one 20 ms control step.

        ``gait_phase`` is the clock of the controller in the loop (left, right, rad); without one
        the env runs a free-running 1 Hz clock so the student always sees one.
        """
        action = np.asarray(action, dtype=np.float64)
        assert action.shape == (ACTION.size,), f"action must be ({ACTION.size},), got {action.shape}"
        if not np.all(np.isfinite(action)):
            raise ValueError("action contains NaN or inf")
        self.d.ctrl[:] = action
        mujoco.mj_step(self.m, self.d, nstep=DECIMATION)
        self.step_count += 1
        self.prev_action = action.astype(np.float32)
        if gait_phase is None:
            self.gait_phase = np.mod(self.gait_phase + 2 * math.pi / CONTROL_HZ + math.pi, 2 * math.pi) - math.pi
        else:
            self.gait_phase = np.asarray(gait_phase, float)
        if self.step_count % self.cfg.depth.every == 0:
            self._update_depth()

        contact = self._obstacle_contact()
        self.contact_steps += int(contact)
        dist = self._planar_dist()
        success = dist < self.cfg.success_radius
        fell = self.d.qpos[2] < self.cfg.fall_height or self._up_z() < self._cos_tilt
        timeout = self.step_count >= self._max_steps
        contact_end = contact and self.cfg.contact_terminates
        reward = task_reward(self.cfg.reward, self._dist, dist, contact, success and not fell)
        self._dist = dist
        outcome = None
        if fell:
            outcome = "fall"
        elif contact_end:
            outcome = "contact"
        elif success:
            outcome = "success"
        elif timeout:
            outcome = "timeout"
        info = StepInfo(contact, self.contact_steps, success and not fell, fell, timeout, outcome)
        terminated = outcome in ("fall", "contact", "success")
        truncated = outcome == "timeout"
        return self._observe(), reward, terminated, truncated, info

    # ---------------------------------------------------------------- pieces
    def _planar_dist(self) -> float:
        return float(np.hypot(*(self._target_w[:2] - self.d.qpos[:2])))

    def _up_z(self) -> float:
        """z of the pelvis up axis in the world (cos of the tilt)."""
        _w, x, y, _ = self.d.qpos[3:7]
        return 1 - 2 * (x * x + y * y)

    def _obstacle_contact(self) -> bool:
        n = self.d.ncon
        if n == 0 or not len(self.idx.obstacle_geoms):
            return False
        g = self.d.contact.geom[:n]
        hit = self._obstacle_mask[g[:, 0]] | self._obstacle_mask[g[:, 1]]
        if not hit.any():
            return False
        self._contacts.record(self.step_count - 1, g[hit], self._obstacle_mask)
        return True

    def contact_events(self) -> tuple[ContactEvent, ...]:
        """This episode's contacts so far: per (robot body, obstacle) pair, first and last step and steps in contact."""
        return self._contacts.events()

    def _update_depth(self) -> None:
        if not self.cfg.render_depth:
            return
        frame = apply_noise(self.camera.render(self.d), self.cfg.depth.noise, self.cfg.depth.far, self._noise_rng)
        if self.cfg.depth.noise.enabled and self.cfg.depth.noise.latency_frames:
            self._frames.append(frame)
            frame = self._frames.pop(0) if len(self._frames) > self.cfg.depth.noise.latency_frames else self._frames[0]
        self._depth = frame

    def base_rotation(self) -> np.ndarray:
        r = np.empty(9)
        mujoco.mju_quat2Mat(r, self.d.qpos[3:7])
        return r.reshape(3, 3)

    def _observe(self) -> Observation:
        d, idx = self.d, self.idx
        rot = self.base_rotation()
        lin_w = d.qvel[0:3]
        yaw = yaw_of(d.qpos[3:7])
        c, s = math.cos(yaw), math.sin(yaw)
        rel = self._target_w - d.qpos[0:3]
        state = STATE.pack(
            joint_pos=d.qpos[idx.qpos_adr],
            joint_vel=d.qvel[idx.qvel_adr],
            gravity_b=rot.T @ np.array([0.0, 0.0, -1.0]),
            lin_vel_b=rot.T @ lin_w,
            ang_vel_b=d.qvel[3:6],  # free-joint angular velocity is already in the body frame
            prev_action=self.prev_action,
            gait_clock=np.concatenate([np.sin(self.gait_phase), np.cos(self.gait_phase)]),
        )
        target = TARGET.pack(target_h=[c * rel[0] + s * rel[1], -s * rel[0] + c * rel[1], rel[2]])
        priv = np.concatenate([d.qpos[0:3], d.qpos[3:7], self._target_w, self._prim_table]).astype(np.float32)
        assert priv.shape == (PRIVILEGED.size,)
        physics = np.empty(self._state_size)
        mujoco.mj_getState(self.m, d, physics, SIM_STATE)
        sim = SimState(physics, self.gait_phase.copy(), self.prev_action.copy(), self.step_count)
        return Observation(state, target, self._depth, priv, self.scene, self.step_count / CONTROL_HZ, sim)
