"""Typer options generated from config dataclasses, so each default and help text is written once.

A config field made with :func:`dwmp_data.settings.setting` carries its help text and range in its
metadata. :func:`with_configs` gives a command one option per field of each :class:`Group` and calls
it with the built configs instead. Tuples are comma lists on the command line ("8,16,32,64"),
``tuple | None`` an optional comma list, bools ``--x/--no-x`` flags. A group names the fields a
command sets itself (``omit``, with the reason), its deliberate departures from the dataclass
defaults (``defaults``) and the help texts that say why such a default is what it is (``helps``),
so all are visible in one place and checked by tests/test_cli_options.py.
"""

from __future__ import annotations

import functools
import inspect
import types
import typing
from collections.abc import Callable, Mapping
from dataclasses import MISSING, Field, dataclass, field, fields
from typing import Any, Optional

import typer
from rich.markup import escape

from cli.policies import policy_factory
from dwmp_data.assets import POLICIES
from dwmp_data.collect import CONTACT_TERMINATES
from dwmp_data.errors import UsageError
from dwmp_data.policy import Policy
from dwmp_data.settings import check_settings, setting
from dwmp_data.sim.depth import DepthConfig, DepthNoise
from dwmp_data.sim.env import EnvConfig
from dwmp_data.sim.scenes import FAMILIES, check_split, parse_families


def _tuple_args(tp) -> tuple | None:
    """Element types of ``tuple[...]`` / ``tuple[...] | None``, else None."""
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        tp = next(a for a in typing.get_args(tp) if a is not type(None))
    return typing.get_args(tp) if typing.get_origin(tp) is tuple else None


def _optional(tp) -> bool:
    return typing.get_origin(tp) in (typing.Union, types.UnionType) and type(None) in typing.get_args(tp)


def to_cli(value, tp):
    """A field value as its option's default: tuples become comma lists."""
    if value is None or _tuple_args(tp) is None:
        return value
    return ",".join(str(v) for v in value)


def from_cli(value, tp, option: str):
    """An option's parsed value back as the field's value (the inverse of :func:`to_cli`)."""
    args = _tuple_args(tp)
    if args is None or value is None:
        return value
    items = [t.strip() for t in value.split(",") if t.strip()]
    if not items and _optional(tp):
        return None
    elem, variable = args[0], args[-1] is Ellipsis
    if not items or (not variable and len(items) != len(args)):
        want = "one or more" if variable else str(len(args))
        raise UsageError(f"{option} takes {want} comma-separated {elem.__name__} values, got {value!r}")
    try:
        return tuple(elem(t) for t in items)
    except ValueError:
        raise UsageError(f"{option}: {value!r} is not a comma-separated list of {elem.__name__}") from None


@dataclass(frozen=True)
class Group:
    """One config dataclass surfaced as options of one command.

    ``prefix`` goes before every option name ("val_" -> --val-context); ``rename`` maps a field to
    its option name (kind -> model); ``omit`` maps a field the command sets itself to the reason;
    ``defaults`` holds this command's own default where it differs from the dataclass on purpose;
    ``helps`` this command's own help text for a field, where its default needs its reason said.
    """

    cls: type
    panel: str
    prefix: str = ""
    rename: Mapping[str, str] = field(default_factory=dict)
    omit: Mapping[str, str] = field(default_factory=dict)
    defaults: Mapping[str, Any] = field(default_factory=dict)
    helps: Mapping[str, str] = field(default_factory=dict)

    def __post_init__(self):
        names = {f.name for f in fields(self.cls)}
        for what, keys in (("rename", self.rename), ("omit", self.omit), ("defaults", self.defaults), ("helps", self.helps)):
            assert set(keys) <= names, f"{self.cls.__name__} has no field(s) {sorted(set(keys) - names)} ({what})"
        assert all(self.omit.values()), "say why a field is no option"

    def option_fields(self) -> list[Field]:
        return [f for f in fields(self.cls) if f.name not in self.omit]

    def param(self, f: Field) -> str:
        """The command's parameter name for field ``f`` (its option is ``--`` + this, dashed)."""
        return self.rename.get(f.name, self.prefix + f.name)

    def option(self, f: Field) -> str:
        return "--" + self.param(f).replace("_", "-")

    def default(self, f: Field):
        assert f.default is not MISSING, f"{self.cls.__name__}.{f.name} needs a default to be an option"
        return self.defaults.get(f.name, f.default)

    def help(self, f: Field) -> str:
        """Literal text: typer renders help as rich markup, where ``[z_prop, z_vis]`` would vanish as a tag."""
        return escape(self.helps.get(f.name, f.metadata.get("help")))

    def parameter(self, f: Field) -> inspect.Parameter:
        tp = typing.get_type_hints(self.cls)[f.name]
        meta, name = f.metadata, self.option(f)
        assert meta.get("help"), f"{self.cls.__name__}.{f.name} has no help text (use dwmp_data.settings.setting)"
        kw: dict[str, Any] = {"help": self.help(f), "rich_help_panel": self.panel}
        if tp is bool:
            decls, annotation = (f"{name}/--no-{name[2:]}",), bool
        elif _tuple_args(tp) is not None:
            decls, annotation = (name,), Optional[str] if _optional(tp) else str  # noqa: UP045 (typer reads Optional[...] at run time)
        else:
            decls, annotation = (name,), tp
            kw.update({k: meta[k] for k in ("min", "max") if meta.get(k) is not None})
        option = typer.Option(to_cli(self.default(f), tp), *decls, **kw)
        return inspect.Parameter(self.param(f), inspect.Parameter.KEYWORD_ONLY, default=option, annotation=annotation)

    def build(self, values: Mapping[str, Any]):
        """The config from parsed option values (keyed by parameter name); omitted fields keep their defaults."""
        hints = typing.get_type_hints(self.cls)
        return self.cls(**{f.name: from_cli(values[self.param(f)], hints[f.name], self.option(f)) for f in self.option_fields()})


def build_configs(groups: Mapping[str, Group], values: Mapping[str, Any]) -> dict[str, Any]:
    return {key: g.build(values) for key, g in groups.items()}


def with_configs(**groups: Group) -> Callable:
    """Decorate a command taking one keyword per group: its options become the groups' fields, and it is
    called with the built configs. Put it under ``@friendly``, so that a config's own checks print as one line."""

    def wrap(fn: Callable) -> Callable:
        hints = typing.get_type_hints(fn)
        own = [
            p.replace(annotation=hints.get(p.name, p.annotation), kind=inspect.Parameter.KEYWORD_ONLY)
            for p in inspect.signature(fn).parameters.values()
            if p.name not in groups
        ]
        made = [g.parameter(f) for g in groups.values() for f in g.option_fields()]
        params = own + made
        dup = sorted({p.name for p in params if [q.name for q in params].count(p.name) > 1})
        assert not dup, f"{fn.__name__}: option(s) {dup} defined twice"
        generated = {p.name for p in made}

        @functools.wraps(fn)
        def command(**values):
            configs = build_configs(groups, values)
            return fn(**{k: v for k, v in values.items() if k not in generated}, **configs)

        command.__signature__ = inspect.Signature(params)
        command.__annotations__ = {p.name: p.annotation for p in params}
        command.option_groups = dict(groups)
        return command

    return wrap


@dataclass(frozen=True)
class RolloutOptions:
    """What ``dwmp collect`` and ``dwmp eval`` share: the policy, the scenes and the simulated sensors."""

    policy: str = setting(
        "teacher",
        f"Policy spec: 'teacher' or 'teacher:<walking policy>' ({' | '.join(sorted(POLICIES))}), with its default bar residual (none yet); '+bar_wip' the shipped one in training, "
        "'+none' for the walking policy alone at bars, '+FILE.onnx' for a residual of `dwmp train-bar-teacher` (e.g. an earlier checkpoint); "
        "a final '+search' searches over the residual's actions with the simulator near a bar (teacher+bar_wip+search: slower, cleaner).",
    )
    scenes: str = setting(",".join(FAMILIES), "Comma-separated obstacle families (collect visits them round-robin).")
    split: str = setting("seen", "Scene split: seen | unseen (held-out layouts).")
    seed: int = setting(0, "Base seed; scene seeds count up from it (same seed, same episodes).", min=0)
    difficulty: float = setting(0.0, "0 = default (easy) ... 1 = hard obstacles.", min=0.0, max=1.0)
    exploration: str = setting("0", "Teacher exploration levels drawn per episode: '0' (expert), e.g. '0,1,2', or 'all'.")
    depth: bool = setting(True, "Render the depth camera (off: physics and policy only).")
    depth_noise: bool = setting(True, "Apply the depth noise model (Gaussian, holes).")
    depth_latency: bool = setting(False, "Show the policy the previous depth frame (one-frame latency).")
    contact_terminates: bool = setting(False, "End an episode at the first obstacle contact, as the paper's Phase 1 does.")

    def __post_init__(self):
        check_settings(self)
        parse_families(self.scenes)
        check_split(self.split)

    @property
    def families(self) -> tuple[str, ...]:
        return tuple(parse_families(self.scenes))

    def env_config(self) -> EnvConfig:
        noise = DepthNoise(enabled=self.depth_noise, latency_frames=int(self.depth_latency))
        return EnvConfig(depth=DepthConfig(noise=noise), render_depth=self.depth, contact_terminates=self.contact_terminates)

    def policy_factory(self) -> Callable[[], Policy]:
        """A picklable factory (collection builds the policy inside each worker)."""
        return policy_factory(self.policy, self.exploration)


#: ``dwmp eval`` scores the expert by default, and lets contacts go on: one run gives both success rates.
EVAL_ROLLOUT = Group(
    RolloutOptions,
    "Rollout",
    helps={
        "contact_terminates": "End an episode at the first obstacle contact. Off by default here: contacts are "
        "counted either way, so one run reports both clean success (no contact, as the paper counts it) and "
        "success with contacts allowed."
    },
)
#: ``dwmp collect`` explores by default (the world model must see off-expert states), always renders
#: depth, and ends episodes at the first obstacle contact as the paper's Phase 1 does.
COLLECT_ROLLOUT = Group(
    RolloutOptions,
    "Rollout",
    defaults={"exploration": "all", "contact_terminates": CONTACT_TERMINATES},
    omit={"depth": "a dataset records the depth camera, so collect always renders it"},
    helps={
        "contact_terminates": "End an episode at the first obstacle contact, as the paper's Phase 1 collection "
        "does (on by default here); --no-contact-terminates also records what follows a touch. Stored with "
        "every episode: --resume must keep it."
    },
)
