"""Shared CLI plumbing: one readable error line and exit status 2 for every failure the user can fix."""

from __future__ import annotations

import functools
import json
import os
from pathlib import Path

import typer
from rich.console import Console
from rich.text import Text

from dwmp_data.errors import DwmpError

console = Console(stderr=True)
out = Console()


def friendly(fn):
    """Turn a :class:`DwmpError` (a failure the user can fix) into ``error: ...`` on stderr and exit
    code 2. Anything else, a plain ValueError from a numpy broadcast included, is a bug and keeps
    its traceback."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except DwmpError as e:
            console.print(Text.assemble(("error:", "bold red"), " ", str(e)), highlight=False)  # no markup in e
            raise typer.Exit(2) from None

    return wrapper


def write_json_atomic(path: Path, data) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(data, indent=2, sort_keys=True))
    tmp.replace(path)
