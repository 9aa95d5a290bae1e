"""The bar-crossing residual: a small policy, trained with PPO, on top of the walking policy (issue 12).

Hand-designed swing lifts and footfall planners cleared the bar's height but never its *timing*:
the walking policy's steady step spacing leaves no gap for a 0.15-0.18 m deep bar, and a robot
still accelerating from its standing start puts a foot on it (the issue 12 notes). Near a bar the
residual reshapes the gait instead of replacing it:

- 8 joint offsets (hip pitch, hip roll, knee, ankle pitch of both legs) added *consistently* to
  the walking policy's nominal pose, in its joint observation and its targets, as the postures
  are (offsets on the targets alone are pushed back by the policy);
- a change of the forward velocity command;
- a change of the gait clock's rate (the clock is ours: it moves footfalls in time).

It acts only while a bar is near (from ``before`` metres ahead of the bar's axis to ``after``
past it) and sees privileged facts: the bar's geometry in the robot's frame and the soles of both
feet relative to the bar, from forward kinematics of the state (so it runs on any
:class:`~dwmp_data.sim.env.Observation`, in training and in deployment alike).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np

from dwmp_data.errors import MissingError
from dwmp_data.settings import setting
from dwmp_data.sim.env import yaw_of
from dwmp_data.sim.robot import ModelIndex, build_model, set_pose
from dwmp_data.sim.scenes import Component, SceneRecord
from dwmp_data.spec import JOINT_NAMES, PRIVILEGED, STATE, Block, Layout

RESIDUAL_JOINTS = tuple(
    f"{side}_{j}_joint" for side in ("left", "right") for j in ("hip_pitch", "hip_roll", "knee", "ankle_pitch")
)
_JOINT_IDX = np.array([JOINT_NAMES.index(j) for j in RESIDUAL_JOINTS])
_LEG_IDX = np.array(
    [
        i
        for i, n in enumerate(JOINT_NAMES)
        if n.startswith(("left_hip", "left_knee", "left_ankle", "right_hip", "right_knee", "right_ankle"))
    ]
)
#: The sole's central capsule of each foot (half-length 0.093 m, radius 0.01 m).
SOLE_GEOMS = ("left_foot4_collision", "right_foot4_collision")
SOLE_RADIUS = 0.01

ACTION = Layout(
    "bar_residual_action",
    (
        Block(
            "joint_offset", RESIDUAL_JOINTS, "1", "consistent nominal-pose offset, x joint_scale (roll_scale for hip roll) rad"
        ),
        Block("speed", ("vx",), "1", "forward command change, x speed_scale"),
        Block("clock", ("rate",), "1", "gait clock rate change, x clock_scale of its 1 Hz"),
    ),
)

OBS = Layout(
    "bar_residual_obs",
    (
        Block(
            "bar",
            ("s", "lateral", "sin_yaw", "cos_yaw", "top", "radius"),
            "m|1",
            "pelvis along the bar's normal from its axis, across it, heading relative to it, bar top and radius",
        ),
        Block(
            "soles",
            ("ls_heel", "lz_heel", "ls_toe", "lz_toe", "rs_heel", "rz_heel", "rs_toe", "rz_toe"),
            "m",
            "sole capsule ends: along the normal from the bar axis, height",
        ),
        Block(
            "base",
            ("gx", "gy", "gz", "vx", "vy", "vz", "wx", "wy", "wz", "z"),
            "1|m/s|rad/s|m",
            "gravity, linear and angular velocity in the base frame, pelvis height",
        ),
        Block("legs_pos", tuple(JOINT_NAMES[i] for i in _LEG_IDX), "rad", "leg joints minus the walking policy's nominal pose"),
        Block("legs_vel", tuple(JOINT_NAMES[i] for i in _LEG_IDX), "rad/s*0.05", "leg joint velocities"),
        Block("clock", ("sin_left", "sin_right", "cos_left", "cos_right"), "1", "the walking controller's gait clock"),
        Block("prev", tuple(ACTION.names), "1", "the residual's previous action"),
    ),
)


@dataclass(frozen=True)
class BarResidualConfig:
    joint_scale: float = setting(0.4, "rad of nominal-pose offset per unit action (hip pitch, knee, ankle pitch).", min=0)
    roll_scale: float = setting(0.15, "rad of hip-roll offset per unit action.", min=0)
    speed_scale: float = setting(0.3, "velocity-command units per unit action.", min=0)
    clock_scale: float = setting(0.15, "fraction of the gait clock's rate per unit action.", min=0, max=0.5)
    before: float = setting(1.6, "m ahead of the bar's axis where the residual takes over.", min=0)
    after: float = setting(0.6, "m past the bar's axis where it hands back.", min=0)
    clip: float = setting(1.0, "actions are clipped to +-clip.", min=0)


def joint_scales(cfg: BarResidualConfig) -> np.ndarray:
    return np.array([cfg.roll_scale if "roll" in j else cfg.joint_scale for j in RESIDUAL_JOINTS])


def bar_frame(bar: Component, pos_xy: np.ndarray) -> tuple[float, float]:
    """(s, lateral) of a planar point: along the bar's normal from its axis, and across it."""
    rel = np.asarray(pos_xy[:2], float) - np.asarray(bar.center)
    return float(rel @ bar.normal), float(rel @ bar.tangent)


def active_bar(scene: SceneRecord, pos_xy: np.ndarray, cfg: BarResidualConfig) -> Component | None:
    """The bar whose zone (``before`` ahead of its axis to ``after`` past it) holds the pelvis."""
    for c in scene.components:
        if c.kind == "bar":
            s, _ = bar_frame(c, pos_xy)
            if -cfg.before <= s <= cfg.after:
                return c
    return None


def bar_top(bar: Component) -> float:
    return bar.params["axis_z"] + bar.params["radius"]


class SoleKinematics:
    """Both soles' capsule ends in the world, by forward kinematics of a state (robot-only model)."""

    def __init__(self, walking_policy: str = "fastsac"):
        self.m = build_model(None, walking_policy)
        self.d = mujoco.MjData(self.m)
        self.idx = ModelIndex.of(self.m)
        self.geoms = [mujoco.mj_name2id(self.m, mujoco.mjtObj.mjOBJ_GEOM, g) for g in SOLE_GEOMS]
        assert min(self.geoms) >= 0, "sole geoms not found in the G1 model"
        self.half = np.array([self.m.geom_size[g][1] for g in self.geoms])
        self.bodies = [int(self.m.geom_bodyid[g]) for g in self.geoms]
        m = self.m
        self.foot_geoms = [
            [
                g
                for g in range(m.ngeom)
                if m.geom_bodyid[g] == b and m.geom_type[g] == mujoco.mjtGeom.mjGEOM_CAPSULE and m.geom_contype[g]
            ]
            for b in self.bodies
        ]
        assert len({len(f) for f in self.foot_geoms}) == 1, "both feet must have as many collision capsules"
        self.foot_radius = np.array([[m.geom_size[g][0] for g in f] for f in self.foot_geoms])  # (2, capsules)

    def __call__(self, state: np.ndarray, privileged: np.ndarray) -> np.ndarray:
        """(2 feet, 2 ends, xyz): the rear and front end of each sole capsule's axis."""
        set_pose(self.d, self.idx, state, privileged)
        mujoco.mj_kinematics(self.m, self.d)
        out = np.empty((2, 2, 3))
        for k, g in enumerate(self.geoms):
            c, axis = self.d.geom_xpos[g], self.d.geom_xmat[g].reshape(3, 3)[:, 2] * self.half[k]
            a, b = c - axis, c + axis
            fwd = self.d.xmat[self.bodies[k]].reshape(3, 3)[:, 0]  # the foot's forward
            out[k] = (a, b) if (b - a) @ fwd >= 0 else (b, a)
        return out

    def feet(self) -> tuple[np.ndarray, np.ndarray]:
        """(2 feet, capsules, 2 ends, xyz) and (2, capsules) radii: every collision capsule of both feet
        (the sole's central one among them), at the state last given to ``__call__``: a yawed or
        rolled foot's outer and toe capsules meet a bar before the central one does."""
        ends = []
        for geoms in self.foot_geoms:
            c = self.d.geom_xpos[geoms]
            axis = self.d.geom_xmat[geoms].reshape(-1, 3, 3)[:, :, 2] * self.m.geom_size[geoms][:, 1:2]
            ends.append(np.stack([c - axis, c + axis], axis=1))
        return np.stack(ends), self.foot_radius


def sole_along(soles: np.ndarray, bar: Component) -> np.ndarray:
    """(2, 2) of the sole ends: along the bar's normal from its axis."""
    return (soles[..., :2] - np.asarray(bar.center)) @ bar.normal


def sole_clearance(soles: np.ndarray, bar: Component, radius: float | np.ndarray = SOLE_RADIUS) -> np.ndarray:
    """(...,) metres between each capsule (..., 2 ends, xyz) of ``radius`` and the bar's surface
    (<0: inside): in the bar's normal plane, where the bar is a disc (it spans the whole path)."""
    p = np.stack([sole_along(soles, bar), soles[..., 2] - bar.params["axis_z"]], axis=-1)  # (..., 2 ends, 2)
    a, seg = p[..., 0, :], p[..., 1, :] - p[..., 0, :]
    t = np.clip(-(a * seg).sum(-1) / np.maximum((seg * seg).sum(-1), 1e-12), 0.0, 1.0)
    return np.linalg.norm(a + t[..., None] * seg, axis=-1) - bar.params["radius"] - radius


def residual_observation(
    state: np.ndarray,
    privileged: np.ndarray,
    bar: Component,
    soles: np.ndarray,
    nominal: np.ndarray,
    phase: np.ndarray,
    prev: np.ndarray,
) -> np.ndarray:
    """The residual's input (:data:`OBS`). ``nominal``: the walking policy's 29 nominal joint angles
    now (default + posture + residual offset); ``phase``: its gait clock (left, right)."""
    pos = PRIVILEGED.get(privileged, "base_pos_w")
    yaw = yaw_of(PRIVILEGED.get(privileged, "base_quat_w").astype(float))
    s, lat = bar_frame(bar, pos)
    rel = yaw - bar.yaw
    sole_rows = np.stack([sole_along(soles, bar), soles[..., 2]], axis=-1).reshape(-1)  # heel s, z, toe s, z per foot
    q = STATE.get(state, "joint_pos")
    return OBS.pack(
        bar=[s, lat, math.sin(rel), math.cos(rel), bar_top(bar), bar.params["radius"]],
        soles=sole_rows,
        base=[*STATE.get(state, "gravity_b"), *STATE.get(state, "lin_vel_b"), *STATE.get(state, "ang_vel_b"), pos[2]],
        legs_pos=(q - nominal)[_LEG_IDX],
        legs_vel=STATE.get(state, "joint_vel")[_LEG_IDX] * 0.05,
        clock=[*np.sin(phase), *np.cos(phase)],
        prev=prev,
    )


@dataclass(frozen=True)
class ResidualEffect:
    """What one residual action does to the walking controller's inputs."""

    offset: np.ndarray  # (29,) consistent nominal-pose offset, rad
    dvx: float  # velocity-command change (command units)
    clock_gain: float  # multiplies the clock's rate


def effect(action: np.ndarray, cfg: BarResidualConfig) -> ResidualEffect:
    a = np.clip(np.asarray(action, float), -cfg.clip, cfg.clip)
    assert a.shape == (ACTION.size,), f"residual action must be ({ACTION.size},), got {a.shape}"
    offset = np.zeros(len(JOINT_NAMES))
    offset[_JOINT_IDX] = ACTION.get(a, "joint_offset") * joint_scales(cfg)
    return ResidualEffect(
        offset, float(ACTION.get(a, "speed")[0]) * cfg.speed_scale, 1.0 + float(ACTION.get(a, "clock")[0]) * cfg.clock_scale
    )


#: Where trained residuals are kept: ``<name>.onnx`` (the actor's mean, observation normaliser included).
RESIDUAL_DIR = Path(__file__).parent / "residuals"


def residual_path(name: str) -> Path:
    p = Path(name)
    if p.suffix == ".onnx":
        return p
    return RESIDUAL_DIR / f"{name}.onnx"


class ResidualPolicy:
    """A trained residual: :data:`OBS` in, :data:`ACTION` out (the actor's mean), in onnxruntime."""

    def __init__(self, name: str):
        import onnxruntime as ort

        path = residual_path(name)
        if not path.is_file():
            known = sorted(p.stem for p in RESIDUAL_DIR.glob("*.onnx"))
            raise MissingError(
                f"bar residual {name!r} not found at {path}; known: {', '.join(known) or 'none'} (train one with `dwmp train-bar-teacher`)"
            )
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = 1
        opts.inter_op_num_threads = 1
        self.session = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
        inp = self.session.get_inputs()[0]
        if inp.shape[-1] != OBS.size:
            raise MissingError(
                f"bar residual {path} takes {inp.shape[-1]} inputs; this dwmp's residual observation has {OBS.size}"
            )
        self._input = inp.name

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        assert obs.shape == (OBS.size,), f"residual observation must be ({OBS.size},), got {obs.shape}"
        return self.session.run(None, {self._input: obs[None].astype(np.float32)})[0][0].astype(float)
