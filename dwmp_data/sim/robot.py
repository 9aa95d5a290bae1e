"""Build the G1 obstacle world with MuJoCo's MjSpec.

The holosoma G1 xml is edited, never copied: a floor plane named ``floor`` (its ``<pair>``s
reference it), PD position actuators with the walking policy's gains and effort limits, robot
self-collision off, joint friction loss off (30% of physics time, no change in gait), the D435
depth camera on ``torso_link``, and the scene's obstacles.

Collision bits: robot geoms have ``conaffinity`` 0 (no self-collision); body geoms ``contype`` 1,
foot geoms ``contype`` 2. The floor accepts bit 1 only (the feet touch it through the xml's
tuned ``<pair>``s), obstacles accept both. World geoms live in group 0; the depth camera casts
rays against a separate world-only model (:func:`build_world_model`).
"""

from __future__ import annotations

import functools
import json
import math
from dataclasses import dataclass

import mujoco
import numpy as np

from dwmp_data import assets
from dwmp_data.sim.scenes import SceneRecord
from dwmp_data.spec import DEFAULT_JOINT_POS, EFFORT_LIMITS, JOINT_NAMES, NUM_JOINTS, PHYSICS_DT, PRIVILEGED, STATE

WORLD_GROUP = 0
OBSTACLE_PREFIX = "obstacle/"
CAMERA_NAME = "depth_cam"
#: D435 mount on torso_link (docs/g1_facts.md §4): position and downward pitch.
CAMERA_POS = (0.0576, 0.0175, 0.4299)
CAMERA_PITCH = 0.8308
INIT_BASE_HEIGHT = 0.793


@dataclass(frozen=True)
class Gains:
    kp: np.ndarray
    kd: np.ndarray


@functools.lru_cache(maxsize=4)
def policy_metadata(policy: str = "fastsac") -> dict:
    """The walking policy's ONNX metadata (``dof_names``, ``kp``, ``kd``, ``command_ranges``)."""
    import onnxruntime as ort

    sess = ort.InferenceSession(str(assets.policy_path(policy)), providers=["CPUExecutionProvider"])
    meta = sess.get_modelmeta().custom_metadata_map
    return {k: json.loads(v) for k, v in meta.items()}


def policy_gains(policy: str = "fastsac") -> Gains:
    meta = policy_metadata(policy)
    if tuple(meta["dof_names"]) != JOINT_NAMES:
        raise assets.AssetError(f"walking policy {policy!r} joint order differs from dwmp's wire format")
    return Gains(np.asarray(meta["kp"], float), np.asarray(meta["kd"], float))


def camera_quat() -> np.ndarray:
    """Camera looking along the torso's +x, pitched down by CAMERA_PITCH (MuJoCo cameras look along -z)."""
    look = np.zeros(4)
    # Base: camera x = -body y, camera y = body z, camera z = -body x.
    base = np.array([[0, 0, -1], [-1, 0, 0], [0, 1, 0]], float)  # columns: camera axes in body frame
    c, s = math.cos(CAMERA_PITCH), math.sin(CAMERA_PITCH)
    pitch = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])  # rotation about body y: +x tips toward -z
    mujoco.mju_mat2Quat(look, (pitch @ base).reshape(-1))
    return look


@functools.lru_cache(maxsize=4)
def _base_spec_xml(policy: str, visual_meshes: bool = False) -> str:
    """The edited robot + floor + camera, as MJCF text (cached; each scene starts from a copy)."""
    spec = mujoco.MjSpec.from_file(str(assets.g1_xml_path()))
    spec.option.timestep = PHYSICS_DT
    if not visual_meshes:
        _drop_visual_meshes(spec)
    gains = policy_gains(policy)
    for g in spec.geoms:
        if g.contype or g.conaffinity:
            g.contype = 2 if "foot" in g.name else 1
            g.conaffinity = 0
    for j in spec.joints:
        j.frictionloss = 0.0
    joints = {j.name: j for j in spec.joints}
    for i, name in enumerate(JOINT_NAMES):
        act = next(a for a in spec.actuators if a.target == name)
        act.name = name
        act.set_to_position(kp=float(gains.kp[i]), kv=float(gains.kd[i]))
        act.ctrllimited = mujoco.mjtLimited.mjLIMITED_FALSE
        act.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE
        act.forcerange = [-EFFORT_LIMITS[i], EFFORT_LIMITS[i]]
        joints[name].actfrcrange = [-EFFORT_LIMITS[i], EFFORT_LIMITS[i]]
    _add_floor(spec)
    torso = spec.body("torso_link")
    cam = torso.add_camera()
    cam.name, cam.pos, cam.quat = CAMERA_NAME, list(CAMERA_POS), list(camera_quat())
    cam.fovy = 90.0
    light = spec.worldbody.add_light()
    light.pos, light.dir = [0, 0, 4], [0, 0, -1]
    return spec.to_xml()


def _drop_visual_meshes(spec: mujoco.MjSpec) -> None:
    """Remove the G1's 38 visual-only mesh geoms (no contacts, no mass: bodies carry explicit
    inertials) and their meshes. Compiling their 197k vertices into BVHs took 80-160 ms per
    scene, 40 % of collection time; physics is bit-identical without them (a test)."""
    visual = [g for g in spec.geoms if g.type == mujoco.mjtGeom.mjGEOM_MESH and not g.contype and not g.conaffinity]
    for g in visual:
        spec.delete(g)
    used = {g.meshname for g in spec.geoms if g.type == mujoco.mjtGeom.mjGEOM_MESH}
    for mesh in [m for m in spec.meshes if m.name not in used]:
        spec.delete(mesh)


def _add_floor(spec: mujoco.MjSpec) -> None:
    floor = spec.worldbody.add_geom()
    floor.name, floor.type, floor.size = "floor", mujoco.mjtGeom.mjGEOM_PLANE, [0, 0, 0.05]
    floor.group, floor.contype, floor.conaffinity = WORLD_GROUP, 0, 1
    floor.rgba = [0.35, 0.4, 0.45, 1]


def _add_obstacles(spec: mujoco.MjSpec, scene: SceneRecord) -> None:
    for i, p in enumerate(scene.primitives):
        g = spec.worldbody.add_geom()
        g.name = f"{OBSTACLE_PREFIX}{i}"
        g.group, g.contype, g.conaffinity = WORLD_GROUP, 0, 3
        g.pos = p["pos"]
        g.quat = [math.cos(p["yaw"] / 2), 0, 0, math.sin(p["yaw"] / 2)]
        if p["kind"] == "box":
            g.type, g.size = mujoco.mjtGeom.mjGEOM_BOX, p["size"]
        else:  # cylinder lying along the obstacle's tangent: rotate its z axis onto local y
            g.type, g.size = mujoco.mjtGeom.mjGEOM_CYLINDER, [p["size"][0], p["size"][1], 0]
            q = np.zeros(4)
            mujoco.mju_mulQuat(q, np.asarray(g.quat, float), np.array([math.cos(math.pi / 4), math.sin(math.pi / 4), 0, 0]))
            g.quat = q
        g.rgba = [0.8, 0.45, 0.2, 1]


def build_model(scene: SceneRecord | None = None, policy: str = "fastsac", visual_meshes: bool = False) -> mujoco.MjModel:
    """Compile the G1 with the scene's obstacles (or on flat ground). ``visual_meshes`` keeps the
    link meshes, for rendering the robot; physics and depth do not need them."""
    spec = mujoco.MjSpec.from_string(_base_spec_xml(policy, visual_meshes))
    spec.meshdir = str(assets.g1_xml_path().parent / "meshes")
    if scene is not None:
        _add_obstacles(spec, scene)
    return spec.compile()


def build_world_model(scene: SceneRecord | None = None) -> mujoco.MjModel:
    """Floor and obstacles only, no robot: what the depth camera casts rays against.

    Casting against this static model is 3x faster than against the full model (fewer geoms to
    cull per ray) and the robot can never appear in its own depth image.
    """
    spec = mujoco.MjSpec()
    _add_floor(spec)
    if scene is not None:
        _add_obstacles(spec, scene)
    return spec.compile()


@dataclass(frozen=True)
class ModelIndex:
    """Ids resolved once per model, so the step loop never looks up names."""

    qpos_adr: np.ndarray
    qvel_adr: np.ndarray
    obstacle_geoms: np.ndarray
    robot_geoms: np.ndarray
    camera: int
    torso_body: int

    @classmethod
    def of(cls, m: mujoco.MjModel) -> ModelIndex:
        jids = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n) for n in JOINT_NAMES]
        assert min(jids) >= 0 and len(jids) == NUM_JOINTS
        acts = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, n) for n in JOINT_NAMES]
        assert acts == list(range(NUM_JOINTS)), "actuators must follow the wire-format joint order"
        names = [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, i) or "" for i in range(m.ngeom)]
        obstacles = np.array([i for i, n in enumerate(names) if n.startswith(OBSTACLE_PREFIX)], dtype=np.int32)
        robot = np.array([i for i in range(m.ngeom) if m.geom_bodyid[i] != 0], dtype=np.int32)
        return cls(
            qpos_adr=m.jnt_qposadr[jids].copy(),
            qvel_adr=m.jnt_dofadr[jids].copy(),
            obstacle_geoms=obstacles,
            robot_geoms=robot,
            camera=mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, CAMERA_NAME),
            torso_body=mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "torso_link"),
        )


def reset_data(m: mujoco.MjModel, d: mujoco.MjData, idx: ModelIndex, joint_pos: np.ndarray | None = None) -> None:
    """Standing pose at the origin facing +x, feet on the floor."""
    mujoco.mj_resetData(m, d)
    q = DEFAULT_JOINT_POS if joint_pos is None else joint_pos
    d.qpos[0:3] = (0, 0, INIT_BASE_HEIGHT)
    d.qpos[3:7] = (1, 0, 0, 0)
    d.qpos[idx.qpos_adr] = q
    d.ctrl[:] = q
    mujoco.mj_forward(m, d)
    # Drop or lift the robot so the lowest foot geom rests on the floor.
    feet = [i for i in idx.robot_geoms if m.geom_contype[i] == 2]
    lowest = min(d.geom_xpos[i][2] - m.geom_size[i][0] for i in feet)
    d.qpos[2] -= lowest
    mujoco.mj_forward(m, d)


def set_pose(d: mujoco.MjData, idx: ModelIndex, state: np.ndarray, privileged: np.ndarray) -> None:
    """The robot's pose (base position and orientation, joint angles) from an observation's state and
    privileged vectors; velocities and controls are left as they are."""
    d.qpos[0:3] = PRIVILEGED.get(privileged, "base_pos_w")
    d.qpos[3:7] = PRIVILEGED.get(privileged, "base_quat_w")
    d.qpos[idx.qpos_adr] = STATE.get(state, "joint_pos")


@dataclass(frozen=True)
class KinematicsReplay:
    """Link and camera poses of a recorded episode, from forward kinematics (no physics)."""

    camera_pos: np.ndarray  # (T, 3) depth camera position, world frame
    camera_mat: np.ndarray  # (T, 3, 3) camera axes as columns (x right, y up, z back: MuJoCo's camera frame)
    body_pos: np.ndarray  # (T, B, 3) every robot body's origin (the world body left out)
    bones: np.ndarray  # (N, 2) (child, parent) indices into body_pos: the kinematic tree
    body_names: tuple[str, ...]


def replay_kinematics(
    base_pos: np.ndarray, base_quat: np.ndarray, joint_pos: np.ndarray, policy: str = "fastsac"
) -> KinematicsReplay:
    """Put the G1 in each recorded pose (pelvis position, quaternion w, x, y, z, joint angles) and
    read where the depth camera and the links were: what the privileged base pose alone cannot say."""
    T = len(base_pos)
    assert base_quat.shape == (T, 4) and joint_pos.shape == (T, NUM_JOINTS), (base_quat.shape, joint_pos.shape)
    m = build_model(None, policy)
    d = mujoco.MjData(m)
    idx = ModelIndex.of(m)
    cam_pos, cam_mat = np.empty((T, 3)), np.empty((T, 3, 3))
    body_pos = np.empty((T, m.nbody - 1, 3))
    for t in range(T):
        d.qpos[0:3], d.qpos[3:7], d.qpos[idx.qpos_adr] = base_pos[t], base_quat[t], joint_pos[t]
        mujoco.mj_kinematics(m, d)
        mujoco.mj_camlight(m, d)  # camera poses are not part of mj_kinematics
        cam_pos[t] = d.cam_xpos[idx.camera]
        cam_mat[t] = d.cam_xmat[idx.camera].reshape(3, 3)
        body_pos[t] = d.xpos[1:]
    parent = m.body_parentid
    bones = np.array([(b - 1, parent[b] - 1) for b in range(1, m.nbody) if parent[b] > 0], dtype=np.int64).reshape(-1, 2)
    names = tuple(mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, b) or "" for b in range(1, m.nbody))
    return KinematicsReplay(cam_pos, cam_mat, body_pos, bones, names)
