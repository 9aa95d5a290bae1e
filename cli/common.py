"""Shared CLI plumbing: one readable error line and exit status 2 for every failure the user can fix."""

from __future__ import annotations

import functools
import inspect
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


def reflow_help(app: typer.Typer) -> None:
    """Join each paragraph of every command's docstring into one line, recursively through sub-apps.

    Typer's rich help keeps a docstring's line breaks after its first paragraph, so the help broke at the
    source's line ends instead of the terminal's width. Markdown mode would reflow too, but it eats
    ``<walking policy>``-style placeholders as HTML.
    """
    for info in app.registered_commands:
        doc = info.help or inspect.getdoc(info.callback) or ""
        info.help = "\n\n".join(" ".join(p.split()) for p in doc.split("\n\n"))
    for group in app.registered_groups:
        reflow_help(group.typer_instance)


def write_json_atomic(path: Path, data) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(data, indent=2, sort_keys=True))
    tmp.replace(path)


def contacts_table(
    contacts: dict[str, list[dict]], episodes: dict[str, int], caption: str, limit: int | None = None, more: str = ""
):
    """Which robot bodies touched which obstacles, per family (rows of
    :func:`dwmp_data.sim.contacts.contact_breakdown`, ``episodes`` per family), at most ``limit``
    rows a family (the rest pointed to ``more``); None when nothing was touched."""
    from rich.table import Table

    if not any(contacts.values()):
        return None
    t = Table(title="obstacle contacts", caption=caption)
    for col in ("family", "obstacle", "robot body", "episodes", "steps"):
        t.add_column(col, justify="right" if col in ("episodes", "steps") else "left")
    for fam, rows in contacts.items():
        for r in rows[:limit]:
            t.add_row(fam, r["obstacle"], r["body"], f"{r['episodes']}/{episodes[fam]}", str(r["steps"]))
        if limit is not None and len(rows) > limit:
            t.add_row(fam, f"... {len(rows) - limit} more ({more})", "", "", "")
    return t
