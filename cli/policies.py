"""Resolve a ``--policy`` spec to a picklable factory of :class:`dwmp_data.policy.Policy`.

A factory (not an instance) because collection builds the policy inside each worker process.
"""

from __future__ import annotations

import functools
from collections.abc import Callable

from dwmp_data.assets import POLICIES
from dwmp_data.errors import UsageError
from dwmp_data.policy import Policy
from dwmp_data.teachers.exploration import parse_levels
from dwmp_data.teachers.teacher import PrivilegedTeacher, TeacherConfig

POLICY_KINDS = ("teacher",)


def policy_factory(spec: str, exploration: str = "0") -> Callable[[], Policy]:
    kind, _, arg = spec.partition(":")
    if kind not in POLICY_KINDS:
        raise UsageError(f"unknown policy {spec!r}; expected one of {', '.join(POLICY_KINDS)} (e.g. 'teacher' or 'teacher:ppo')")
    walking = arg or "fastsac"
    if walking not in POLICIES:
        raise UsageError(f"unknown walking policy {walking!r} in {spec!r}; choose from {', '.join(sorted(POLICIES))}")
    return functools.partial(PrivilegedTeacher, TeacherConfig(walking_policy=walking), parse_levels(exploration))


def make_policy(spec: str, exploration: str = "0") -> Policy:
    return policy_factory(spec, exploration)()
