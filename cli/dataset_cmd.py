"""``dwmp dataset info|validate``: look at a dataset, check it against the wire format."""

from __future__ import annotations

import json
from pathlib import Path

import typer
from rich.table import Table

from cli.common import console, friendly, out
from dwmp_data.dataset_check import content_hash, dataset_info, validate

app = typer.Typer(help="Inspect and check LeRobot datasets written by dwmp.", no_args_is_help=True)


def _size(n: int) -> str:
    for unit in ("B", "KB", "MB", "GB"):
        if n < 1024 or unit == "GB":
            return f"{n:.1f} {unit}" if unit != "B" else f"{n} B"
        n /= 1024
    return str(n)


@app.command("info")
@friendly
def info_command(
    path: Path = typer.Argument(..., help="Dataset directory (ROOT/REPO_ID)."),
    hash_: bool = typer.Option(False, "--hash", help="Also compute the content hash (reads every frame)."),
    as_json: bool = typer.Option(False, "--json", help="Print the summary as JSON instead of tables."),
) -> None:
    """Episodes, frames, per-family counts and success rates, features and size on disk."""
    info = dataset_info(path)
    if hash_:
        info["content_hash"] = content_hash(path)
    if as_json:
        out.print_json(json.dumps(info))
        return
    out.print(
        f"[bold]{info['path']}[/]  {info['episodes']} episodes, {info['frames']} frames at {info['fps']} fps "
        f"({info['frames'] / info['fps']:.0f} s), {_size(info['size_bytes'])} on disk, robot {info['robot_type']}"
    )
    out.print(f"phases {info['phases']}  splits {info['splits']}")
    fam = Table(title="episodes per family")
    for c in ("family", "episodes", "frames", "success", "contact"):
        fam.add_column(c, justify="left" if c == "family" else "right")
    for k, v in sorted(info["families"].items()):
        fam.add_row(k, str(v["episodes"]), str(v["frames"]), f"{v['success_rate']:.2f}", f"{v['contact_rate']:.2f}")
    out.print(fam)
    ft = Table(title="features")
    for c in ("feature", "dtype", "shape"):
        ft.add_column(c)
    for k, v in info["features"].items():
        ft.add_row(k, v["dtype"], str(tuple(v["shape"])))
    out.print(ft)
    if hash_:
        out.print(f"content hash {info['content_hash']}")


@app.command("validate")
@friendly
def validate_command(path: Path = typer.Argument(..., help="Dataset directory (ROOT/REPO_ID).")) -> None:
    """Check schema (wire format), NaN/inf, depth range, timestamps, episode indices and metadata."""
    problems = validate(path)
    if problems:
        console.print(f"[bold red]{path}: {len(problems)} problem(s)[/]")
        for p in problems:
            console.print(f"  - {p}", highlight=False)
        raise typer.Exit(1)
    out.print(f"{path}: valid")
