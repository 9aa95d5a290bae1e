"""Dataset episodes -> MCAP with protobuf messages in Foxglove schemas (viewable in Foxglove and Rerun).

Every message's log time equals its timestamp, on the episode's 50 Hz clock (a simulated episode
starts at 0, an imported real one at its logged time). Topics:

| topic            | schema                   | content                                                      |
|------------------|--------------------------|--------------------------------------------------------------|
| /joint_states    | foxglove.JointStates     | ``joint_pos`` / ``joint_vel`` per G1 joint (rad, rad/s)        |
| /joint_targets   | foxglove.JointStates     | ``action``: the PD position targets, in ``position``          |
| /tf              | foxglove.FrameTransforms | world -> pelvis (the base pose of ``observation.privileged``), |
|                  |                          | pelvis -> torso_link -> depth_camera (forward kinematics)     |
| /odom            | foxglove.Odometry        | the same pose, with ``lin_vel_b`` / ``ang_vel_b`` (body frame) |
| /depth           | foxglove.RawImage        | 16UC1 millimetres (0 = invalid), when the held frame changes  |
| /depth/camera_info | foxglove.CameraCalibration | its pinhole intrinsics (frame ``depth_camera``), with each image |
| /target          | foxglove.Point3InFrame   | ``target_w`` in the world frame, when it changes               |
| /scene           | foxglove.SceneUpdate     | obstacle boxes and cylinders + the target, once at the start  |
| /step            | dwmp.Step                | frame index, reward, return so far, done, success              |

Joint states use Foxglove's own ``JointStates`` schema (one named joint per entry) rather than a
transform per link: the wire format holds joint angles, not link poses. ``dwmp.Step`` is the only
schema of our own (Foxglove has no scalar type; its Plot panel plots any numeric field):

    message Step { google.protobuf.Timestamp timestamp = 1; uint32 frame_index = 2; double reward = 3;
                   double episode_return = 4; bool done = 5; bool success = 6; }

Depth Foxglove can place: the image's ``frame_id`` is ``depth_camera``, an optical frame (x right,
y down, z forward, as Foxglove and ROS expect), reached from ``world`` through the recorded pelvis
pose, the pelvis -> torso_link transform of forward kinematics (the waist joints move the torso)
and the camera's fixed mount on the torso (``sim.robot.CAMERA_POS``, ``camera_quat`` turned from
MuJoCo's camera axes, x right, y up, z back, to the optical ones). ``/depth/camera_info`` carries
the same ``frame_id`` and :class:`~dwmp_data.sim.depth.DepthConfig`'s intrinsics (datasets store
no field of view; ``dwmp collect`` always uses the default); in the 3D panel pick it as the
image's calibration. Each schema is registered once, however many topics use it.

The scene comes from the obstacle primitives stored in every frame (``observation.privileged``):
boxes as cubes (size = 2 × half extents), cylinders (axis along the obstacle's y) as Foxglove
cylinders, whose axis is z, turned by 90° about x. A metadata record ``dwmp.episode`` carries the
episode's metadata; ``dwmp.import_map`` the topic map (:data:`IMPORT_MAP`) with which ``dwmp
import-mcap`` reads the file back when no ``--map`` is given.
"""

from __future__ import annotations

import functools
import os
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np
from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
from foxglove_schemas_protobuf.Color_pb2 import Color
from foxglove_schemas_protobuf.CubePrimitive_pb2 import CubePrimitive
from foxglove_schemas_protobuf.CylinderPrimitive_pb2 import CylinderPrimitive
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.JointState_pb2 import JointState
from foxglove_schemas_protobuf.JointStates_pb2 import JointStates
from foxglove_schemas_protobuf.Odometry_pb2 import Odometry
from foxglove_schemas_protobuf.Point3_pb2 import Point3
from foxglove_schemas_protobuf.Point3InFrame_pb2 import Point3InFrame
from foxglove_schemas_protobuf.Pose_pb2 import Pose
from foxglove_schemas_protobuf.Quaternion_pb2 import Quaternion
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from foxglove_schemas_protobuf.SceneEntity_pb2 import SceneEntity
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from foxglove_schemas_protobuf.SpherePrimitive_pb2 import SpherePrimitive
from foxglove_schemas_protobuf.Vector3_pb2 import Vector3
from google.protobuf.timestamp_pb2 import Timestamp
from mcap.well_known import MessageEncoding
from mcap.writer import Writer as McapWriter
from mcap_protobuf.schema import register_schema

from dwmp_data.episodes import EpisodeData, EpisodeMeta
from dwmp_data.errors import ExistsError, UsageError
from dwmp_data.mcap_io import geometry as geo
from dwmp_data.mcap_io.topic_map import FILE_MAP_RECORD
from dwmp_data.sampler import read_dataset_episode  # noqa: F401  (re-exported: export-mcap reads through it)
from dwmp_data.sim.depth import DepthConfig
from dwmp_data.sim.robot import CAMERA_POS, camera_quat, replay_kinematics
from dwmp_data.sim.scenes import primitive_quat, primitives_from_privileged
from dwmp_data.spec import CONTROL_HZ, JOINT_NAMES, PRIVILEGED, STATE

PERIOD_NS = 1_000_000_000 // CONTROL_HZ
WORLD, BASE, TORSO, CAMERA = "world", "pelvis", "torso_link", "depth_camera"
DEPTH_TOPIC, CALIBRATION_TOPIC = "/depth", "/depth/camera_info"
#: How ``dwmp import-mcap`` reads this file back (stored in it as :data:`FILE_MAP_RECORD`): no IMU
#: is exported, so the base orientation and rates come from ``/odom`` (the simulator's own).
IMPORT_MAP = f"""\
topics:
  joint_states: /joint_states
  command: /joint_targets
  odometry: /odom
  imu: null
  depth: {DEPTH_TOPIC}
  camera_info: {CALIBRATION_TOPIC}
  target: /target
odometry_twist_frame: child
target_frame: world
"""
#: MuJoCo camera axes (x right, y up, z back) -> optical axes (x right, y down, z forward): 180° about x.
OPTICAL_IN_MUJOCO = np.array([0.0, 1.0, 0.0, 0.0])
OBSTACLE_RGBA = (0.85, 0.45, 0.2, 0.85)
TARGET_RGBA = (0.2, 0.8, 0.3, 0.9)
TARGET_DIAMETER = 0.15


def _vec(v) -> Vector3:
    return Vector3(x=float(v[0]), y=float(v[1]), z=float(v[2]))


def _quat(q) -> Quaternion:
    return Quaternion(w=float(q[0]), x=float(q[1]), y=float(q[2]), z=float(q[3]))


def _pose(p, q) -> Pose:
    return Pose(position=_vec(p), orientation=_quat(q))


def _stamp(t_ns: int) -> Timestamp:
    return Timestamp(seconds=t_ns // 1_000_000_000, nanos=t_ns % 1_000_000_000)


def _joints(ts: Timestamp, pos, vel=None) -> JointStates:
    if vel is None:
        return JointStates(timestamp=ts, joints=[JointState(name=n, position=float(p)) for n, p in zip(JOINT_NAMES, pos)])
    return JointStates(
        timestamp=ts, joints=[JointState(name=n, position=float(p), velocity=float(v)) for n, p, v in zip(JOINT_NAMES, pos, vel)]
    )


def _rgba(c) -> Color:
    return Color(r=c[0], g=c[1], b=c[2], a=c[3])


class ProtoWriter:
    """MCAP protobuf writer that registers each schema once: ``mcap_protobuf``'s own writer registers
    one per topic, so two topics of one type (``/joint_states``, ``/joint_targets``) held it twice."""

    def __init__(self, f):
        self._w = McapWriter(f)
        self._w.start(profile="", library="dwmp")
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}

    def write(self, topic: str, msg, t_ns: int) -> None:
        if topic not in self._channels:
            name = type(msg).DESCRIPTOR.full_name
            if name not in self._schemas:
                self._schemas[name] = register_schema(self._w, type(msg))
            self._channels[topic] = self._w.register_channel(topic, MessageEncoding.Protobuf, self._schemas[name])
        self._w.add_message(self._channels[topic], log_time=t_ns, data=msg.SerializeToString(), publish_time=t_ns)

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        self._w.add_metadata(name, data)

    def finish(self) -> None:
        self._w.finish()


def _mat_to_quat(mats: np.ndarray) -> np.ndarray:
    """(T, 3, 3) rotation matrices -> (T, 4) quaternions w, x, y, z (MuJoCo's own conversion)."""
    out = np.empty((len(mats), 4))
    for i, m in enumerate(mats):
        mujoco.mju_mat2Quat(out[i], np.ascontiguousarray(m, np.float64).reshape(-1))
    return out


@dataclass(frozen=True)
class CameraChain:
    """The transforms from the pelvis to the depth camera's optical frame, per frame."""

    torso_pos_p: np.ndarray  # (T, 3) torso_link origin in the pelvis frame
    torso_quat_p: np.ndarray  # (T, 4) its orientation in the pelvis frame (w, x, y, z)
    camera_pos_t: np.ndarray  # (3,) the camera's fixed mount on torso_link
    camera_quat_t: np.ndarray  # (4,) the optical frame's orientation in the torso frame


def camera_chain(ep: EpisodeData) -> CameraChain:
    """Forward kinematics of the recorded pose (as the Rerun inspection does) gives the camera in the
    world; the torso follows from the camera's fixed mount, and pelvis -> torso from both poses."""
    base_p = PRIVILEGED.get(ep.privileged, "base_pos_w").astype(np.float64)
    base_q = PRIVILEGED.get(ep.privileged, "base_quat_w").astype(np.float64)
    kin = replay_kinematics(base_p, base_q, STATE.get(ep.state, "joint_pos").astype(np.float64))
    mount = geo.to_matrix(camera_quat())  # MuJoCo camera axes in the torso frame
    r_wt = kin.camera_mat @ mount.T
    p_wt = kin.camera_pos - r_wt @ np.asarray(CAMERA_POS)
    r_wp = geo.to_matrix(base_q)
    r_pt = np.swapaxes(r_wp, -1, -2) @ r_wt
    p_pt = np.einsum("tji,tj->ti", r_wp, p_wt - base_p)
    return CameraChain(
        p_pt, _mat_to_quat(r_pt), np.asarray(CAMERA_POS, np.float64), geo.multiply(camera_quat(), OPTICAL_IN_MUJOCO)
    )


def calibration(cfg: DepthConfig, ts: Timestamp) -> CameraCalibration:
    """``cfg``'s pinhole (:attr:`DepthConfig.camera`, ROS conventions) as Foxglove's calibration of
    the depth camera's optical frame: no distortion, P = [K | 0]."""
    k = cfg.camera.k
    return CameraCalibration(
        timestamp=ts,
        frame_id=CAMERA,
        width=cfg.width,
        height=cfg.height,
        distortion_model="plumb_bob",
        D=[0.0] * 5,
        K=k.reshape(-1).tolist(),
        R=np.eye(3).reshape(-1).tolist(),
        P=np.hstack([k, np.zeros((3, 1))]).reshape(-1).tolist(),
    )


def _transform(ts: Timestamp, parent: str, child: str, p, q) -> FrameTransform:
    return FrameTransform(timestamp=ts, parent_frame_id=parent, child_frame_id=child, translation=_vec(p), rotation=_quat(q))


@functools.cache
def step_message_class():
    """``dwmp.Step``, built at run time from its descriptor (no generated code to keep in sync)."""
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    pool = descriptor_pool.Default()
    try:
        desc = pool.FindMessageTypeByName("dwmp.Step")
    except KeyError:
        F = descriptor_pb2.FieldDescriptorProto
        fdp = descriptor_pb2.FileDescriptorProto(
            name="dwmp/step.proto", package="dwmp", syntax="proto3", dependency=["google/protobuf/timestamp.proto"]
        )
        msg = fdp.message_type.add(name="Step")
        for number, (name, typ) in enumerate(
            [
                ("timestamp", F.TYPE_MESSAGE),
                ("frame_index", F.TYPE_UINT32),
                ("reward", F.TYPE_DOUBLE),
                ("episode_return", F.TYPE_DOUBLE),
                ("done", F.TYPE_BOOL),
                ("success", F.TYPE_BOOL),
            ],
            start=1,
        ):
            f = msg.field.add(name=name, number=number, type=typ, label=F.LABEL_OPTIONAL)
            if typ == F.TYPE_MESSAGE:
                f.type_name = ".google.protobuf.Timestamp"
        pool.Add(fdp)
        desc = pool.FindMessageTypeByName("dwmp.Step")
    return message_factory.GetMessageClass(desc)


def default_start_ns(meta: EpisodeMeta) -> int:
    """Imported real episodes keep their logged time (the importer stores the first frame's ms in
    ``seed``); simulated ones start at 0."""
    return int(meta.seed) * 1_000_000 if meta.phase == "real" and meta.seed and meta.seed > 0 else 0


@dataclass
class ExportSummary:
    path: Path
    frames: int
    messages: dict[str, int]
    bytes: int


def export_episode(
    ep: EpisodeData, out: Path | str, force: bool = False, start_ns: int | None = None, source: str = ""
) -> ExportSummary:
    """Write ``ep`` as an MCAP file; refuses an existing ``out`` unless ``force``. Written to a
    temporary name first, so a failed export leaves no half file."""
    out = Path(out)
    if out.is_dir():
        raise UsageError(f"--out {out} is a directory; give a file name such as ep.mcap")
    if out.exists() and not force:
        raise ExistsError(f"{out} already exists; pass --force to overwrite it")
    T = len(ep)
    t0 = default_start_ns(ep.meta) if start_ns is None else int(start_ns)
    Step = step_message_class()

    q_pos, q_vel = STATE.get(ep.state, "joint_pos"), STATE.get(ep.state, "joint_vel")
    lin, ang = STATE.get(ep.state, "lin_vel_b"), STATE.get(ep.state, "ang_vel_b")
    base_p, base_q = PRIVILEGED.get(ep.privileged, "base_pos_w"), PRIVILEGED.get(ep.privileged, "base_quat_w")
    target_w = PRIVILEGED.get(ep.privileged, "target_w")
    ret = np.cumsum(ep.reward.astype(np.float64))
    chain = camera_chain(ep)
    cfg = DepthConfig(height=ep.depth_mm.shape[1], width=ep.depth_mm.shape[2])
    counts: dict[str, int] = {}
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.{os.getpid()}.part")
    try:
        with open(tmp, "wb") as f:
            w = ProtoWriter(f)

            def put(topic: str, msg, t_ns: int) -> None:
                w.write(topic, msg, t_ns)
                counts[topic] = counts.get(topic, 0) + 1

            w.add_metadata("dwmp.episode", {k: str(v) for k, v in {**vars(ep.meta), "source": source}.items()})
            w.add_metadata(FILE_MAP_RECORD, {"yaml": IMPORT_MAP})
            ts0 = _stamp(t0)
            put("/scene", SceneUpdate(entities=scene_entities(ep, ts0)), t0)
            for t in range(T):
                t_ns = t0 + t * PERIOD_NS
                ts = _stamp(t_ns)
                put("/joint_states", _joints(ts, q_pos[t], q_vel[t]), t_ns)
                put("/joint_targets", _joints(ts, ep.action[t]), t_ns)
                tf = [
                    _transform(ts, WORLD, BASE, base_p[t], base_q[t]),
                    _transform(ts, BASE, TORSO, chain.torso_pos_p[t], chain.torso_quat_p[t]),
                    _transform(ts, TORSO, CAMERA, chain.camera_pos_t, chain.camera_quat_t),
                ]
                put("/tf", FrameTransforms(transforms=tf), t_ns)
                put(
                    "/odom",
                    Odometry(
                        timestamp=ts,
                        frame_id=WORLD,
                        body_frame_id=BASE,
                        pose=_pose(base_p[t], base_q[t]),
                        linear_velocity=_vec(lin[t]),
                        angular_velocity=_vec(ang[t]),
                    ),
                    t_ns,
                )
                if t == 0 or not np.array_equal(ep.depth_mm[t], ep.depth_mm[t - 1]):
                    d = np.ascontiguousarray(ep.depth_mm[t], dtype="<u2")
                    put(CALIBRATION_TOPIC, calibration(cfg, ts), t_ns)
                    put(
                        DEPTH_TOPIC,
                        RawImage(
                            timestamp=ts,
                            frame_id=CAMERA,
                            width=d.shape[1],
                            height=d.shape[0],
                            encoding="16UC1",
                            step=d.strides[0],
                            data=d.tobytes(),
                        ),
                        t_ns,
                    )
                if t == 0 or not np.array_equal(target_w[t], target_w[t - 1]):
                    put(
                        "/target",
                        Point3InFrame(
                            timestamp=ts,
                            frame_id=WORLD,
                            point=Point3(x=float(target_w[t, 0]), y=float(target_w[t, 1]), z=float(target_w[t, 2])),
                        ),
                        t_ns,
                    )
                put(
                    "/step",
                    Step(
                        timestamp=ts,
                        frame_index=t,
                        reward=float(ep.reward[t]),
                        episode_return=float(ret[t]),
                        done=bool(ep.done[t]),
                        success=bool(ep.success[t]),
                    ),
                    t_ns,
                )
            w.finish()
        tmp.replace(out)
    finally:
        tmp.unlink(missing_ok=True)
    return ExportSummary(out, T, counts, out.stat().st_size)


def scene_entities(ep: EpisodeData, ts: Timestamp) -> list[SceneEntity]:
    """One entity per stored obstacle primitive, plus the target (first frame; scenes are static)."""
    color = _rgba(OBSTACLE_RGBA)
    entities = []
    for i, p in enumerate(primitives_from_privileged(ep.privileged[0])):
        pose, half = _pose(p["pos"], primitive_quat(p)), p["size"]
        ent = SceneEntity(timestamp=ts, frame_id=WORLD, id=f"obstacle{i}", metadata=[])
        if p["kind"] == "box":
            ent.cubes.append(CubePrimitive(pose=pose, size=_vec(2 * np.asarray(half)), color=color))
        else:  # cylinder: radius sx, half length sy along the obstacle's y
            ent.cylinders.append(
                CylinderPrimitive(
                    pose=pose, size=_vec([2 * half[0], 2 * half[0], 2 * half[1]]), bottom_scale=1.0, top_scale=1.0, color=color
                )
            )
        entities.append(ent)
    tw = PRIVILEGED.get(ep.privileged[0], "target_w").astype(np.float64)
    tgt = SceneEntity(timestamp=ts, frame_id=WORLD, id="target")
    tgt.spheres.append(
        SpherePrimitive(pose=_pose(tw, [1.0, 0.0, 0.0, 0.0]), size=_vec([TARGET_DIAMETER] * 3), color=_rgba(TARGET_RGBA))
    )
    entities.append(tgt)
    return entities
