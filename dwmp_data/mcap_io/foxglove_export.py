"""Dataset episodes -> MCAP with protobuf messages in Foxglove schemas (viewable in Foxglove and Rerun).

Every message's log time equals its timestamp, on the episode's 50 Hz clock (a simulated episode
starts at 0, an imported real one at its logged time). Topics:

| topic            | schema                   | content                                                      |
|------------------|--------------------------|--------------------------------------------------------------|
| /joint_states    | foxglove.JointStates     | ``joint_pos`` / ``joint_vel`` per G1 joint (rad, rad/s)        |
| /joint_targets   | foxglove.JointStates     | ``action``: the PD position targets, in ``position``          |
| /tf              | foxglove.FrameTransforms | world -> pelvis, the base pose of ``observation.privileged``  |
| /odom            | foxglove.Odometry        | the same pose, with ``lin_vel_b`` / ``ang_vel_b`` (body frame) |
| /depth           | foxglove.RawImage        | 16UC1 millimetres (0 = invalid), when the held frame changes  |
| /target          | foxglove.Point3InFrame   | ``target_w`` in the world frame, when it changes               |
| /scene           | foxglove.SceneUpdate     | obstacle boxes and cylinders + the target, once at the start  |
| /step            | dwmp.Step                | frame index, reward, return so far, done, success              |

Joint states use Foxglove's own ``JointStates`` schema (one named joint per entry) rather than a
transform per link: the wire format holds joint angles, not link poses. ``dwmp.Step`` is the only
schema of our own (Foxglove has no scalar type; its Plot panel plots any numeric field):

    message Step { google.protobuf.Timestamp timestamp = 1; uint32 frame_index = 2; double reward = 3;
                   double episode_return = 4; bool done = 5; bool success = 6; }

The scene comes from the obstacle primitives stored in every frame (``observation.privileged``):
boxes as cubes (size = 2 × half extents), cylinders (axis along the obstacle's y) as Foxglove
cylinders, whose axis is z, turned by 90° about x. A metadata record ``dwmp.episode`` carries the
episode's metadata. ``dwmp import-mcap`` reads these topics back (see tests for the map).
"""

from __future__ import annotations

import functools
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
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
from mcap_protobuf.writer import Writer

from dwmp_data.episodes import EpisodeData, EpisodeMeta
from dwmp_data.errors import ExistsError, UsageError
from dwmp_data.sampler import read_dataset_episode  # noqa: F401  (re-exported: export-mcap reads through it)
from dwmp_data.sim.scenes import primitive_quat, primitives_from_privileged
from dwmp_data.spec import CONTROL_HZ, JOINT_NAMES, PRIVILEGED, STATE

PERIOD_NS = 1_000_000_000 // CONTROL_HZ
WORLD, BASE, CAMERA = "world", "pelvis", "depth_camera"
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
    counts: dict[str, int] = {}
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.{os.getpid()}.part")
    try:
        with open(tmp, "wb") as f:
            w = Writer(f)

            def put(topic: str, msg, t_ns: int) -> None:
                w.write_message(topic, msg, log_time=t_ns, publish_time=t_ns)
                counts[topic] = counts.get(topic, 0) + 1

            w.add_metadata("dwmp.episode", {k: str(v) for k, v in {**vars(ep.meta), "source": source}.items()})
            ts0 = _stamp(t0)
            put("/scene", SceneUpdate(entities=scene_entities(ep, ts0)), t0)
            for t in range(T):
                t_ns = t0 + t * PERIOD_NS
                ts = _stamp(t_ns)
                put("/joint_states", _joints(ts, q_pos[t], q_vel[t]), t_ns)
                put("/joint_targets", _joints(ts, ep.action[t]), t_ns)
                put(
                    "/tf",
                    FrameTransforms(
                        transforms=[
                            FrameTransform(
                                timestamp=ts,
                                parent_frame_id=WORLD,
                                child_frame_id=BASE,
                                translation=_vec(base_p[t]),
                                rotation=_quat(base_q[t]),
                            )
                        ]
                    ),
                    t_ns,
                )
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
                    put(
                        "/depth",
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
