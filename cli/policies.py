"""Resolve a ``--policy`` spec to a :class:`dwmp_data.policy.Policy`."""

from __future__ import annotations

from dwmp_data.assets import POLICIES
from dwmp_data.teachers.exploration import parse_levels
from dwmp_data.teachers.teacher import PrivilegedTeacher, TeacherConfig

POLICY_KINDS = ("teacher",)


def make_policy(spec: str, exploration: str = "0"):
    kind, _, arg = spec.partition(":")
    if kind not in POLICY_KINDS:
        raise ValueError(f"unknown policy {spec!r}; expected one of {', '.join(POLICY_KINDS)} (e.g. 'teacher' or 'teacher:ppo')")
    walking = arg or "fastsac"
    if walking not in POLICIES:
        raise ValueError(f"unknown walking policy {walking!r} in {spec!r}; choose from {', '.join(sorted(POLICIES))}")
    return PrivilegedTeacher(TeacherConfig(walking_policy=walking), parse_levels(exploration))
