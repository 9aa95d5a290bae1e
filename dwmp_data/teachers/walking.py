"""The pretrained G1 29-dof walking policy (holosoma, ONNX), run exactly per docs/g1_facts.md §2.

Its observation is 100 floats, terms in alphabetical order of their names (the layout below);
it outputs 29 raw actions and the joint targets are ``default + 0.25 * action``. Postures shift
the default pose *consistently*: the same offset enters the joint-position observation and the
targets, and a hidden pelvis lean rotates the observed gravity so the policy believes it is
upright. Offsets ramp in at a bounded rate so the gait survives the change.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from dwmp_data import assets
from dwmp_data.spec import CONTROL_HZ, DEFAULT_JOINT_POS, JOINT_NAMES, NUM_JOINTS, STATE, Block, Layout

ACTION_SCALE = 0.25
GAIT_HZ = 1.0
STAND_EPS = 0.01
#: rad: a clock whose feet are closer than this is a standing one (both at pi); walking, they are pi apart.
STAND_GAP = 0.5

#: The walking policy's own input layout (not dwmp's wire format), alphabetical by term.
LOCO_OBS = Layout(
    "loco_obs",
    (
        Block("actions", JOINT_NAMES, "1", "previous raw policy output, clipped to +-100"),
        Block("base_ang_vel", ("x", "y", "z"), "rad/s*0.25", "pelvis-frame angular velocity x 0.25"),
        Block("command_ang_vel", ("yaw",), "rad/s", "yaw-rate command"),
        Block("command_lin_vel", ("x", "y"), "m/s", "planar velocity command"),
        Block("cos_phase", ("left", "right"), "1", "cos of the gait clock"),
        Block("dof_pos", JOINT_NAMES, "rad", "joint angles minus the (posture) default"),
        Block("dof_vel", JOINT_NAMES, "rad/s*0.05", "joint velocities x 0.05"),
        Block("projected_gravity", ("x", "y", "z"), "1", "gravity in the pelvis frame"),
        Block("sin_phase", ("left", "right"), "1", "sin of the gait clock"),
    ),
)
assert LOCO_OBS.size == 100
assert [b.name for b in LOCO_OBS.blocks] == sorted(b.name for b in LOCO_OBS.blocks)


@dataclass(frozen=True)
class Posture:
    """A consistent shift of the walking policy's nominal pose, plus a hidden pelvis lean (rad)."""

    name: str
    joint_offset: tuple[float, ...] = (0.0,) * NUM_JOINTS
    lean: float = 0.0

    @property
    def offset(self) -> np.ndarray:
        return np.asarray(self.joint_offset, dtype=float)


def _offsets(**named: float) -> tuple[float, ...]:
    out = np.zeros(NUM_JOINTS)
    for k, v in named.items():
        out[JOINT_NAMES.index(k)] = v
    return tuple(float(x) for x in out)


def crouch(dk: float, lean: float, waist_pitch: float = 0.5, name: str = "crouch") -> Posture:
    """Knee flexion +dk with hip and ankle pitch -dk/2 (feet stay flat), extra hip flexion ``lean``."""
    legs = {}
    for side in ("left", "right"):
        legs[f"{side}_knee_joint"] = dk
        legs[f"{side}_hip_pitch_joint"] = -dk / 2 - lean
        legs[f"{side}_ankle_pitch_joint"] = -dk / 2
    return Posture(name, _offsets(waist_pitch_joint=waist_pitch, **legs), lean)


def _tuck() -> dict[str, float]:
    """Arms tucked: shoulder pitch 0, shoulder roll 0.1 inward, elbow 1.5 (absolute)."""
    absolute = {
        "left_shoulder_pitch_joint": 0.0,
        "right_shoulder_pitch_joint": 0.0,
        "left_shoulder_roll_joint": -0.1,
        "right_shoulder_roll_joint": 0.1,
        "left_elbow_joint": 1.5,
        "right_elbow_joint": 1.5,
    }
    return {k: v - DEFAULT_JOINT_POS[JOINT_NAMES.index(k)] for k, v in absolute.items()}


UPRIGHT = Posture("upright")
CROUCH = crouch(0.6, 0.1)
DEEP_CROUCH = crouch(0.95, 0.15, name="deep_crouch")
TUCKED = Posture("tucked", _offsets(**_tuck()))


def rot_y(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _copied(v):
    return v.copy() if isinstance(v, np.ndarray) else v


class WalkingController:
    """Velocity command + posture in, 29 joint targets out, with the policy's gait clock."""

    def __init__(self, policy: str = "fastsac", ramp_s: float = 2.0):
        import onnxruntime as ort

        opts = ort.SessionOptions()
        opts.intra_op_num_threads = 1
        opts.inter_op_num_threads = 1
        self.session = ort.InferenceSession(str(assets.policy_path(policy)), opts, providers=["CPUExecutionProvider"])
        self._input = self.session.get_inputs()[0].name
        self._ramp_steps = max(1, int(round(ramp_s * CONTROL_HZ)))
        self.reset()

    def reset(self) -> None:
        self.phase = np.array([0.0, math.pi])
        self.standing = True
        self.raw_action = np.zeros(NUM_JOINTS, dtype=np.float32)
        self.offset = np.zeros(NUM_JOINTS)
        self.lean = 0.0
        self.posture = UPRIGHT
        self.extra = np.zeros(NUM_JOINTS)  # a residual's consistent offset (bar_residual), on top of the posture's
        self.clock_gain = 1.0  # a residual's change of the clock's rate

    #: What the next outputs depend on besides the state and command (copied by controller_state).
    _STATE = ("phase", "standing", "raw_action", "offset", "lean", "posture", "_step", "_lean_step", "extra", "clock_gain")

    def controller_state(self) -> dict:
        """A copy of the history and posture ramp, for :meth:`load_controller_state` (planning).
        Postures are kept, not copied: :meth:`set_posture` tells them apart by identity."""
        return {k: _copied(getattr(self, k)) for k in self._STATE if hasattr(self, k)}

    def load_controller_state(self, state: dict) -> None:
        for k, v in state.items():
            setattr(self, k, _copied(v))

    def set_posture(self, posture: Posture) -> None:
        """Switch posture; the offsets move linearly to the new pose over ``ramp_s``."""
        if posture is self.posture:
            return
        self.posture = posture
        self._step = (posture.offset - self.offset) / self._ramp_steps
        self._lean_step = (posture.lean - self.lean) / self._ramp_steps

    @property
    def posture_settled(self) -> bool:
        return bool(np.array_equal(self.offset, self.posture.offset) and self.lean == self.posture.lean)

    def _ramp(self) -> None:
        if self.posture_settled:
            return
        goal = self.posture.offset
        nxt = self.offset + self._step
        self.offset = np.where(np.abs(goal - self.offset) <= np.abs(self._step), goal, nxt)
        nl = self.lean + self._lean_step
        self.lean = self.posture.lean if abs(self.posture.lean - self.lean) <= abs(self._lean_step) else nl

    def _advance_clock(self, command: np.ndarray) -> None:
        moving = np.hypot(command[0], command[1]) >= STAND_EPS or abs(command[2]) >= STAND_EPS
        if not moving:
            self.phase[:] = math.pi
        else:
            if self.standing:
                self.phase = np.array([0.0, math.pi])
            self.phase = (
                np.mod(self.phase + 2 * math.pi * GAIT_HZ * self.clock_gain / CONTROL_HZ + math.pi, 2 * math.pi) - math.pi
            )
        self.standing = not moving

    def shadow(self, state: np.ndarray) -> None:
        """Take the executed loop's history from ``state``, before :meth:`act` on that state.

        The policy's input holds its own previous raw action and gait clock. When something else
        acted (a student, a noisy teacher), those must be what was executed, or the expert answers a
        history that never happened (DAgger labels, issue 10):

        - previous raw action: the one that gives the executed targets (``prev_action``) under the
          current posture offset, ``(q_target - default - offset) / ACTION_SCALE``;
        - gait clock: the state's ``gait_clock``, the clock of the controller in the loop (for a
          student, the env's own free-running clock); standing is read off it (both feet at pi,
          docs/g1_facts.md §2.3). The reset clock [0, pi] reads as moving, which :meth:`act` treats
          exactly like a standing start.

        The posture ramp is not shadowed: it follows this controller's own ``set_posture`` decisions,
        which follow the executed states when it is queried every step.
        """
        state = np.asarray(state)
        assert state.shape == (STATE.size,), f"state must be ({STATE.size},), got {state.shape}"
        executed = STATE.get(state, "prev_action").astype(float)
        self.raw_action = ((executed - self.nominal) / ACTION_SCALE).astype(np.float32)
        clock = STATE.get(state, "gait_clock").astype(float)  # sin_left, sin_right, cos_left, cos_right
        self.phase = np.arctan2(clock[0:2], clock[2:4])
        gap = np.mod(self.phase[0] - self.phase[1] + math.pi, 2 * math.pi) - math.pi
        self.standing = bool(abs(gap) < STAND_GAP)

    @property
    def nominal(self) -> np.ndarray:
        """The pose the policy is told is its default: posture and residual offsets included."""
        return DEFAULT_JOINT_POS + self.offset + self.extra

    def observation(self, state: np.ndarray, command: np.ndarray) -> np.ndarray:
        """The policy's 100-float input from dwmp's state vector and a (vx, vy, wz) command."""
        gravity = rot_y(self.lean) @ STATE.get(state, "gravity_b") if self.lean else STATE.get(state, "gravity_b")
        return LOCO_OBS.pack(
            actions=np.clip(self.raw_action, -100, 100),
            base_ang_vel=STATE.get(state, "ang_vel_b") * 0.25,
            command_ang_vel=command[2:3],
            command_lin_vel=command[0:2],
            cos_phase=np.cos(self.phase),
            dof_pos=STATE.get(state, "joint_pos") - self.nominal,
            dof_vel=STATE.get(state, "joint_vel") * 0.05,
            projected_gravity=gravity,
            sin_phase=np.sin(self.phase),
        )

    def prepare(self, state: np.ndarray, command) -> np.ndarray:
        """Advance the clock and the posture ramp; the policy's input for this step."""
        command = np.asarray(command, dtype=float)
        assert command.shape == (3,), f"command must be (vx, vy, wz), got {command.shape}"
        self._advance_clock(command)
        self._ramp()
        return self.observation(state, command)

    def finish(self, raw_action: np.ndarray) -> np.ndarray:
        """Absolute joint targets from the policy's raw output for the prepared step."""
        self.raw_action = np.asarray(raw_action, dtype=np.float32)
        return self.nominal + ACTION_SCALE * self.raw_action.astype(float)

    def run(self, obs: np.ndarray) -> np.ndarray:
        """The policy's raw output for one prepared input."""
        return self.session.run(None, {self._input: obs[None]})[0][0]

    def act(self, state: np.ndarray, command) -> np.ndarray:
        """Advance the clock and the posture ramp, run the policy, return absolute joint targets."""
        return self.finish(self.run(self.prepare(state, command)))


def batched_session(policy: str = "fastsac"):
    """The walking policy with a free batch axis, for many controllers at once (PPO training).

    The shipped ONNX fixes the batch at 1; its graph is a per-row MLP, so the axis is renamed in
    memory and rows come out bit-identical to single calls (a test), at ~1/7 of the cost per row.
    """
    import onnx
    import onnxruntime as ort

    model = onnx.load(str(assets.policy_path(policy)))
    for t in (*model.graph.input, *model.graph.output):
        t.type.tensor_type.shape.dim[0].dim_param = "batch"
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    opts.inter_op_num_threads = 1
    return ort.InferenceSession(model.SerializeToString(), opts, providers=["CPUExecutionProvider"])
