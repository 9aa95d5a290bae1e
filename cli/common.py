"""Shared CLI plumbing: one readable error line and a non-zero exit for every expected failure."""

from __future__ import annotations

import functools
import json
import os
from pathlib import Path

import typer
from rich.console import Console
from rich.text import Text

from dwmp_data.assets import AssetError
from dwmp_data.lerobot_io import DatasetError
from dwmp_data.sim.scenes import SceneError

console = Console(stderr=True)
out = Console()

#: Failures a user can fix; anything else is a bug and keeps its traceback.
USER_ERRORS = (AssetError, SceneError, ValueError, FileNotFoundError, FileExistsError)


def friendly(fn):
    """Turn user errors into ``error: ...`` on stderr and exit code 2."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except USER_ERRORS as e:
            console.print(Text.assemble(("error:", "bold red"), " ", str(e)), highlight=False)  # no markup in e
            raise typer.Exit(2) from None

    return wrapper


def write_json_atomic(path: Path, data) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(data, indent=2, sort_keys=True))
    tmp.replace(path)
