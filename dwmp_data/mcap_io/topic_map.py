"""Which topics of a robot log feed which part of the wire format: defaults, presets, ``--map`` YAML.

How a role finds its topic (:func:`resolve_topics`, before a single message is read):

1. a topic named in ``--map`` (a YAML file or a preset name) must be in the log;
2. otherwise the default name (below), else the one name of :data:`KNOWN_TOPICS` (the names the
   common G1 stacks use, :data:`PRESETS`) present in the log;
3. otherwise, for joint_states, imu, odometry and depth, the one channel of the role's message type
   that no other role took. The optional target and command are found by name only: a command is a
   JointState like the joint states, so a type cannot tell them apart.

The depth camera's calibration (camera_info) is looked for beside the chosen depth topic
(``/a/depth/image_rect_raw`` -> ``/a/depth/camera_info``, or ``<depth>/camera_info``), then by the
default and known names; without one, the map's ``depth_intrinsics`` give the camera. A file
written by ``dwmp export-mcap`` stores its own map (:data:`FILE_MAP_RECORD`), used when no
``--map`` is given.

Two known names, or two channels of the type, make a role ambiguous: an error names the candidates
and asks for ``--map``. Every missing or ambiguous role is listed in one error. How each topic was
found is logged and kept in each episode's metadata (``episode.settings``, key ``import``).

``--map`` takes a preset name or a YAML path. Presets: ``unitree-ros2`` (Unitree's ROS 2 bridge:
``/lowstate/joint_states``, ``/imu/data``, ``/odom`` or ``/odometry``, ``/camera/depth/image_rect_raw``)
and ``realsense`` (the RealSense driver's depth, ``/camera/camera/depth/image_rect_raw`` or
``/camera/depth/image_rect_raw``); a preset's topics must be in the log, the roles it leaves out
are found as above. The YAML (every key optional; ``preset:`` starts from a preset)::

    preset: unitree-ros2       # optional: start from a preset's topics
    clock: header              # header: align on each message's header.stamp; log: on the recorder's log time
    topics:                    # role -> topic (or a list: the first present); null switches a role off
      joint_states: /joint_states      # sensor_msgs/JointState (or foxglove.JointStates)   required
      imu: /imu                        # sensor_msgs/Imu                          required unless null
      odometry: /odom                  # nav_msgs/Odometry (or foxglove.Odometry)  required unless null
      depth: /camera/depth/image_rect_raw  # sensor_msgs/Image 16UC1 mm | 32FC1 m (or foxglove.RawImage)
      target: /target                  # geometry_msgs/PointStamped (or foxglove.Point3InFrame)
      command: /joint_command          # sensor_msgs/JointState whose positions are the PD targets
      camera_info: /camera/depth/camera_info  # sensor_msgs/CameraInfo (or foxglove.CameraCalibration)
    joints:                    # dataset joint -> name in the log; only the ones that differ
      left_hip_pitch_joint: L_LEG_HIP_PITCH
    odometry_twist_frame: child   # child: twist in the base frame (nav_msgs convention); parent: in the odom frame
    target_frame: world           # world: target in the odometry frame; heading: already in the base heading frame
    depth_intrinsics:             # the depth camera when the log has no camera_info (pixels, rectified)
      {width: 106, height: 60, fx: 55.9, fy: 54.1, cx: 52.5, cy: 29.5}   # or {width, height, k: [9 numbers]}

``joints`` may also be a list of 29 log names in dataset order. Switching imu, odometry or depth off
(null) is the user's consent to a substitute (orientation and angular velocity from odometry; zero
linear velocity; invalid depth), which every episode then records; the optional target and command
are skipped when absent (a zero target; the next measured joint positions as the action), recorded too.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path

from dwmp_data.camera import Pinhole
from dwmp_data.errors import DatasetError, MissingError, UsageError
from dwmp_data.spec import JOINT_NAMES

#: role -> accepted schema names (ROS 2 names without "/msg/", Foxglove protobuf full names).
ROLE_TYPES: dict[str, tuple[str, ...]] = {
    "joint_states": ("sensor_msgs/JointState", "foxglove.JointStates"),
    "imu": ("sensor_msgs/Imu",),
    "odometry": ("nav_msgs/Odometry", "foxglove.Odometry"),
    "depth": ("sensor_msgs/Image", "foxglove.RawImage"),
    "target": ("geometry_msgs/PointStamped", "foxglove.Point3InFrame"),
    "command": ("sensor_msgs/JointState", "foxglove.JointStates"),
    "camera_info": ("sensor_msgs/CameraInfo", "foxglove.CameraCalibration"),
}
ROLES = tuple(ROLE_TYPES)
DEFAULT_TOPICS: dict[str, str | None] = {
    "joint_states": "/joint_states",
    "imu": "/imu",
    "odometry": "/odom",
    "depth": "/camera/depth/image_rect_raw",
    "target": "/target",
    "command": "/joint_command",
    "camera_info": "/camera/depth/camera_info",
}
#: Roles that feed the observation: missing one is an error unless the map switches it off (null).
REQUIRED = ("joint_states", "imu", "odometry", "depth")
#: Roles that may be found by message type alone (command shares joint_states' type: never).
TYPE_MATCHED = REQUIRED
#: Topic names of the common G1 stacks: ``--map NAME`` requires them; without it they are tried
#: after the defaults, before matching by type. A list: the first present is used.
PRESETS: dict[str, dict[str, tuple[str, ...]]] = {
    "unitree-ros2": {
        "joint_states": ("/lowstate/joint_states",),
        "imu": ("/imu/data",),
        "odometry": ("/odom", "/odometry"),
        "depth": ("/camera/depth/image_rect_raw",),
        "camera_info": ("/camera/depth/camera_info",),
    },
    "realsense": {
        "depth": ("/camera/camera/depth/image_rect_raw", "/camera/depth/image_rect_raw"),
        "camera_info": ("/camera/camera/depth/camera_info", "/camera/depth/camera_info"),
    },
}
#: The metadata record in which ``dwmp export-mcap`` stores the map that reads its file back; used
#: when no ``--map`` is given.
FILE_MAP_RECORD = "dwmp.import_map"
#: role -> every known name besides the default, in preset order.
KNOWN_TOPICS: dict[str, tuple[str, ...]] = {
    r: tuple(dict.fromkeys(n for p in PRESETS.values() for n in p.get(r, ()) if n != DEFAULT_TOPICS[r])) for r in ROLES
}
CLOCKS = ("header", "log")
TWIST_FRAMES = ("child", "parent")
TARGET_FRAMES = ("world", "heading")
_KEYS = ("preset", "clock", "topics", "joints", "odometry_twist_frame", "target_frame", "depth_intrinsics")

Topics = dict[str, tuple[str, ...] | None]


def schema_key(name: str) -> str:
    """``sensor_msgs/msg/Imu`` and ``sensor_msgs/Imu`` are the same ROS 2 type."""
    return name.replace("/msg/", "/")


def _default_topics() -> Topics:
    return {r: (t,) if t else None for r, t in DEFAULT_TOPICS.items()}


@dataclass(frozen=True)
class TopicMap:
    #: role -> candidate topic names (the first present is used), None: switched off.
    topics: Topics = field(default_factory=_default_topics)
    explicit: frozenset[str] = frozenset()  # roles whose topic the user named (must be present)
    joints: tuple[str, ...] = JOINT_NAMES  # the log's name of each dataset joint, in dataset order
    clock: str = "header"
    odometry_twist_frame: str = "child"
    target_frame: str = "world"
    #: The depth camera's intrinsics when the log has no camera_info (None: read camera_info).
    depth_intrinsics: Pinhole | None = None
    #: Where the map came from: "defaults", a preset, a YAML path, or the file's own record.
    source: str = "defaults"

    def __post_init__(self):
        _choice("clock", self.clock, CLOCKS)
        _choice("odometry_twist_frame", self.odometry_twist_frame, TWIST_FRAMES)
        _choice("target_frame", self.target_frame, TARGET_FRAMES)
        if set(self.topics) != set(ROLES):
            raise DatasetError(f"map topics must name the roles {list(ROLES)}, got {sorted(self.topics)}")
        if len(self.joints) != len(JOINT_NAMES) or len(set(self.joints)) != len(self.joints):
            raise DatasetError(f"map joints must give {len(JOINT_NAMES)} distinct log names, got {len(self.joints)}")
        if not self.topics["joint_states"]:
            raise DatasetError("map: topics.joint_states is required (the joint positions come from it)")
        named = [n for t in self.topics.values() if t for n in t]
        if len(named) != len(set(named)):
            raise DatasetError(f"map: each topic may feed one role only, got {self.to_dict()['topics']}")
        if not (self.topics["imu"] or self.topics["odometry"]):
            raise DatasetError("map: name an imu or an odometry topic (the base orientation comes from one of them)")
        if self.depth_intrinsics is not None and "camera_info" in self.explicit:
            raise DatasetError("map: give the depth camera's intrinsics once: topics.camera_info or depth_intrinsics, not both")

    def topic(self, role: str) -> str | None:
        """The role's topic once resolved (:func:`resolve_topics`), None when it has none."""
        t = self.topics[role]
        return t[0] if t else None

    def role_of(self, topic: str) -> str | None:
        return next((r for r, t in self.topics.items() if t and topic in t), None)

    def to_dict(self) -> dict:
        renamed = {d: n for d, n in zip(JOINT_NAMES, self.joints) if d != n}
        return {
            "clock": self.clock,
            "topics": {r: None if t is None else t[0] if len(t) == 1 else list(t) for r, t in self.topics.items()},
            "joints": renamed,
            "odometry_twist_frame": self.odometry_twist_frame,
            "target_frame": self.target_frame,
            **({"depth_intrinsics": vars(self.depth_intrinsics)} if self.depth_intrinsics else {}),
        }


def _choice(key: str, value, allowed) -> None:
    if value not in allowed:
        raise DatasetError(f"map: {key} must be one of {', '.join(allowed)}, got {value!r}")


def _names(value, role: str, source: str) -> tuple[str, ...] | None:
    """A topic entry of the map: a name, a list of names, or null."""
    if value is None:
        return None
    names = [value] if isinstance(value, str) else value if isinstance(value, list) else None
    if not names or not all(isinstance(n, str) and n for n in names):
        raise DatasetError(f"{source}: topics.{role} must be a topic name, a list of names, or null, got {value!r}")
    return tuple(names)


def preset_map(name: str) -> TopicMap:
    """A preset's topics, required (camera_info: if present); the roles it leaves out keep the defaults."""
    if name not in PRESETS:
        raise DatasetError(f"unknown map preset {name!r}; presets: {', '.join(PRESETS)} (or give a YAML file)")
    explicit = frozenset(PRESETS[name]) - {"camera_info"}
    return replace(TopicMap(), topics={**_default_topics(), **PRESETS[name]}, explicit=explicit, source=f"preset {name}")


def parse_map(data: dict | None, source: str = "map") -> TopicMap:
    """A :class:`TopicMap` from parsed YAML (``None`` or ``{}``: all defaults)."""
    data = data or {}
    if not isinstance(data, dict):
        raise DatasetError(f"{source}: expected a mapping at the top level, got {type(data).__name__}")
    unknown = sorted(set(data) - set(_KEYS))
    if unknown:
        raise DatasetError(f"{source}: unknown key(s) {unknown}; allowed: {list(_KEYS)}")
    tm = preset_map(data["preset"]) if data.get("preset") is not None else TopicMap()
    topics = data.get("topics") or {}
    if not isinstance(topics, dict):
        raise DatasetError(f"{source}: topics must map roles to topic names")
    bad = sorted(set(topics) - set(ROLES))
    if bad:
        raise DatasetError(f"{source}: unknown role(s) {bad} under topics; roles: {list(ROLES)}")
    named = {role: _names(t, role, source) for role, t in topics.items()}
    joints = _parse_joints(data.get("joints"), source)
    explicit = (tm.explicit - set(named)) | frozenset(r for r, t in named.items() if t)
    kw = {k: data[k] for k in ("clock", "odometry_twist_frame", "target_frame") if k in data}
    if data.get("depth_intrinsics") is not None:
        kw["depth_intrinsics"] = _parse_intrinsics(data["depth_intrinsics"], source)
    return replace(tm, topics={**tm.topics, **named}, explicit=explicit, joints=joints, source=source, **kw)


def _parse_intrinsics(spec, source: str) -> Pinhole:
    """``{width, height, fx, fy, cx, cy}`` or ``{width, height, k: [9 numbers, row-major]}``."""
    want = "depth_intrinsics must be {width, height, fx, fy, cx, cy} or {width, height, k: [9 numbers]} in pixels"
    if not isinstance(spec, dict):
        raise DatasetError(f"{source}: {want}, got {spec!r}")
    keys = {"width", "height", "k"} if "k" in spec else {"width", "height", "fx", "fy", "cx", "cy"}
    if set(spec) != keys:
        raise DatasetError(f"{source}: {want}, got keys {sorted(spec)}")
    try:
        if "k" in spec:
            if not (isinstance(spec["k"], list) and len(spec["k"]) == 9):
                raise ValueError("k must hold 9 numbers")
            return Pinhole.from_k(int(spec["width"]), int(spec["height"]), [float(x) for x in spec["k"]])
        return Pinhole(int(spec["width"]), int(spec["height"]), *(float(spec[k]) for k in ("fx", "fy", "cx", "cy")))
    except (TypeError, ValueError, UsageError) as e:
        raise DatasetError(f"{source}: depth_intrinsics: {e}") from None


def _parse_joints(spec, source: str) -> tuple[str, ...]:
    if spec is None:
        return JOINT_NAMES
    if isinstance(spec, list):
        if len(spec) != len(JOINT_NAMES) or not all(isinstance(s, str) for s in spec):
            raise DatasetError(
                f"{source}: joints as a list must hold {len(JOINT_NAMES)} names in dataset order "
                f"({JOINT_NAMES[0]}, ..., {JOINT_NAMES[-1]}), got {len(spec)}"
            )
        return tuple(spec)
    if isinstance(spec, dict):
        unknown = sorted(set(spec) - set(JOINT_NAMES))
        if unknown:
            raise DatasetError(
                f"{source}: joints names unknown dataset joint(s) {unknown}; keys must be G1 joint names such as {JOINT_NAMES[0]}"
            )
        return tuple(str(spec.get(n, n)) for n in JOINT_NAMES)
    raise DatasetError(f"{source}: joints must be a mapping (dataset name -> log name) or a list of {len(JOINT_NAMES)} names")


def load_map(path: Path | str | None) -> TopicMap:
    """Read a ``--map`` YAML file or preset name; ``None`` gives the defaults."""
    if path is None:
        return TopicMap()
    path = Path(path)
    if not path.exists():
        if str(path) in PRESETS:
            return preset_map(str(path))
        raise MissingError(f"map file {path} does not exist (nor is it a preset: {', '.join(PRESETS)})")
    return read_map_text(path.read_text(), str(path))


def read_map_text(text: str, source: str) -> TopicMap:
    """A map from YAML text (a ``--map`` file, or a file's own :data:`FILE_MAP_RECORD`)."""
    import yaml

    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as e:
        raise DatasetError(f"{source}: not valid YAML ({' '.join(str(e).split())})") from e
    return parse_map(data, source)


def dump_map(tm: TopicMap) -> str:
    import yaml

    return yaml.safe_dump(tm.to_dict(), sort_keys=False)


@dataclass(frozen=True)
class Resolution:
    """Which topic each role reads in one log, and how it was found (what the import records)."""

    tm: TopicMap  # every role one topic present in the log, or None
    found_by: dict[str, str]  # role -> "map", "default name", "known name", "only <type> channel"
    absent: tuple[str, ...]  # roles the map wanted that the log lacks (optional ones only)


def resolve_topics(tm: TopicMap, present: dict[str, str]) -> Resolution:
    """Pick each role's topic among ``present`` (topic -> schema name) as the module docstring says.

    Raises a DatasetError listing every missing and every ambiguous role (text after the log's name)."""
    kind = {t: schema_key(k) for t, k in present.items()}
    fits = lambda role, t: kind.get(t) in ROLE_TYPES[role]
    chosen: dict[str, str] = {}
    found_by: dict[str, str] = {}
    missing, ambiguous, pending = [], [], []
    for role, names in tm.topics.items():
        if not names or (role == "camera_info" and role not in tm.explicit):
            continue  # camera_info is looked for beside the depth topic, once that is known
        if role in tm.explicit:
            hit = [n for n in names if n in kind]
            if hit:
                chosen[role], found_by[role] = hit[0], "map"
            else:
                missing.append(f"{role} ({' or '.join(names)})")
            continue
        if fits(role, names[0]):
            chosen[role], found_by[role] = names[0], "default name"
            continue
        hit = [n for n in KNOWN_TOPICS[role] if n != names[0] and fits(role, n)]
        if len(hit) == 1:
            chosen[role], found_by[role] = hit[0], "known name"
        elif hit:
            ambiguous.append(f"{role} is one of {', '.join(hit)}")
        else:
            pending.append(role)
    taken = set(chosen.values())
    absent = []
    for role in pending:
        if role not in TYPE_MATCHED:
            absent.append(role)
            continue
        cands = sorted(t for t in kind if fits(role, t) and t not in taken)
        if len(cands) == 1:
            chosen[role], found_by[role] = cands[0], f"only {kind[cands[0]]} channel"
            taken.add(cands[0])
        elif cands:
            ambiguous.append(f"{role} is one of {', '.join(cands)} (all {' or '.join(ROLE_TYPES[role])})")
        else:
            names = (*tm.topics[role], *(n for n in KNOWN_TOPICS[role] if n not in tm.topics[role]))
            missing.append(f"{role} ({', '.join(names)} or any {' or '.join(ROLE_TYPES[role])})")
    names = tm.topics["camera_info"]
    if names and "camera_info" not in tm.explicit and tm.depth_intrinsics is None:
        depth = chosen.get("depth")
        beside = [f"{depth.rsplit('/', 1)[0]}/camera_info", f"{depth}/camera_info"] if depth else []
        for how, cands in (
            ("beside the depth topic", beside),
            ("default name", names[:1]),
            ("known name", KNOWN_TOPICS["camera_info"]),
        ):
            hit = [n for n in dict.fromkeys(cands) if fits("camera_info", n) and n not in taken]
            if hit:
                chosen["camera_info"], found_by["camera_info"] = hit[0], how
                break
    problems = []
    if missing:
        off = [r for r in ("imu", "odometry", "depth") if any(m.startswith(f"{r} ") for m in missing)]
        hint = f"; or switch {'/'.join(off)} off with null (recorded as a substitution)" if off else ""
        problems.append(
            f"missing topic(s) {', '.join(missing)}. Name the right topics in --map (topics.<role>){hint}, "
            "or set an optional role to null"
        )
    if ambiguous:
        problems.append(f"ambiguous: {'; '.join(ambiguous)}. Pass --map with topics.<role> naming the one to use")
    if problems:
        raise DatasetError(" ".join(problems))
    topics = {r: (chosen[r],) if r in chosen else None for r in ROLES}
    return Resolution(replace(tm, topics=topics, explicit=frozenset(chosen)), found_by, tuple(absent))
