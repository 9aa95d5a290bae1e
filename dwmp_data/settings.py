"""Config fields that carry their own ``--help`` text and range, for every config in the project.

``cli/options.py`` turns such fields into typer options; ``check_settings`` checks the same ranges
for library callers. Here (not in ``dwmp_models``) so that data-side configs use them too.
"""

from __future__ import annotations

from dataclasses import field, fields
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
