"""Which topics of a robot log feed which part of the wire format: the ``--map`` YAML file.

Every key is optional; the defaults fit a G1 that publishes its joints under the names of
``spec.JOINT_NAMES`` (what the MJCF, the walking policy and Unitree's URDF call them)::

    clock: header              # header: align on each message's header.stamp; log: on the recorder's log time
    topics:                    # role -> topic; null switches a role off
      joint_states: /joint_states      # sensor_msgs/JointState (or foxglove.JointStates)   required
      imu: /imu                        # sensor_msgs/Imu                                    imu or odometry required
      odometry: /odom                  # nav_msgs/Odometry (or foxglove.Odometry)
      depth: /camera/depth/image_rect_raw  # sensor_msgs/Image 16UC1 mm | 32FC1 m (or foxglove.RawImage)
      target: /target                  # geometry_msgs/PointStamped (or foxglove.Point3InFrame)
      command: /joint_command          # sensor_msgs/JointState whose positions are the PD targets
    joints:                    # dataset joint -> name in the log; only the ones that differ
      left_hip_pitch_joint: L_LEG_HIP_PITCH
    odometry_twist_frame: child   # child: twist in the base frame (nav_msgs convention); parent: in the odom frame
    target_frame: world           # world: target in the odometry frame; heading: already in the base heading frame

``joints`` may also be a list of 29 log names in dataset order. A topic named explicitly in the map
must be in the log; an optional role left at its default is skipped (and reported) when absent.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path

from dwmp_data.errors import DatasetError, MissingError
from dwmp_data.spec import JOINT_NAMES

#: role -> accepted schema names (ROS 2 names without "/msg/", Foxglove protobuf full names).
ROLE_TYPES: dict[str, tuple[str, ...]] = {
    "joint_states": ("sensor_msgs/JointState", "foxglove.JointStates"),
    "imu": ("sensor_msgs/Imu",),
    "odometry": ("nav_msgs/Odometry", "foxglove.Odometry"),
    "depth": ("sensor_msgs/Image", "foxglove.RawImage"),
    "target": ("geometry_msgs/PointStamped", "foxglove.Point3InFrame"),
    "command": ("sensor_msgs/JointState", "foxglove.JointStates"),
}
ROLES = tuple(ROLE_TYPES)
DEFAULT_TOPICS: dict[str, str | None] = {
    "joint_states": "/joint_states",
    "imu": "/imu",
    "odometry": "/odom",
    "depth": "/camera/depth/image_rect_raw",
    "target": "/target",
    "command": "/joint_command",
}
CLOCKS = ("header", "log")
TWIST_FRAMES = ("child", "parent")
TARGET_FRAMES = ("world", "heading")
_KEYS = ("clock", "topics", "joints", "odometry_twist_frame", "target_frame")


def schema_key(name: str) -> str:
    """``sensor_msgs/msg/Imu`` and ``sensor_msgs/Imu`` are the same ROS 2 type."""
    return name.replace("/msg/", "/")


@dataclass(frozen=True)
class TopicMap:
    topics: dict[str, str | None] = field(default_factory=lambda: dict(DEFAULT_TOPICS))
    explicit: frozenset[str] = frozenset()  # roles whose topic the user named (must be present)
    joints: tuple[str, ...] = JOINT_NAMES  # the log's name of each dataset joint, in dataset order
    clock: str = "header"
    odometry_twist_frame: str = "child"
    target_frame: str = "world"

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
        named = [t for t in self.topics.values() if t]
        if len(named) != len(set(named)):
            raise DatasetError(f"map: each topic may feed one role only, got {self.topics}")
        if not (self.topics["imu"] or self.topics["odometry"]):
            raise DatasetError("map: name an imu or an odometry topic (the base orientation comes from one of them)")

    def role_of(self, topic: str) -> str | None:
        return next((r for r, t in self.topics.items() if t == topic), None)

    def to_dict(self) -> dict:
        renamed = {d: n for d, n in zip(JOINT_NAMES, self.joints) if d != n}
        return {
            "clock": self.clock,
            "topics": dict(self.topics),
            "joints": renamed,
            "odometry_twist_frame": self.odometry_twist_frame,
            "target_frame": self.target_frame,
        }


def _choice(key: str, value, allowed) -> None:
    if value not in allowed:
        raise DatasetError(f"map: {key} must be one of {', '.join(allowed)}, got {value!r}")


def parse_map(data: dict | None, source: str = "map") -> TopicMap:
    """A :class:`TopicMap` from parsed YAML (``None`` or ``{}``: all defaults)."""
    data = data or {}
    if not isinstance(data, dict):
        raise DatasetError(f"{source}: expected a mapping at the top level, got {type(data).__name__}")
    unknown = sorted(set(data) - set(_KEYS))
    if unknown:
        raise DatasetError(f"{source}: unknown key(s) {unknown}; allowed: {list(_KEYS)}")
    tm = TopicMap()
    topics = data.get("topics") or {}
    if not isinstance(topics, dict):
        raise DatasetError(f"{source}: topics must map roles to topic names")
    bad = sorted(set(topics) - set(ROLES))
    if bad:
        raise DatasetError(f"{source}: unknown role(s) {bad} under topics; roles: {list(ROLES)}")
    for role, topic in topics.items():
        if topic is not None and (not isinstance(topic, str) or not topic):
            raise DatasetError(f"{source}: topics.{role} must be a topic name or null, got {topic!r}")
    joints = _parse_joints(data.get("joints"), source)
    merged = {**tm.topics, **topics}
    explicit = frozenset(r for r, t in topics.items() if t)
    kw = {k: data[k] for k in ("clock", "odometry_twist_frame", "target_frame") if k in data}
    return replace(tm, topics=merged, explicit=explicit, joints=joints, **kw)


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
    """Read a ``--map`` YAML file; ``None`` gives the defaults."""
    if path is None:
        return TopicMap()
    import yaml

    path = Path(path)
    if not path.exists():
        raise MissingError(f"map file {path} does not exist")
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as e:
        raise DatasetError(f"{path}: not valid YAML ({' '.join(str(e).split())})") from e
    return parse_map(data, str(path))


def dump_map(tm: TopicMap) -> str:
    import yaml

    return yaml.safe_dump(tm.to_dict(), sort_keys=False)
