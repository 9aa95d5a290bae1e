"""The observation/action wire format: defined once here and imported everywhere.

Every vector that leaves the simulator (and later every dataset column, checkpoint and MCAP
message) is laid out by the tables below. A slot is addressed by block name, never by a literal
index elsewhere in the code.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

#: The 29 actuated joints in MJCF qpos / actuator order, equal to the walking policy's
#: ``dof_names`` metadata (checked by a test against the ONNX file).
JOINT_NAMES: tuple[str, ...] = (
    "left_hip_pitch_joint",
    "left_hip_roll_joint",
    "left_hip_yaw_joint",
    "left_knee_joint",
    "left_ankle_pitch_joint",
    "left_ankle_roll_joint",
    "right_hip_pitch_joint",
    "right_hip_roll_joint",
    "right_hip_yaw_joint",
    "right_knee_joint",
    "right_ankle_pitch_joint",
    "right_ankle_roll_joint",
    "waist_yaw_joint",
    "waist_roll_joint",
    "waist_pitch_joint",
    "left_shoulder_pitch_joint",
    "left_shoulder_roll_joint",
    "left_shoulder_yaw_joint",
    "left_elbow_joint",
    "left_wrist_roll_joint",
    "left_wrist_pitch_joint",
    "left_wrist_yaw_joint",
    "right_shoulder_pitch_joint",
    "right_shoulder_roll_joint",
    "right_shoulder_yaw_joint",
    "right_elbow_joint",
    "right_wrist_roll_joint",
    "right_wrist_pitch_joint",
    "right_wrist_yaw_joint",
)
NUM_JOINTS = len(JOINT_NAMES)
JOINT_INDEX = {name: i for i, name in enumerate(JOINT_NAMES)}

#: Joint groups used for plots and posture offsets.
JOINT_GROUPS: dict[str, tuple[str, ...]] = {
    "left_leg": JOINT_NAMES[0:6],
    "right_leg": JOINT_NAMES[6:12],
    "waist": JOINT_NAMES[12:15],
    "left_arm": JOINT_NAMES[15:22],
    "right_arm": JOINT_NAMES[22:29],
}

#: Nominal standing pose of the walking policy (rad); joints not listed are 0.
DEFAULT_JOINT_POS: np.ndarray = np.zeros(NUM_JOINTS)
for _name, _val in {
    "left_hip_pitch_joint": -0.312,
    "right_hip_pitch_joint": -0.312,
    "left_knee_joint": 0.669,
    "right_knee_joint": 0.669,
    "left_ankle_pitch_joint": -0.363,
    "right_ankle_pitch_joint": -0.363,
    "left_shoulder_pitch_joint": 0.2,
    "right_shoulder_pitch_joint": 0.2,
    "left_shoulder_roll_joint": 0.2,
    "right_shoulder_roll_joint": -0.2,
    "left_elbow_joint": 0.6,
    "right_elbow_joint": 0.6,
}.items():
    DEFAULT_JOINT_POS[JOINT_INDEX[_name]] = _val
DEFAULT_JOINT_POS.setflags(write=False)

#: Actuator effort limits (N m), legs 88/139/88/139/50/50, waist 88/50/50, arms 25x5 + 5/5.
EFFORT_LIMITS: np.ndarray = np.array([88, 139, 88, 139, 50, 50] * 2 + [88, 50, 50] + [25, 25, 25, 25, 25, 5, 5] * 2, dtype=float)
EFFORT_LIMITS.setflags(write=False)

CONTROL_HZ = 50
PHYSICS_DT = 0.005
DECIMATION = 4
assert abs(PHYSICS_DT * DECIMATION * CONTROL_HZ - 1.0) < 1e-9

XYZ = ("x", "y", "z")


@dataclass(frozen=True)
class Block:
    """A named, contiguous group of slots in a flat vector."""

    name: str
    labels: tuple[str, ...]
    unit: str
    doc: str

    @property
    def size(self) -> int:
        return len(self.labels)


@dataclass(frozen=True)
class Layout:
    """An ordered set of blocks forming one flat float32 vector."""

    name: str
    blocks: tuple[Block, ...]

    @cached_property
    def size(self) -> int:
        return sum(b.size for b in self.blocks)

    @cached_property
    def slices(self) -> dict[str, slice]:
        out, i = {}, 0
        for b in self.blocks:
            out[b.name] = slice(i, i + b.size)
            i += b.size
        return out

    @cached_property
    def names(self) -> list[str]:
        """One label per slot, ``block.label`` (what dataset feature ``names`` store)."""
        return [f"{b.name}.{label}" for b in self.blocks for label in b.labels]

    def block(self, name: str) -> Block:
        for b in self.blocks:
            if b.name == name:
                return b
        raise KeyError(f"layout {self.name!r} has no block {name!r}; blocks: {[b.name for b in self.blocks]}")

    def get(self, vec: np.ndarray, name: str) -> np.ndarray:
        """The slots of block ``name`` from ``vec`` (..., size)."""
        assert vec.shape[-1] == self.size, f"{self.name}: expected last dim {self.size}, got {vec.shape}"
        return vec[..., self.slices[name]]

    @cached_property
    def _block_names(self) -> frozenset[str]:
        return frozenset(b.name for b in self.blocks)

    def pack(self, **parts: np.ndarray) -> np.ndarray:
        """Concatenate named parts in layout order into one float32 vector; every block is required."""
        if parts.keys() != self._block_names:
            missing = [b.name for b in self.blocks if b.name not in parts]
            raise ValueError(f"{self.name}: missing blocks {missing}, unknown blocks {sorted(set(parts) - self._block_names)}")
        out = np.concatenate([np.ravel(parts[b.name]) for b in self.blocks]).astype(np.float32, copy=False)
        if out.size != self.size:
            sizes = {b.name: np.size(parts[b.name]) for b in self.blocks if np.size(parts[b.name]) != b.size}
            raise ValueError(f"{self.name}: wrong block sizes {sizes} (expected {[b.size for b in self.blocks]})")
        return out


#: Proprioception the student sees (the paper's o^prop without the target, plus the internal
#: signals a deployed policy has). All vectors are in the pelvis (base) frame.
STATE = Layout(
    "state",
    (
        Block("joint_pos", JOINT_NAMES, "rad", "absolute joint angles q"),
        Block("joint_vel", JOINT_NAMES, "rad/s", "joint velocities dq"),
        Block("gravity_b", XYZ, "1", "unit gravity direction in the base frame"),
        Block("lin_vel_b", XYZ, "m/s", "base linear velocity in the base frame"),
        Block("ang_vel_b", XYZ, "rad/s", "base angular velocity in the base frame"),
        Block("prev_action", JOINT_NAMES, "rad", "joint targets applied at the previous step"),
        Block(
            "gait_clock",
            ("sin_left", "sin_right", "cos_left", "cos_right"),
            "1",
            "gait phase of the controller in the loop (sin, cos per foot)",
        ),
    ),
)

#: Target position relative to the base: in the heading (yaw-only) frame, so that a crouch or
#: lean does not rotate it; z is target height minus base height.
TARGET = Layout("target", (Block("target_h", XYZ, "m", "target in the base heading frame"),))

#: Joint position targets for the PD controllers (the paper's a_t = q_target), absolute radians.
ACTION = Layout("action", (Block("joint_target", JOINT_NAMES, "rad", "PD position targets"),))

MAX_PRIMITIVES = 6
OBSTACLE_FIELDS = ("present", "kind", "cx", "cy", "cz", "sx", "sy", "sz", "yaw")

#: Privileged state, for the teacher and evaluation only: world-frame base pose, target, and the
#: obstacle primitives of the scene (``kind`` is an index into ``scenes.PRIMITIVE_KINDS``;
#: sizes are half extents, a cylinder's radius is ``sx`` and its half length ``sy``).
PRIVILEGED = Layout(
    "privileged",
    (
        Block("base_pos_w", XYZ, "m", "pelvis position, world frame"),
        Block("base_quat_w", ("w", "x", "y", "z"), "1", "pelvis orientation, world frame"),
        Block("target_w", XYZ, "m", "target, world frame"),
        *(Block(f"obstacle{i}", OBSTACLE_FIELDS, "m|rad", f"obstacle primitive {i}") for i in range(MAX_PRIMITIVES)),
    ),
)

#: Depth image defaults (the camera itself is configured in sim/depth.py).
DEPTH_SHAPE = (64, 64)
DEPTH_FAR = 3.0


def wire_signature(depth_shape: tuple[int, int] = DEPTH_SHAPE) -> str:
    """A short hash of every slot name and the depth format: checkpoints and logs carry it, and a
    reader refuses data of another wire format instead of misreading it."""
    import hashlib

    text = "|".join(
        [*STATE.names, *TARGET.names, *ACTION.names, *PRIVILEGED.names, f"depth{tuple(depth_shape)}mm far{DEPTH_FAR}"]
    )
    return hashlib.sha256(text.encode()).hexdigest()[:16]
