"""Robot logs (ROS 2 MCAP) -> dwmp episodes in the simulator's wire format, phase ``real``.

Clock and grid. Every stream is stamped with its messages' ``header.stamp`` (``clock: header``,
the sensor's time) or the recorder's log time (``clock: log``). Dataset frames sit on the absolute
50 Hz grid ``t = k · 20 ms`` (UNIX time), so logs of one robot line up frame for frame and an
exported episode re-imports onto the same instants.

Resampling, per frame time ``t``:
- joint states, IMU, odometry: linear interpolation between the two samples that bracket ``t``;
  orientations by slerp along the shorter arc (``q`` and ``-q`` are one rotation; ROS's x, y, z, w
  order is turned into the wire format's w, x, y, z). A JointState without velocities gets the
  slope of the bracketing positions. At 500 Hz input this is a 2 ms linear interpolant: no
  anti-alias filter is applied (the 50 Hz controller samples the same way).
- depth: zero-order hold at the camera's own rate (the latest image at or before ``t``), as the
  simulator holds its 10 Hz camera; 16UC1 is millimetres, 32FC1 metres (NaN/inf/<= 0 -> 0 =
  invalid); values beyond ``DEPTH_FAR`` read ``DEPTH_FAR`` (as a simulated ray that hits nothing).
  Every image is reprojected (:func:`~dwmp_data.camera.reproject_depth`) from its own camera into
  :data:`DATASET_CAMERA`, the simulator's: the camera from the map's ``depth_intrinsics``, else the
  log's camera_info (one calibration for the whole log, rectified), else, for images already at
  the dataset's size, the dataset camera itself (a recorded substitution); anything else is an
  error. The camera used is recorded in each episode (``import.depth_camera``).
- command (optional JointState of PD targets): zero-order hold. ``action[t]`` is the target in force
  at the end of step t (the latest command stamped before ``t + 20 ms``), ``prev_action[t]`` the one
  in force just before ``t``; before the first command both hold the measured joint positions.
  Without a command topic, ``action[t]`` is the *measured* joint position at ``t + 20 ms`` (the last
  frame repeats its own) and ``prev_action[t] = action[t-1]`` (``joint_pos[0]`` at the start).
- target (optional point): zero-order hold; in the odometry frame (``target_frame: world``) it is
  turned into the base heading frame with the base pose, as the simulator does; zeros until the
  first target.

Derived slots: ``gravity_b = Rᵀ(0, 0, -1)`` from the IMU orientation (else odometry); ``ang_vel_b``
from the IMU gyro (else odometry twist); ``lin_vel_b`` from the odometry twist (nav_msgs gives it in
the child = base frame; ``odometry_twist_frame: parent`` rotates it in), 0 without odometry. The IMU,
odometry and depth are required unless the map switches them off (null): a missing one is an error,
and every slot filled from another source or a constant (these, joint velocities from positions,
the action without a command, the target before the first one, the gait clock) is recorded in the
episode's ``settings`` (``import.substitutions``: slot -> source), never only printed. Not
logged, hence filled: ``gait_clock`` with the simulator's free-running 1 Hz clock from [0, π] at the
episode's first frame; reward 0, success false, done on the last frame; ``observation.privileged``
holds the odometry pose (orientation from the IMU and position 0 without odometry), the target and
no obstacle primitives (``present`` = 0).

Episodes: a gap longer than ``max_gap_s`` in any of joint states, IMU, odometry or depth ends an
episode (the valid span of a stream is where consecutive samples are at most ``max_gap_s`` apart;
a depth image stays valid for ``max_gap_s`` after it); ``episode_s`` also cuts long spans into
pieces; pieces under ``min_episode_s`` are dropped; no episode spans two files.

Speed: the file is read once. Only the samples that bracket a frame time are turned into numbers
(about 100 of the 500 joint-state messages per second), through the checked fast paths of
:mod:`.messages` (stamps and float64 runs read at offsets learned from ``mcap_ros2``). A topic
whose stamps go backwards is read a second time with every message decoded. All episodes of all files are converted before the first
one is written (about 9 KB per 50 Hz frame in memory), so a bad file leaves the dataset untouched.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from mcap.records import Channel, Message, Schema

from dwmp_data.camera import Pinhole, reproject_depth
from dwmp_data.episodes import IMPORT_KEY, EpisodeData, EpisodeMeta, import_record
from dwmp_data.errors import DatasetError, ExistsError, MissingError, UsageError
from dwmp_data.lerobot_io import EpisodeWriter, check_schema
from dwmp_data.mcap_io import geometry as geo
from dwmp_data.mcap_io.messages import CDR_DATA, STAMP_END, ChannelReader
from dwmp_data.mcap_io.reader import Damage, McapSource
from dwmp_data.mcap_io.topic_map import (
    FILE_MAP_RECORD,
    REQUIRED,
    ROLE_TYPES,
    ROLES,
    Resolution,
    TopicMap,
    read_map_text,
    resolve_topics,
    schema_key,
)
from dwmp_data.sim.depth import DepthConfig
from dwmp_data.spec import ACTION, CONTROL_HZ, DEPTH_SHAPE, MAX_PRIMITIVES, NUM_JOINTS, PRIVILEGED, STATE, TARGET

PERIOD_NS = 1_000_000_000 // CONTROL_HZ
assert PERIOD_NS * CONTROL_HZ == 1_000_000_000
GAP_CHECKED = ("joint_states", "imu", "odometry", "depth")
LINEAR, HOLD = "linear", "hold"
#: role -> (resampling, grid offset in ns: commands are sampled just before the next frame).
RESAMPLING = {
    "joint_states": (LINEAR, 0),
    "imu": (LINEAR, 0),
    "odometry": (LINEAR, 0),
    "depth": (HOLD, 0),
    "target": (HOLD, 0),
    "command": (HOLD, PERIOD_NS - 1),
    "camera_info": (HOLD, 0),
}
#: The camera every dataset's depth is seen through (the simulator's default): real depth is
#: reprojected into it.
DATASET_CAMERA = DepthConfig().camera
SUPPORTED_ENCODINGS = {("cdr", "ros2msg"), ("protobuf", "protobuf")}
REAL = dict(family="real", split="real", outcome="logged")


@dataclass(frozen=True)
class ImportOptions:
    max_gap_s: float = 0.5
    episode_s: float = 0.0  # 0: cut only at gaps
    min_episode_s: float = 1.0
    allow_partial: bool = False

    def __post_init__(self):
        if not self.max_gap_s > 0:
            raise UsageError(f"max gap must be > 0 s, got {self.max_gap_s}")
        if self.episode_s < 0 or self.min_episode_s < 0:
            raise UsageError("episode lengths must be >= 0 s")
        if self.episode_s and self.episode_s < self.min_episode_s:
            raise UsageError(f"--episode-s {self.episode_s} is shorter than --min-episode-s {self.min_episode_s}")


# ------------------------------------------------------------------ the 50 Hz grid
def first_tick(a: int, offset: int = 0) -> int:
    """The first grid instant ``offset + k·20 ms`` at or after ``a`` (integer ns)."""
    return offset - ((offset - a) // PERIOD_NS) * PERIOD_NS


def brackets(t: np.ndarray, ticks: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Indices of the samples at/before and after each tick, and the interpolation weight."""
    i1 = np.searchsorted(t, ticks, side="right")
    i0 = np.clip(i1 - 1, 0, len(t) - 1)
    i1 = np.clip(i1, 0, len(t) - 1)
    dt = (t[i1] - t[i0]).astype(np.float64)
    w = np.where(dt > 0, (ticks - t[i0]).astype(np.float64) / np.where(dt > 0, dt, 1.0), 0.0)
    return i0, i1, np.clip(w, 0.0, 1.0)


def held(t: np.ndarray, ticks: np.ndarray) -> np.ndarray:
    """Index of the latest sample at or before each tick (-1 before the first)."""
    return np.searchsorted(t, ticks, side="right") - 1


def spans(t: np.ndarray, max_gap: int, hold: bool) -> list[tuple[int, int]]:
    """Where a stream is valid: runs of samples at most ``max_gap`` apart."""
    if len(t) == 0:
        return []
    cut = np.flatnonzero(np.diff(t) > max_gap)
    starts, ends = np.r_[t[0], t[cut + 1]], np.r_[t[cut], t[-1]]
    return [(int(s), int(e) + (max_gap if hold else 0)) for s, e in zip(starts, ends) if hold or e > s]


def intersect(a: list[tuple[int, int]], b: list[tuple[int, int]]) -> list[tuple[int, int]]:
    out, i, j = [], 0, 0
    while i < len(a) and j < len(b):
        lo, hi = max(a[i][0], b[j][0]), min(a[i][1], b[j][1])
        if lo <= hi:
            out.append((lo, hi))
        if a[i][1] < b[j][1]:
            i += 1
        else:
            j += 1
    return out


# ------------------------------------------------------------------ one stream of the log
@dataclass
class Stream:
    """The messages of one role: every stamp, and the decoded samples the 50 Hz grid needs."""

    role: str
    topic: str
    decode_all: bool = False
    stamps: list[int] = field(default_factory=list)
    kept_t: list[int] = field(default_factory=list)
    kept_v: list = field(default_factory=list)
    went_back: bool = False
    readers: dict[int, ChannelReader] = field(default_factory=dict)
    _prev: tuple | None = None  # (t, reader, data, value or None, kept)
    _calibrations: set = field(default_factory=set)  # camera_info: the distinct messages seen

    def __post_init__(self):
        self.kind, self.offset = RESAMPLING[self.role]

    def push(self, msg: Message) -> None:
        if self.role == "camera_info":
            return self._push_calibration(msg)
        rd = self.readers[msg.channel_id]
        value = None
        if rd.seen == 0:
            t, value = rd.first(msg.data, msg.log_time)
        else:
            t = rd.stamp(msg.data, msg.log_time)
            if t is None:
                t, value = rd.decode_stamped(msg.data)
        self.stamps.append(t)
        if self.decode_all or (value is not None and rd.mode == "decode"):
            self._keep(t, value if value is not None else rd.value(msg.data))
            self._prev = None
            return
        prev, kept = self._prev, False
        if prev is not None:
            pt, prd, pdata, pval, pkept = prev
            if t < pt:
                self.went_back = True
            if self.kind == LINEAR:  # both neighbours of every tick in [pt, t]
                need_prev = need_cur = first_tick(pt, self.offset) <= t
            else:  # the latest message at every tick in [pt, t)
                need_prev, need_cur = first_tick(pt, self.offset) < t, False
            if need_prev and not pkept:
                self._keep(pt, pval if pval is not None else prd.value(pdata))
            if need_cur:
                self._keep(t, value if value is not None else rd.value(msg.data))
                kept = True
        self._prev = (t, rd, msg.data, value, kept)

    def _push_calibration(self, msg: Message) -> None:
        """Every stamp, but a calibration decoded only when its bytes (the stamp aside) change: a
        driver repeats one calibration with every image."""
        rd = self.readers[msg.channel_id]
        if rd.seen == 0:
            t, value = rd.first(msg.data, msg.log_time)
        else:
            t, value = rd.stamp(msg.data, msg.log_time), None
        key = (msg.channel_id, msg.data[:CDR_DATA] + msg.data[STAMP_END:] if rd.mode in ("cdr", "log") else msg.data)
        if t is None:
            t, value = rd.decode_stamped(msg.data)
        self.stamps.append(t)
        if key not in self._calibrations:
            self._calibrations.add(key)
            self._keep(t, value if value is not None else rd.value(msg.data))

    def _keep(self, t: int, value) -> None:
        self.kept_t.append(t)
        self.kept_v.append(value)

    def finish(self) -> Stream:
        """Keep a held stream's last message; sort the samples by time (first of equal stamps wins)."""
        if self._prev is not None and self.kind == HOLD and not self._prev[4]:
            t, rd, data, val, _ = self._prev
            self._keep(t, val if val is not None else rd.value(data))
        self._prev = None
        self.t_all = np.unique(np.asarray(self.stamps, np.int64))
        t = np.asarray(self.kept_t, np.int64)
        order = np.argsort(t, kind="stable")
        t = t[order]
        first = np.r_[True, t[1:] != t[:-1]] if len(t) else np.zeros(0, bool)
        self.t = t[first]
        kept = [self.kept_v[i] for i in order[first]]
        shapes = sorted({np.shape(v) for v in kept})
        if len(shapes) > 1:
            raise DatasetError(f"{self.topic}: messages change shape during the log ({' and '.join(map(str, shapes[:2]))})")
        self.v = np.stack(kept) if len(self.t) else None
        self.kept_v = []
        return self


# ------------------------------------------------------------------ reading one file
@dataclass
class LogConversion:
    path: Path
    episodes: list[EpisodeData]
    notes: list[str]
    dropped: int  # pieces shorter than min_episode_s
    damage: Damage | None
    messages: dict[str, int]  # role -> messages read
    topics: dict[str, tuple[str, str]] = field(default_factory=dict)  # role -> (topic, how it was found)
    map_source: str = "defaults"  # where the map came from (TopicMap.source)
    camera: tuple[Pinhole, str] | None = None  # the depth camera reprojected from, and where it came from

    @property
    def substitutions(self) -> dict[str, str]:
        """slot -> what stands in for it, over every episode (each episode records its own)."""
        return {k: v for e in self.episodes for k, v in import_record(e.meta.settings)["substitutions"].items()}

    @property
    def frames(self) -> int:
        return sum(len(e) for e in self.episodes)


def check_channel(role: str | None, ch: Channel, schema: Schema | None) -> None:
    """Refuse a channel dwmp cannot read (``role`` None: its encoding only, not its type)."""
    if schema is None:
        raise DatasetError(f"{ch.topic} has no schema; dwmp needs typed ROS 2 or protobuf messages")
    if (ch.message_encoding, schema.encoding) not in SUPPORTED_ENCODINGS:
        raise DatasetError(
            f"{ch.topic}: message encoding {ch.message_encoding!r} with schema encoding {schema.encoding!r} "
            "is not supported; dwmp reads ROS 2 (cdr + ros2msg) and protobuf messages"
        )
    if role is not None and schema_key(schema.name) not in ROLE_TYPES[role]:
        raise DatasetError(f"{ch.topic} is {schema.name}; the {role} role needs {' or '.join(ROLE_TYPES[role])}")


def find_topics(src: McapSource, tm: TopicMap) -> Resolution:
    """Each role's topic in this log (:func:`~.topic_map.resolve_topics`); refuse a log that lacks
    one or leaves one ambiguous, listing every such role and what the log has."""
    present = {}
    for ch in src.channels.values():
        schema = src.schemas.get(ch.schema_id)
        role = tm.role_of(ch.topic)
        if role:  # a named topic of the wrong kind says more than a missing one (a default: its encoding)
            check_channel(role if role in tm.explicit else None, ch, schema)
        present[ch.topic] = schema.name if schema else ""
    try:
        res = resolve_topics(tm, present)
    except DatasetError as e:
        where = "The intact part of the log" if src.damage else "The log"
        have = "; ".join(src.topic_table()) or "no topics"
        raise DatasetError(f"{src.path}: {e}. {where} has: {have}") from None
    for ch in src.channels.values():
        role = res.tm.role_of(ch.topic)
        if role:
            check_channel(role, ch, src.schemas.get(ch.schema_id))
    return res


#: What stands in for an optional role the log lacks (what the episode's substitutions say).
_ABSENT = {
    "target": "the target is 0",
    "command": "action = the next measured joint positions",
}


def _scan(src: McapSource, tm: TopicMap, decode_all: frozenset[str], on_progress, fast: bool) -> dict[str, Stream]:
    streams: dict[str, Stream] = {}
    by_channel: dict[int, Stream] = {}

    def register(ch: Channel) -> None:
        role = tm.role_of(ch.topic)
        if role is None or ch.id in by_channel:
            return
        schema = src.schemas.get(ch.schema_id)
        check_channel(role, ch, schema)
        st = streams.get(role) or streams.setdefault(role, Stream(role, ch.topic, role in decode_all))
        st.readers[ch.id] = ChannelReader(role, ch, schema, tm, fast)
        by_channel[ch.id] = st

    for ch in list(src.channels.values()):
        register(ch)
    for rec in src.records(on_progress):
        if type(rec) is Message:
            st = by_channel.get(rec.channel_id)
            if st is not None:
                st.push(rec)
        elif type(rec) is Channel:
            register(rec)
    return {r: s.finish() for r, s in streams.items() if s.stamps}


def convert_log(
    path: Path | str,
    tm: TopicMap,
    opts: ImportOptions = ImportOptions(),
    on_progress: Callable[[int, int], None] | None = None,
    fast: bool = True,
) -> LogConversion:
    """Read one MCAP log into episodes (nothing is written). ``fast=False`` decodes and keeps every
    message in full: slow, and the reference the fast paths are tested against."""
    src = McapSource(path, opts.allow_partial)
    if not src.have_summary:  # no summary: the channels are known only once the records are read
        for _ in src.records():
            pass
    if tm.source == "defaults":  # no --map: a dwmp export carries the map that reads it back
        own = src.metadata(FILE_MAP_RECORD)
        if own and "yaml" in own:
            tm = read_map_text(own["yaml"], f"{src.path} ({FILE_MAP_RECORD})")
    found = find_topics(src, tm)  # fail before decoding a single message
    wanted, tm = tm, found.tm
    notes = [f"no {' or '.join(wanted.topics[r])} ({r}) in the log: {_ABSENT[r]}" for r in found.absent]
    streams = _scan(src, tm, frozenset(), on_progress, fast)
    back = frozenset(r for r, s in streams.items() if s.went_back and not s.decode_all)
    if back:
        notes.append(
            f"stamps go backwards on {', '.join(streams[r].topic for r in sorted(back))}: read again, decoding every message"
        )
        streams = _scan(src, tm, back, None, fast)
    for role in [r for r in ROLES if tm.topic(r) and r not in streams]:  # a channel without a single message
        if role in REQUIRED or found.found_by[role] == "map":
            raise DatasetError(f"{src.path}: topic {tm.topic(role)} ({role}) holds no messages")
        notes.append(f"{tm.topic(role)} ({role}) holds no messages: {_ABSENT[role]}")
    if src.damage:
        notes.append(f"damaged at byte {src.damage.offset} of {src.size} ({src.damage.problem}): imported what came before")
    orient = streams.get("imu")
    if orient is not None and orient.v is not None and np.isnan(orient.v[:, 0]).any() and "odometry" not in streams:
        raise DatasetError(
            f"{orient.topic} reports no orientation (orientation_covariance[0] = -1) and no odometry is "
            "mapped: gravity_b cannot be derived; map an odometry topic"
        )
    if "target" in streams and tm.target_frame == "world" and "odometry" not in streams:
        raise DatasetError(
            "target_frame: world needs odometry for the base pose; map an odometry topic or set target_frame: heading"
        )

    camera = depth_camera(streams, tm, found.found_by, src.path)
    if camera is not None:
        streams["depth"].v = reproject_depth(streams["depth"].v, camera[0], DATASET_CAMERA)

    max_gap = int(round(opts.max_gap_s * 1e9))
    valid: list[tuple[int, int]] | None = None
    for role in GAP_CHECKED:
        if role in streams:
            s = spans(streams[role].t_all, max_gap, RESAMPLING[role][0] == HOLD)
            valid = s if valid is None else intersect(valid, s)
    pieces = _pieces(valid or [], opts)
    min_frames = max(1, int(round(opts.min_episode_s * CONTROL_HZ)))
    keep = [p for p in pieces if len(p) >= min_frames]
    episodes = [build_episode(streams, ticks, tm, Path(path).name, found.found_by, camera) for ticks in keep]
    return LogConversion(
        Path(path),
        episodes,
        notes,
        len(pieces) - len(keep),
        src.damage,
        {r: len(s.stamps) for r, s in streams.items()},
        {r: (tm.topic(r), how) for r, how in found.found_by.items()},
        tm.source,
        camera,
    )


def depth_camera(streams: dict[str, Stream], tm: TopicMap, found_by: dict[str, str], path: Path) -> tuple[Pinhole, str] | None:
    """The pinhole the log's depth images were taken through, and where it came from: the map's
    ``depth_intrinsics``, else the log's camera_info (one calibration for the whole log), else,
    for images already at the dataset's size, the dataset camera itself (recorded as assumed).
    None without depth. Anything else is an error: reprojecting needs the intrinsics."""
    if "depth" not in streams:
        return None
    s = streams["depth"]
    h, w = s.v.shape[1:]
    if tm.depth_intrinsics is not None:
        cam, how = tm.depth_intrinsics, "depth_intrinsics in the map"
    elif "camera_info" in streams:
        ci = streams["camera_info"]
        changed = ~np.isclose(ci.v, ci.v[0], rtol=1e-6, atol=1e-6).all(1)
        if changed.any():
            raise DatasetError(
                f"{path}: {ci.topic} changes during the log (from {ci.v[0].tolist()} to {ci.v[changed][0].tolist()}, "
                "width height fx fy cx cy); dwmp reprojects with one: split the log, or give depth_intrinsics in --map"
            )
        cw, ch, fx, fy, cx, cy = ci.v[0]
        cam, how = Pinhole(int(cw), int(ch), fx, fy, cx, cy), f"{ci.topic} ({found_by.get('camera_info', 'map')})"
    elif (h, w) == (DATASET_CAMERA.height, DATASET_CAMERA.width):
        return DATASET_CAMERA, "assumed: the dataset camera's (no camera_info in the log)"
    else:
        raise DatasetError(
            f"{path}: the depth images on {s.topic} are {w}x{h} and the log has no camera_info for them "
            f"(looked for {s.topic.rsplit('/', 1)[0]}/camera_info, {s.topic}/camera_info and the known names); dwmp needs "
            f"the intrinsics to reproject them into the dataset's {DATASET_CAMERA.width}x{DATASET_CAMERA.height} camera: "
            "name the topic as topics.camera_info in --map, or give depth_intrinsics {width, height, fx, fy, cx, cy}"
        )
    if (cam.width, cam.height) != (w, h):
        raise DatasetError(
            f"{path}: the depth images on {s.topic} are {w}x{h} but their calibration ({how}) is for {cam.width}x{cam.height}"
        )
    return cam, how


def _pieces(valid: list[tuple[int, int]], opts: ImportOptions) -> list[np.ndarray]:
    out = []
    n_max = int(round(opts.episode_s * CONTROL_HZ)) if opts.episode_s else 0
    for a, b in valid:
        t0 = first_tick(a)
        if t0 > b:
            continue
        ticks = np.arange(t0, b + 1, PERIOD_NS, dtype=np.int64)
        out.extend(np.split(ticks, range(n_max, len(ticks), n_max)) if n_max else [ticks])
    return out


# ------------------------------------------------------------------ one episode in the wire format
def pack_rows(layout, **parts: np.ndarray) -> np.ndarray:
    """Layout.pack for (T, block) arrays: every block required, in the layout's order."""
    names = [b.name for b in layout.blocks]
    if set(parts) != set(names):
        raise ValueError(f"{layout.name}: missing {sorted(set(names) - set(parts))}, unknown {sorted(set(parts) - set(names))}")
    T = len(next(iter(parts.values())))
    out = np.empty((T, layout.size), np.float32)
    for b in layout.blocks:
        out[:, layout.slices[b.name]] = np.broadcast_to(parts[b.name], (T, b.size))
    return out


def _lerp(s: Stream, ticks: np.ndarray):
    i0, i1, w = brackets(s.t, ticks)
    v0, v1 = s.v[i0], s.v[i1]
    return v0 + w[:, None] * (v1 - v0), (v0, v1, i0, i1, w)


def free_gait_clock(T: int) -> np.ndarray:
    """The simulator's clock when no controller provides one: [0, π] at the first frame, 1 Hz, wrapped."""
    k = np.arange(T)[:, None]
    phase = np.array([0.0, math.pi])[None, :] + 2 * math.pi * k / CONTROL_HZ
    phase = np.where(k == 0, phase, np.mod(phase + math.pi, 2 * math.pi) - math.pi)
    return np.concatenate([np.sin(phase), np.cos(phase)], axis=1)


def _frames(n: int, T: int) -> str:
    return "every frame" if n == T else f"{n} of {T} frames"


def import_settings(
    tm: TopicMap, found_by: dict[str, str], subs: dict[str, str], camera: tuple[Pinhole, str] | None = None
) -> str:
    """``EpisodeMeta.settings`` of an imported episode: the map used, how each topic was found,
    every substitution (slot -> what stands in for it) and the depth camera reprojected from."""
    record = {"map": tm.to_dict(), "map_source": tm.source, "found_by": found_by, "substitutions": subs}
    if camera is not None:
        record["depth_camera"] = {"intrinsics": vars(camera[0]), "from": camera[1]}
    return json.dumps({IMPORT_KEY: record}, sort_keys=True)


def build_episode(
    streams: dict[str, Stream],
    ticks: np.ndarray,
    tm: TopicMap,
    source: str,
    found_by: dict[str, str] | None = None,
    camera: tuple[Pinhole, str] | None = None,
) -> EpisodeData:
    """One episode on ``ticks``. Every slot not measured by its own stream is filled from another
    source or a constant; each such substitution is recorded in ``meta.settings`` (never silent)."""
    T = len(ticks)
    assert T > 0 and ticks.dtype == np.int64
    subs: dict[str, str] = {"gait_clock": "the simulator's free-running 1 Hz clock (not logged)"}
    js, (_, _, i0, i1, _) = _lerp(streams["joint_states"], ticks)
    pos, vel = js[:, :NUM_JOINTS], js[:, NUM_JOINTS:]
    if np.isnan(vel).any():  # no logged velocity: slope of the bracketing positions
        n = int(np.isnan(vel).any(axis=1).sum())
        subs["joint_vel"] = f"slope of the {streams['joint_states'].topic} positions ({_frames(n, T)}: no velocities logged)"
        s = streams["joint_states"]
        dt = (s.t[i1] - s.t[i0]).astype(np.float64) / 1e9
        slope = (s.v[i1, :NUM_JOINTS] - s.v[i0, :NUM_JOINTS]) / np.where(dt > 0, dt, 1.0)[:, None]
        vel = np.where(np.isnan(vel), np.where(dt[:, None] > 0, slope, 0.0), vel)

    odom = imu = None
    if "odometry" in streams:
        o, (v0, v1, _, _, w) = _lerp(streams["odometry"], ticks)
        oq = geo.slerp(v0[:, 3:7], v1[:, 3:7], w)
        lin, ang = o[:, 7:10], o[:, 10:13]
        if tm.odometry_twist_frame == "parent":
            lin, ang = geo.to_body(oq, lin), geo.to_body(oq, ang)
        odom = dict(pos=o[:, 0:3], quat=oq, lin=lin, ang=ang)
    if "imu" in streams:
        m, (v0, v1, _, _, w) = _lerp(streams["imu"], ticks)
        imu = dict(quat=geo.slerp(v0[:, 0:4], v1[:, 0:4], w), ang=m[:, 4:7])
    quat = imu["quat"] if imu is not None and not np.isnan(imu["quat"]).any() else odom["quat"]
    base_pos = odom["pos"] if odom else np.zeros((T, 3))
    base_quat = odom["quat"] if odom else quat
    if imu is None:
        subs["gravity_b"] = subs["ang_vel_b"] = f"odometry {streams['odometry'].topic} (imu switched off in the map)"
    elif quat is not imu["quat"]:
        subs["gravity_b"] = f"odometry {streams['odometry'].topic} orientation ({streams['imu'].topic} reports none)"
    if odom is None:
        subs["lin_vel_b"] = subs["base_pos_w"] = "0 (odometry switched off in the map)"
        subs["base_quat_w"] = f"imu {streams['imu'].topic} orientation (odometry switched off in the map)"

    target_h = target_w = np.zeros((T, 3))
    if "target" in streams:
        s = streams["target"]
        k = held(s.t, ticks)
        p = np.where(k[:, None] >= 0, s.v[np.maximum(k, 0)], 0.0)
        yaw = geo.yaw(base_quat)
        c, sn = np.cos(yaw), np.sin(yaw)
        if tm.target_frame == "world":
            rel = p - base_pos
            target_w = p
            target_h = np.stack([c * rel[:, 0] + sn * rel[:, 1], -sn * rel[:, 0] + c * rel[:, 1], rel[:, 2]], 1)
        else:
            target_h = p
            target_w = base_pos + np.stack([c * p[:, 0] - sn * p[:, 1], sn * p[:, 0] + c * p[:, 1], p[:, 2]], 1)
        target_h = np.where(k[:, None] >= 0, target_h, 0.0)
        target_w = np.where(k[:, None] >= 0, target_w, 0.0)
        if (k < 0).any():
            subs["target_h"] = subs["target_w"] = f"0 before the first target ({_frames(int((k < 0).sum()), T)})"
    else:
        subs["target_h"] = subs["target_w"] = "0 (no target topic)"

    if "command" in streams:
        s = streams["command"]
        ka, kp = held(s.t, ticks + PERIOD_NS - 1), held(s.t, ticks - 1)
        action = np.where(ka[:, None] >= 0, s.v[np.maximum(ka, 0)], pos)
        prev_action = np.where(kp[:, None] >= 0, s.v[np.maximum(kp, 0)], pos)
        if (kp < 0).any():
            n = int((kp < 0).sum())
            subs["prev_action"] = f"measured joint positions before the first command ({_frames(n, T)})"
            if (ka < 0).any():
                subs["action"] = f"measured joint positions before the first command ({_frames(int((ka < 0).sum()), T)})"
    else:
        action = np.concatenate([pos[1:], pos[-1:]])
        prev_action = np.concatenate([pos[:1], action[:-1]])
        subs["action"] = subs["prev_action"] = "measured joint positions 20 ms later (no command topic)"

    if "depth" in streams:
        s = streams["depth"]
        assert s.v.shape[1:] == DEPTH_SHAPE, s.v.shape  # reprojected into the dataset camera
        depth = s.v[np.maximum(held(s.t, ticks), 0)]
        if camera is not None and camera[1].startswith("assumed"):
            subs["depth_intrinsics"] = (
                f"the dataset camera's ({DATASET_CAMERA.width}x{DATASET_CAMERA.height}): no camera_info in the log"
            )
    else:
        depth = np.zeros((T, *DEPTH_SHAPE), np.uint16)
        subs["depth"] = "0 = invalid pixels (depth switched off in the map)"

    state = pack_rows(
        STATE,
        joint_pos=pos,
        joint_vel=vel,
        gravity_b=geo.gravity_in_body(quat),
        lin_vel_b=odom["lin"] if odom else np.zeros((T, 3)),
        ang_vel_b=imu["ang"] if imu is not None else odom["ang"],
        prev_action=prev_action,
        gait_clock=free_gait_clock(T),
    )
    obstacles = {f"obstacle{i}": np.zeros((T, PRIVILEGED.block(f"obstacle{i}").size)) for i in range(MAX_PRIMITIVES)}
    priv = pack_rows(PRIVILEGED, base_pos_w=base_pos, base_quat_w=base_quat, target_w=target_w, **obstacles)
    meta = EpisodeMeta(
        plan_index=-1,
        seed=int(ticks[0] // 1_000_000),
        difficulty=0.0,
        scene="",
        length=T,
        policy_id=f"mcap:{source}",
        phase="real",
        exploration=-1,
        contact_steps=-1,
        episode_return=0.0,
        settings=import_settings(tm, found_by or {}, subs, camera),
        **REAL,
    )
    done = np.zeros(T, bool)
    done[-1] = True
    ep = EpisodeData(
        state=state,
        target=pack_rows(TARGET, target_h=target_h),
        depth_mm=depth,
        action=pack_rows(ACTION, joint_target=action),
        reward=np.zeros(T, np.float32),
        done=done,
        success=np.zeros(T, bool),
        privileged=priv,
        meta=meta,
    )
    if not all(np.isfinite(a).all() for a in (ep.state, ep.target, ep.action, ep.privileged)):
        raise DatasetError(f"{source}: the log holds NaN or inf values in the episode starting at {ticks[0]} ns")
    return ep


# ------------------------------------------------------------------ into a dataset
@dataclass
class ImportResult:
    logs: list[LogConversion]
    written: int
    frames: int
    interrupted: bool


def import_logs(
    paths: list[Path],
    tm: TopicMap,
    dest: Path,
    repo_id: str,
    opts: ImportOptions = ImportOptions(),
    append: bool = False,
    checkpoint_s: float = 10.0,
    on_read=None,
    on_write=None,
    log=print,
) -> ImportResult:
    """Convert every log, then write all their episodes through the collector's EpisodeWriter.

    ``on_read(path, done_bytes, total_bytes)`` and ``on_write(done_frames, total_frames)`` report
    progress. Nothing is created or changed until every log has converted.
    """
    dest = Path(dest)
    if not paths:
        raise UsageError("give at least one .mcap log")
    if append:
        if not dest.exists():
            raise MissingError(f"--append: {dest} does not exist (drop --append to create it)")
        check_schema(dest, appending=True)
    elif dest.exists():
        raise ExistsError(f"{dest} already exists; pass --append to add these logs to it, or choose another --repo-id")
    logs = []
    for p in paths:
        cb = (lambda done, total, p=p: on_read(p, done, total)) if on_read else None
        logs.append(convert_log(p, tm, opts, cb))
    episodes = [e for lc in logs for e in lc.episodes]
    if not episodes:
        raise DatasetError(
            f"no span of at least {opts.min_episode_s:g} s with every stream present (gaps under "
            f"{opts.max_gap_s:g} s) in {', '.join(str(p) for p in paths)}; nothing was written"
        )
    total = sum(len(e) for e in episodes)
    writer = EpisodeWriter(dest, repo_id, "resume" if append else "create", checkpoint_s, log=log)
    written = frames = 0
    interrupted = False
    try:
        for ep in episodes:
            writer.write(ep)
            written += 1
            frames += len(ep)
            if on_write is not None:
                on_write(frames, total)
    except KeyboardInterrupt:
        interrupted = True
    finally:
        writer.close()
    return ImportResult(logs, written, frames, interrupted)
