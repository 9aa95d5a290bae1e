"""``dwmp scene``: print the record of one scene (what datasets store per episode)."""

from __future__ import annotations

import json

import typer

from cli.common import friendly, out
from dwmp_data.sim.scenes import make_scene


@friendly
def scene_command(
    family: str = typer.Argument(..., help="Obstacle family: ceil | bar | narrow | mbar | mceilbar."),
    split: str = typer.Option("seen", help="seen | unseen."),
    seed: int = typer.Option(0, min=0, help="Scene seed."),
    difficulty: float = typer.Option(0.0, min=0.0, max=1.0, help="0 = default (easy) ... 1 = hard."),
) -> None:
    """Print the scene record for (family, split, seed, difficulty) as JSON."""
    out.print_json(json.dumps(make_scene(family, split, seed, difficulty).to_dict()))
