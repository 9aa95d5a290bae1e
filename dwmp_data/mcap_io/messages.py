"""Log messages -> numbers: the stamp of a raw message and what each role needs from it.

Every channel is decoded with the mcap libraries' own decoders (``mcap_ros2`` for cdr/ros2msg,
``mcap_protobuf`` for protobuf). Two fast paths keep a 500 Hz log cheap, both learned from and
checked against those decoders, never assumed:

- stamps: ``header.stamp`` is read from the first 12 CDR bytes (4 bytes of encapsulation, int32
  sec, uint32 nanosec) for types whose first field is a ``std_msgs/Header``; each channel's first
  message is fully decoded and must agree, else the channel is decoded message by message.
- float64 runs of the high-rate types (JointState positions/velocities, the Imu and Odometry
  doubles): on a reference message decoded by ``mcap_ros2``, dwmp finds where each run's bytes
  sit and reads later messages at those offsets, but only while the message has the reference's
  length and every other byte up to the runs (encapsulation, frame id, joint names, array
  counts) is identical; otherwise it decodes in full and takes that message as the new reference.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable

import numpy as np
from mcap.records import Channel, Schema

from dwmp_data.errors import DatasetError
from dwmp_data.mcap_io.topic_map import TopicMap, schema_key
from dwmp_data.spec import DEPTH_FAR, NUM_JOINTS

FAR_MM = int(round(DEPTH_FAR * 1000))
CDR_DATA = 4  # CDR payload starts after the 4-byte encapsulation header
STAMP_END = CDR_DATA + 8


# ------------------------------------------------------------------ stamps
def ros_stamp(m) -> int:
    return m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec


def pb_stamp(m) -> int:
    return m.timestamp.seconds * 1_000_000_000 + m.timestamp.nanos


def cdr_stamp(data: bytes) -> int:
    """header.stamp straight from CDR bytes (little endian unless the encapsulation says big)."""
    sec, nsec = struct.unpack_from("<iI" if data[1] & 1 else ">iI", data, CDR_DATA)
    return sec * 1_000_000_000 + nsec


def starts_with_header(schema: Schema) -> bool:
    for line in schema.data.decode(errors="replace").splitlines():
        line = line.split("#", 1)[0].strip()
        if line:
            return line.split()[0] in ("std_msgs/Header", "Header", "std_msgs/msg/Header")
    return False


# ------------------------------------------------------------------ what each role needs
class JointIndexer:
    """Log joint order -> dataset order, cached per distinct name list; a mismatch says which names."""

    def __init__(self, joints: tuple[str, ...], topic: str):
        self.joints, self.topic, self._cache = joints, topic, {}

    def __call__(self, names) -> np.ndarray:
        key = tuple(names)
        idx = self._cache.get(key)
        if idx is None:
            where = {n: i for i, n in enumerate(key)}
            missing = [n for n in self.joints if n not in where]
            if missing:
                extra = [n for n in key if n not in set(self.joints)]
                raise DatasetError(
                    f"joint names on {self.topic} do not match the map: {len(missing)} missing "
                    f"({', '.join(missing[:6])}{', ...' if len(missing) > 6 else ''}); the log names "
                    f"{', '.join(extra[:6]) or 'no others'}{', ...' if len(extra) > 6 else ''}. "
                    "Give the log's names under `joints:` in --map"
                )
            idx = self._cache[key] = np.array([where[n] for n in self.joints])
        return idx

    def values(self, names, pos, vel) -> np.ndarray:
        """[positions, velocities] in dataset order; velocities NaN when the message has none."""
        idx = self(names)
        pos = np.asarray(pos, np.float64)
        if len(pos) != len(names):
            raise DatasetError(f"{self.topic}: {len(names)} joint names but {len(pos)} positions")
        vel = np.asarray(vel, np.float64) if len(vel) == len(names) else np.full(len(names), np.nan)
        return np.concatenate([pos[idx], vel[idx]])


def depth_image_mm(height: int, width: int, encoding: str, bigendian: bool, step: int, data: bytes, topic: str) -> np.ndarray:
    """A depth image message's pixels as uint16 millimetres at its own size (0 = invalid)."""
    kinds = {"16uc1": "u2", "mono16": "u2", "32fc1": "f4"}
    if encoding.lower() not in kinds:
        raise DatasetError(f"{topic}: image encoding {encoding!r} is not a depth image; dwmp reads 16UC1 (mm) and 32FC1 (m)")
    dtype = np.dtype((">" if bigendian else "<") + kinds[encoding.lower()])
    if height < 1 or width < 1 or step < width * dtype.itemsize or len(data) < step * (height - 1) + width * dtype.itemsize:
        raise DatasetError(f"{topic}: image {width}x{height} step {step} does not fit its {len(data)} data bytes")
    img = np.ndarray((height, width), dtype=dtype, buffer=data, strides=(step, dtype.itemsize))
    if dtype.kind == "f":
        m = img.astype(np.float64)
        ok = np.isfinite(m) & (m > 0)
        img = np.where(ok, np.rint(np.minimum(np.where(ok, m, 0.0), DEPTH_FAR) * 1000), 0).astype(np.uint16)
    else:
        img = np.minimum(img, FAR_MM).astype(np.uint16)
    return np.ascontiguousarray(img)


def camera_values(width, height, k, d, model: str, binning: tuple[int, int], roi_wh: tuple[int, int], topic: str) -> np.ndarray:
    """A calibration message as (width, height, fx, fy, cx, cy); refuses what dwmp cannot reproject
    (distorted images: dwmp takes rectified depth, such as a driver's ``image_rect_raw``)."""
    if any(abs(float(x)) > 1e-9 for x in d):
        raise DatasetError(
            f"{topic}: the depth camera has distortion ({model}: {[round(float(x), 6) for x in d]}); dwmp reprojects "
            "rectified depth only: record the rectified image (image_rect_raw) and its camera_info"
        )
    if max(binning) > 1 or (roi_wh != (0, 0) and roi_wh != (width, height)):
        raise DatasetError(f"{topic}: binned or cropped calibrations (binning {binning}, roi {roi_wh}) are not supported")
    if len(k) != 9:
        raise DatasetError(f"{topic}: camera matrix k must hold 9 numbers, got {len(k)}")
    k = np.asarray(k, np.float64).reshape(3, 3)
    return np.array([width, height, k[0, 0], k[1, 1], k[0, 2], k[1, 2]], np.float64)


def _xyz(v) -> list[float]:
    return [v.x, v.y, v.z]


def _xyzw(q) -> list[float]:
    return [q.x, q.y, q.z, q.w]


def _wxyz(q) -> list[float]:
    return [q.w, q.x, q.y, q.z]


#: ROS 2 types with a fast path: decoded message -> (context, float64 runs in CDR order).
RUNS: dict[str, Callable] = {
    "sensor_msgs/JointState": lambda m: (tuple(m.name), [m.position, m.velocity]),
    "sensor_msgs/Imu": lambda m: (
        None,
        [
            _xyzw(m.orientation)
            + list(m.orientation_covariance)
            + _xyz(m.angular_velocity)
            + list(m.angular_velocity_covariance)
            + _xyz(m.linear_acceleration)
            + list(m.linear_acceleration_covariance)
        ],
    ),
    "nav_msgs/Odometry": lambda m: (
        None,
        [
            _xyz(m.pose.pose.position)
            + _xyzw(m.pose.pose.orientation)
            + list(m.pose.covariance)
            + _xyz(m.twist.twist.linear)
            + _xyz(m.twist.twist.angular)
            + list(m.twist.covariance)
        ],
    ),
}


def _imu(flat) -> np.ndarray:
    """(w, x, y, z, gyro) from Imu doubles; no orientation (covariance[0] = -1) gives NaN."""
    q = [flat[3], flat[0], flat[1], flat[2]] if flat[4] != -1 else [math.nan] * 4
    return np.array(q + list(flat[13:16]), np.float64)


def _odom(flat) -> np.ndarray:
    """(position, w x y z, linear, angular) from Odometry doubles."""
    f = np.asarray(flat, np.float64)
    return np.concatenate([f[0:3], f[[6, 3, 4, 5]], f[43:46], f[46:49]])


def role_values(role: str, key: str, topic: str, tm: TopicMap) -> tuple[Callable | None, Callable | None]:
    """(from runs, from a decoded message): how a role's numbers come out of a message type."""
    ix = JointIndexer(tm.joints, topic) if role in ("joint_states", "command") else None
    cut = (lambda v: v[:NUM_JOINTS]) if role == "command" else (lambda v: v)
    if key == "sensor_msgs/JointState":
        return (lambda names, runs: cut(ix.values(names, runs[0], runs[1]))), None
    if key == "foxglove.JointStates":
        return None, lambda m: cut(
            ix.values(
                [j.name for j in m.joints],
                [j.position for j in m.joints],
                [j.velocity if j.HasField("velocity") else math.nan for j in m.joints],
            )
        )
    if key == "sensor_msgs/Imu":
        return (lambda _, runs: _imu(runs[0])), None
    if key == "nav_msgs/Odometry":
        return (lambda _, runs: _odom(runs[0])), None
    if key == "foxglove.Odometry":
        return None, lambda m: np.array(
            _xyz(m.pose.position) + _wxyz(m.pose.orientation) + _xyz(m.linear_velocity) + _xyz(m.angular_velocity)
        )
    if key == "sensor_msgs/Image":
        return None, lambda m: depth_image_mm(m.height, m.width, m.encoding, bool(m.is_bigendian), m.step, m.data, topic)
    if key == "foxglove.RawImage":
        return None, lambda m: depth_image_mm(m.height, m.width, m.encoding, False, m.step, m.data, topic)
    if key == "sensor_msgs/CameraInfo":
        return None, lambda m: camera_values(
            m.width, m.height, m.k, m.d, m.distortion_model, (m.binning_x, m.binning_y), (m.roi.width, m.roi.height), topic
        )
    if key == "foxglove.CameraCalibration":
        return None, lambda m: camera_values(m.width, m.height, m.K, m.D, m.distortion_model, (0, 0), (0, 0), topic)
    if key in ("geometry_msgs/PointStamped", "foxglove.Point3InFrame"):
        return None, lambda m: np.array(_xyz(m.point))
    raise DatasetError(f"{topic}: no reader for {key} as {role}")


# ------------------------------------------------------------------ the float64 fast path
class CdrLayout:
    """Where a reference message's float64 runs sit; reads later messages of the same layout."""

    def __init__(self, data: bytes, runs: list):
        self.length = len(data)
        self.dtype = np.dtype("<f8" if data[1] & 1 else ">f8")
        self.segments: list[tuple[int, int]] = []  # (offset, count) per run; empty runs read as empty
        guards, pos = [(0, CDR_DATA)], STAMP_END
        for run in runs:
            if len(run) == 0:
                self.segments.append((pos, 0))
                continue
            found = data.find(np.asarray(run, self.dtype).tobytes(), pos)
            if found < 0:
                raise ValueError("run not found")
            guards.append((pos, found))
            self.segments.append((found, len(run)))
            pos = found + 8 * len(run)
        guards.append((pos, min(self.length, pos + 4)))  # the next array's count, if any
        self.guards = [(a, b, data[a:b]) for a, b in guards if b > a]

    @classmethod
    def learn(cls, data: bytes, runs: list) -> CdrLayout | None:
        try:
            layout = cls(data, runs)
        except ValueError:
            return None
        got = layout.read(data)
        want = [np.asarray(r, np.float64) for r in runs]
        ok = got is not None and len(got) == len(want) and all(g.tobytes() == w.tobytes() for g, w in zip(got, want))
        return layout if ok else None

    def read(self, data: bytes) -> list[np.ndarray] | None:
        if len(data) != self.length:
            return None
        for a, b, ref in self.guards:
            if data[a:b] != ref:
                return None
        return [np.frombuffer(data, self.dtype, n, off).astype(np.float64) for off, n in self.segments]


class ChannelReader:
    """One channel's raw messages -> (stamp, numbers), for one role."""

    def __init__(self, role: str, ch: Channel, schema: Schema, tm: TopicMap, fast: bool = True):
        self.topic, self.fast = ch.topic, fast
        self.key = schema_key(schema.name)
        self.decode = _decoder(ch, schema)
        self.from_runs, self.from_msg = role_values(role, self.key, ch.topic, tm)
        self.runs = RUNS.get(self.key) if self.from_runs else None
        self.stamp_of = pb_stamp if ch.message_encoding == "protobuf" else ros_stamp
        if tm.clock == "log":
            self.mode = "log"
        elif ch.message_encoding == "cdr" and starts_with_header(schema):
            self.mode = "cdr" if fast else "decode"  # "cdr" is confirmed on the first message
        elif ch.message_encoding == "cdr":
            raise DatasetError(f"{ch.topic} ({schema.name}) has no std_msgs/Header to align on; set `clock: log` in --map")
        else:
            self.mode = "decode"  # protobuf: the stamp needs the message
        self.layout: CdrLayout | None = None
        self.context = None
        self.seen = 0

    def first(self, data: bytes, log_time: int) -> tuple[int, object]:
        """Decode the first message in full: checks names and encodings, confirms the stamp path."""
        self.seen += 1
        msg = self.decode(data)
        if self.mode == "cdr" and cdr_stamp(data) != self.stamp_of(msg):
            self.mode = "decode"
        value = self._from_decoded(data, msg)
        return (log_time if self.mode == "log" else self.stamp_of(msg)), value

    def stamp(self, data: bytes, log_time: int) -> int | None:
        """The stamp without decoding, or None when this channel needs a full decode for it."""
        return log_time if self.mode == "log" else cdr_stamp(data) if self.mode == "cdr" else None

    def decode_stamped(self, data: bytes) -> tuple[int, object]:
        msg = self.decode(data)
        return self.stamp_of(msg), self._from_decoded(data, msg)

    def value(self, data: bytes):
        if self.layout is not None:
            runs = self.layout.read(data)
            if runs is not None:
                return self.from_runs(self.context, runs)
        return self._from_decoded(data, self.decode(data))

    def _from_decoded(self, data: bytes, msg):
        if self.runs is None:
            return self.from_msg(msg)
        self.context, runs = self.runs(msg)
        self.layout = CdrLayout.learn(data, runs) if self.fast else None
        return self.from_runs(self.context, runs)


def _decoder(ch: Channel, schema: Schema) -> Callable[[bytes], object]:
    from mcap_protobuf.decoder import DecoderFactory as ProtobufDecoders
    from mcap_ros2.decoder import DecoderFactory as Ros2Decoders

    factory = Ros2Decoders() if ch.message_encoding == "cdr" else ProtobufDecoders()
    try:
        raw = factory.decoder_for(ch.message_encoding, schema)
    except Exception as e:
        raise DatasetError(f"{ch.topic}: cannot parse its {schema.encoding} schema {schema.name!r} ({e})") from None
    if raw is None:
        raise DatasetError(f"{ch.topic}: no decoder for {ch.message_encoding} / {schema.encoding}")

    def decode(data: bytes):
        try:
            return raw(data)
        except Exception as e:
            raise DatasetError(f"{ch.topic}: a message does not decode as {schema.name} ({type(e).__name__}: {e})") from None

    return decode
