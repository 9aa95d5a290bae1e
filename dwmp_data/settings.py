"""Config fields that carry their own ``--help`` text and range, for every config in the project.

``cli/options.py`` turns such fields into typer options; ``check_settings`` checks the same ranges
for library callers. Here (not in ``dwmp_models``) so that data-side configs use them too.
"""

from __future__ import annotations

from dataclasses import field, fields, is_dataclass, replace
from typing import Any

from dwmp_data.errors import UsageError


def setting(default: Any, help: str, *, min: float | None = None, max: float | None = None) -> Any:
    """A config field with its ``--help`` text and optional inclusive range (read by cli/options.py)."""
    return field(default=default, metadata={"help": help, "min": min, "max": max})


def check_settings(cfg) -> None:
    """Raise UsageError naming the first field of ``cfg`` outside its :func:`setting` range."""
    for f in fields(cfg):
        lo, hi, v = f.metadata.get("min"), f.metadata.get("max"), getattr(cfg, f.name)
        if (lo is not None and v < lo) or (hi is not None and v > hi):
            rng = f"in [{lo}, {hi}]" if lo is not None and hi is not None else f">= {lo}" if lo is not None else f"<= {hi}"
            raise UsageError(f"{f.name} must be {rng}, got {v}")


def check_choice(value: str, choices: tuple[str, ...], what: str) -> None:
    if value not in choices:
        raise UsageError(f"unknown {what} {value!r}; choose one of {', '.join(choices)}")


def with_overrides(cfg, pairs: list[str]):
    """``cfg`` (a frozen dataclass) with ``PATH=VALUE`` overrides, PATH a field or a dotted path
    into nested configs (``planner.crouch_lead=0.8``); each VALUE is read as its field's current
    type, so a benchmark can vary one setting of a config it does not otherwise expose."""
    for pair in pairs:
        path, eq, value = pair.partition("=")
        if not eq or not path or not value:
            raise UsageError(f"{pair!r}: expected PATH=VALUE (e.g. planner.crouch_lead=0.8)")
        cfg = _override(cfg, path.split("."), value, pair)
    return cfg


def _override(cfg, names: list[str], value: str, pair: str):
    head, rest = names[0], names[1:]
    known = {f.name for f in fields(cfg)}
    if head not in known:
        raise UsageError(f"{pair!r}: {type(cfg).__name__} has no setting {head!r}; it has {', '.join(sorted(known))}")
    cur = getattr(cfg, head)
    if rest:
        if cur is None or not is_dataclass(cur):
            raise UsageError(f"{pair!r}: {head} is {cur!r}, not a config with settings of its own")
        return replace(cfg, **{head: _override(cur, rest, value, pair)})
    if is_dataclass(cur):
        raise UsageError(f"{pair!r}: {head} is a config; name one of its settings ({head}.NAME=VALUE)")
    kind = type(cur)
    try:
        if kind is bool:
            if value.lower() not in ("1", "0", "true", "false", "yes", "no"):
                raise ValueError(value)
            new = value.lower() in ("1", "true", "yes")
        elif kind in (int, float, str):
            new = kind(value)
        else:
            raise UsageError(f"{pair!r}: {head} holds a {kind.__name__}, which cannot be set from text")
    except ValueError:
        raise UsageError(f"{pair!r}: {head} takes a {kind.__name__}, got {value!r}") from None
    return replace(cfg, **{head: new})
