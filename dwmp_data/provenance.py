"""Which code produced a run: the dwmp version and, in a git checkout, its commit and whether
tracked files had uncommitted edits.

Why: runs of an editable install pick up whatever the checkout holds when they start, so two runs
launched with the same command can differ in code (a teacher default that changed between them
changes every DAgger label). A run dir that records its code shows that; settings alone do not.
"""

from __future__ import annotations

import subprocess
from importlib import metadata
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def _git(*args: str) -> str:
    return subprocess.run(["git", *args], cwd=REPO, capture_output=True, text=True, timeout=30, check=False).stdout.strip()


def code_identity() -> dict:
    """``{"version", "commit", "dirty"}``; commit and dirty are None outside a git checkout."""
    try:
        version = metadata.version("dwmp")
    except metadata.PackageNotFoundError:
        version = None
    commit = dirty = None
    if (REPO / ".git").exists():  # a file in a worktree, a directory in a clone
        try:
            commit = _git("rev-parse", "HEAD") or None
            # uncommitted edits to tracked files mean the commit alone does not identify the code
            dirty = bool(_git("status", "--porcelain", "--untracked-files=no")) if commit else None
        except (OSError, subprocess.SubprocessError):
            commit = dirty = None
    return {"version": version, "commit": commit, "dirty": dirty}


def code_starts(previous: list[dict], at: int, log=None) -> list[dict]:
    """A run's code record with this (re)start appended, at step or iteration ``at``: ``previous``
    from its checkpoint ([] for a new run, or one that predates the record). Settings are checked on
    resume; the code is not (a fix may be why one resumes), but a change is said through ``log``."""
    now = code_identity()
    if previous and log is not None:
        was = previous[-1]
        if (was.get("commit"), was.get("dirty")) != (now["commit"], now["dirty"]):
            log(f"note: this run was last (re)started at commit {_name(was)}; it resumes at {_name(now)}")
    return [*previous, {"from": at, **now}]


def _name(code: dict) -> str:
    return f"{(code.get('commit') or 'unknown')[:10]}{' + uncommitted edits' if code.get('dirty') else ''}"
