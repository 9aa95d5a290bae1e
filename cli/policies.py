"""Resolve a ``--policy`` spec to a picklable factory of :class:`dwmp_data.policy.Policy`.

One registry for ``dwmp eval`` and ``dwmp collect``:
- ``teacher[:<walking policy>][+<bar residual>][+search]`` — the privileged teacher (``fastsac`` by default,
  or ``ppo``), with its bar-crossing residual (its default, ``BAR_RESIDUALS``; ``+bar_wip`` a shipped one; ``+none`` for the walking
  policy alone at bars, ``+runs/X/residual.onnx`` for one of ``dwmp train-bar-teacher``); ``+search`` near a bar
  searches over the residual's actions with the simulator (``bar_search``);
- ``student:<RUN_DIR>[@last]`` — a ``dwmp finetune-student`` run (its best checkpoint, or the last).

A factory (not an instance) because collection builds the policy inside each worker process.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from pathlib import Path

from dwmp_data.assets import POLICIES
from dwmp_data.errors import MissingError, UsageError
from dwmp_data.policy import Policy
from dwmp_data.teachers.bar_residual import RESIDUAL_DIR, residual_path
from dwmp_data.teachers.bar_search import BarSearchConfig
from dwmp_data.teachers.exploration import parse_levels
from dwmp_data.teachers.teacher import PrivilegedTeacher, TeacherConfig, default_bar_residual

POLICY_KINDS = ("teacher", "student")
SEARCH = "search"  # the teacher's search over its residual's actions (dwmp_data.teachers.bar_search)
DEFAULT_WALKING = "fastsac"


def teacher_config_of(spec: str) -> TeacherConfig:
    """The teacher of a ``teacher[:<walking policy>][+<bar residual>][+search]`` spec."""
    head, *rest = spec.split("+")
    search = bool(rest) and rest[-1] == SEARCH
    rest = rest[:-1] if search else rest
    if len(rest) > 1:
        raise UsageError(f"{spec!r}: one bar residual at most, then optionally '+{SEARCH}'")
    plus, residual = bool(rest), (rest[0] if rest else "")
    kind, _, arg = head.partition(":")
    if kind != "teacher":
        raise UsageError(f"expected a teacher spec ('teacher', 'teacher:<walking policy>', 'teacher+none'), got {spec!r}")
    walking = arg or DEFAULT_WALKING
    if walking not in POLICIES:
        raise UsageError(f"unknown walking policy {walking!r} in {spec!r}; choose from {', '.join(sorted(POLICIES))}")
    if not plus:
        bar = default_bar_residual(walking)
    elif residual == "none":
        bar = None
    elif not residual:
        raise UsageError(f"{spec!r}: name the bar residual after '+' (a shipped name, an .onnx file, or none)")
    else:
        bar = residual
        if not residual_path(bar).is_file():
            known = ", ".join(sorted(p.stem for p in RESIDUAL_DIR.glob("*.onnx"))) or "none shipped"
            raise MissingError(
                f"{spec!r}: no bar residual {residual_path(bar)} ({known}; train one with `dwmp train-bar-teacher`)"
            )
    return TeacherConfig(walking_policy=walking, bar_residual=bar, bar_search=BarSearchConfig() if search else None)


def _student(run: str, which: str) -> Policy:
    from dwmp_models.student import StudentPolicy, load_student

    student, norm, _ = load_student(run, which)
    return StudentPolicy(student, norm)


def policy_factory(spec: str, exploration: str = "0") -> Callable[[], Policy]:
    kind, _, arg = spec.partition(":")
    if kind.startswith("teacher+"):
        kind = "teacher"
    if kind not in POLICY_KINDS:
        raise UsageError(
            f"unknown policy {spec!r}; expected one of {', '.join(POLICY_KINDS)} (e.g. 'teacher', 'teacher:ppo', 'student:runs/student_dwmp')"
        )
    if kind == "student":
        run, _, which = arg.partition("@")
        if not run:
            raise UsageError(f"{spec!r}: name the run, e.g. 'student:runs/student_dwmp' (or '...@last')")
        if not Path(run).exists():
            raise MissingError(f"{spec!r}: {run} does not exist (train a student with `dwmp finetune-student --out {run}`)")
        if which not in ("", "best", "last"):
            raise UsageError(f"{spec!r}: the checkpoint is @best or @last, got @{which}")
        if exploration not in ("0", ""):
            raise UsageError("exploration levels perturb the teacher; a student policy takes --exploration 0")
        return functools.partial(_student, run, which or "best")
    return functools.partial(PrivilegedTeacher, teacher_config_of(spec), parse_levels(exploration))


def labeler_factory(spec: str) -> Callable[[], PrivilegedTeacher]:
    """A picklable factory of the exploration-free teacher of ``spec`` (a teacher spec only): the
    labeller of ``dwmp collect --label``."""
    return functools.partial(PrivilegedTeacher, teacher_config_of(spec))


def make_policy(spec: str, exploration: str = "0") -> Policy:
    return policy_factory(spec, exploration)()
