"""The standard ROS 2 message definitions dwmp reads, and a small writer of real ROS 2 MCAP logs.

An MCAP file of the ``ros2`` profile stores each topic's type as ``ros2msg`` text: the type's own
fields followed by every nested type, each after a ``====`` line and ``MSG: pkg/Name`` (what
``ros2 bag record`` writes). :data:`MSGDEFS` holds that text for the types the importer accepts;
:class:`Ros2LogWriter` writes CDR messages through ``mcap_ros2.writer.Writer`` so that tests and
benchmarks exercise the importer on the same bytes a robot's recorder produces.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from pathlib import Path
from typing import IO

import numpy as np

from dwmp_data.camera import Pinhole

#: Fields of each message type (interface definitions of ROS 2 common_interfaces, comments dropped).
FIELDS: dict[str, str] = {
    "builtin_interfaces/Time": "int32 sec\nuint32 nanosec",
    "std_msgs/Header": "builtin_interfaces/Time stamp\nstring frame_id",
    "geometry_msgs/Vector3": "float64 x\nfloat64 y\nfloat64 z",
    "geometry_msgs/Point": "float64 x\nfloat64 y\nfloat64 z",
    "geometry_msgs/Quaternion": "float64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1",
    "geometry_msgs/Pose": "geometry_msgs/Point position\ngeometry_msgs/Quaternion orientation",
    "geometry_msgs/PoseWithCovariance": "geometry_msgs/Pose pose\nfloat64[36] covariance",
    "geometry_msgs/Twist": "geometry_msgs/Vector3 linear\ngeometry_msgs/Vector3 angular",
    "geometry_msgs/TwistWithCovariance": "geometry_msgs/Twist twist\nfloat64[36] covariance",
    "geometry_msgs/PointStamped": "std_msgs/Header header\ngeometry_msgs/Point point",
    "sensor_msgs/JointState": "std_msgs/Header header\nstring[] name\nfloat64[] position\nfloat64[] velocity\nfloat64[] effort",
    "sensor_msgs/Imu": (
        "std_msgs/Header header\ngeometry_msgs/Quaternion orientation\nfloat64[9] orientation_covariance\n"
        "geometry_msgs/Vector3 angular_velocity\nfloat64[9] angular_velocity_covariance\n"
        "geometry_msgs/Vector3 linear_acceleration\nfloat64[9] linear_acceleration_covariance"
    ),
    "sensor_msgs/Image": (
        "std_msgs/Header header\nuint32 height\nuint32 width\nstring encoding\nuint8 is_bigendian\nuint32 step\nuint8[] data"
    ),
    "sensor_msgs/RegionOfInterest": "uint32 x_offset\nuint32 y_offset\nuint32 height\nuint32 width\nbool do_rectify",
    "sensor_msgs/CameraInfo": (
        "std_msgs/Header header\nuint32 height\nuint32 width\nstring distortion_model\nfloat64[] d\nfloat64[9] k\n"
        "float64[9] r\nfloat64[12] p\nuint32 binning_x\nuint32 binning_y\nsensor_msgs/RegionOfInterest roi"
    ),
    "nav_msgs/Odometry": (
        "std_msgs/Header header\nstring child_frame_id\ngeometry_msgs/PoseWithCovariance pose\n"
        "geometry_msgs/TwistWithCovariance twist"
    ),
}
SEPARATOR = "=" * 80


def _dependencies(name: str, out: list[str]) -> list[str]:
    for dep in re.findall(r"^(\w+/\w+)(?:\[\d*\])? ", FIELDS[name], flags=re.MULTILINE):
        if dep not in out:
            out.append(dep)
            _dependencies(dep, out)
    return out


def msgdef(name: str) -> str:
    """The concatenated ``ros2msg`` schema text of ``pkg/Name``, as ``ros2 bag record`` stores it."""
    parts = [FIELDS[name]] + [f"{SEPARATOR}\nMSG: {dep}\n{FIELDS[dep]}" for dep in _dependencies(name, [])]
    return "\n".join(parts) + "\n"


#: Schema name (``pkg/msg/Name``, as rosbag2 writes it) -> schema text.
MSGDEFS: dict[str, str] = {
    f"{n.split('/')[0]}/msg/{n.split('/')[1]}": msgdef(n)
    for n in (
        "sensor_msgs/JointState",
        "sensor_msgs/Imu",
        "sensor_msgs/Image",
        "nav_msgs/Odometry",
        "geometry_msgs/PointStamped",
        "sensor_msgs/CameraInfo",
    )
}


def _header(t_ns: int, frame_id: str) -> dict:
    return {"stamp": {"sec": int(t_ns) // 1_000_000_000, "nanosec": int(t_ns) % 1_000_000_000}, "frame_id": frame_id}


def _xyz(v) -> dict:
    return {"x": float(v[0]), "y": float(v[1]), "z": float(v[2])}


def _quat_xyzw(q_wxyz) -> dict:
    return {"x": float(q_wxyz[1]), "y": float(q_wxyz[2]), "z": float(q_wxyz[3]), "w": float(q_wxyz[0])}


class Ros2LogWriter:
    """Write a ROS 2 MCAP log (CDR messages, ``ros2msg`` schemas) one message at a time.

    Times are integer nanoseconds since the UNIX epoch; ``log_time`` defaults to the header stamp
    (a recorder on the robot itself). Quaternions are given w, x, y, z and stored as ROS orders them.
    """

    def __init__(self, output: str | Path | IO[bytes], chunk_size: int = 1024 * 1024):
        from mcap_ros2.writer import Writer

        self._file = open(output, "wb") if isinstance(output, (str, Path)) else None  # noqa: SIM115 (closed in close())
        self._writer = Writer(self._file or output, chunk_size=chunk_size)
        self._schemas = {}

    def _schema(self, name: str):
        if name not in self._schemas:
            self._schemas[name] = self._writer.register_msgdef(name, MSGDEFS[name])
        return self._schemas[name]

    def write(self, topic: str, type_name: str, msg: dict, t_ns: int, log_time: int | None = None) -> None:
        self._writer.write_message(topic, self._schema(type_name), msg, log_time=int(t_ns if log_time is None else log_time))

    def joint_state(self, topic: str, t_ns: int, names: Sequence[str], position, velocity=(), effort=(), **kw) -> None:
        self.write(
            topic,
            "sensor_msgs/msg/JointState",
            {
                "header": _header(t_ns, ""),
                "name": list(names),
                "position": [float(x) for x in position],
                "velocity": [float(x) for x in velocity],
                "effort": [float(x) for x in effort],
            },
            t_ns,
            **kw,
        )

    def imu(
        self,
        topic: str,
        t_ns: int,
        quat_wxyz,
        ang_vel,
        lin_acc=(0.0, 0.0, 9.81),
        frame_id: str = "imu_link",
        has_orientation: bool = True,
        **kw,
    ) -> None:
        cov = [0.0] * 9 if has_orientation else [-1.0] + [0.0] * 8  # sensor_msgs: cov[0] = -1 means "no orientation"
        self.write(
            topic,
            "sensor_msgs/msg/Imu",
            {
                "header": _header(t_ns, frame_id),
                "orientation": _quat_xyzw(quat_wxyz),
                "orientation_covariance": cov,
                "angular_velocity": _xyz(ang_vel),
                "angular_velocity_covariance": [0.0] * 9,
                "linear_acceleration": _xyz(lin_acc),
                "linear_acceleration_covariance": [0.0] * 9,
            },
            t_ns,
            **kw,
        )

    def odometry(
        self,
        topic: str,
        t_ns: int,
        pos,
        quat_wxyz,
        lin_vel,
        ang_vel,
        frame_id: str = "odom",
        child_frame_id: str = "pelvis",
        **kw,
    ) -> None:
        self.write(
            topic,
            "nav_msgs/msg/Odometry",
            {
                "header": _header(t_ns, frame_id),
                "child_frame_id": child_frame_id,
                "pose": {"pose": {"position": _xyz(pos), "orientation": _quat_xyzw(quat_wxyz)}, "covariance": [0.0] * 36},
                "twist": {"twist": {"linear": _xyz(lin_vel), "angular": _xyz(ang_vel)}, "covariance": [0.0] * 36},
            },
            t_ns,
            **kw,
        )

    def image(
        self, topic: str, t_ns: int, image: np.ndarray, encoding: str | None = None, frame_id: str = "depth_camera", **kw
    ) -> None:
        """A depth image: uint16 -> ``16UC1`` (mm), float32 -> ``32FC1`` (m), unless ``encoding`` says otherwise."""
        img = np.ascontiguousarray(image)
        assert img.ndim == 2, f"image must be (H, W), got {img.shape}"
        enc = encoding or {np.dtype(np.uint16): "16UC1", np.dtype(np.float32): "32FC1"}[img.dtype]
        self.write(
            topic,
            "sensor_msgs/msg/Image",
            {
                "header": _header(t_ns, frame_id),
                "height": img.shape[0],
                "width": img.shape[1],
                "encoding": enc,
                "is_bigendian": int(img.dtype.byteorder == ">"),
                "step": img.strides[0],
                "data": img.tobytes(),
            },
            t_ns,
            **kw,
        )

    def camera_info(
        self, topic: str, t_ns: int, camera: Pinhole, frame_id: str = "depth_camera", distortion=(0.0,) * 5, **kw
    ) -> None:
        """A pinhole calibration (rectified unless ``distortion``), what a camera driver sends beside each image."""
        k = camera.k.reshape(-1).tolist()
        msg = {
            "header": _header(t_ns, frame_id),
            "height": camera.height,
            "width": camera.width,
            "distortion_model": "plumb_bob",
            "d": list(distortion),
            "k": k,
            "r": [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
            "p": k[:3] + [0.0] + k[3:6] + [0.0] + k[6:] + [0.0],
            "binning_x": 0,
            "binning_y": 0,
            "roi": {"x_offset": 0, "y_offset": 0, "height": 0, "width": 0, "do_rectify": False},
        }
        self.write(topic, "sensor_msgs/msg/CameraInfo", msg, t_ns, **kw)

    def point(self, topic: str, t_ns: int, xyz, frame_id: str = "odom", **kw) -> None:
        self.write(topic, "geometry_msgs/msg/PointStamped", {"header": _header(t_ns, frame_id), "point": _xyz(xyz)}, t_ns, **kw)

    def close(self) -> None:
        self._writer.finish()
        if self._file is not None:
            self._file.close()

    def __enter__(self) -> Ros2LogWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
