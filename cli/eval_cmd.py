"""``dwmp eval``: success / contact / fall / timeout rates per obstacle family."""

from __future__ import annotations

from pathlib import Path

import typer
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn
from rich.table import Table

from cli.common import console, friendly, out, write_json_atomic
from cli.policies import make_policy
from dwmp_data.rollout import evaluate, summarise
from dwmp_data.sim.env import EnvConfig
from dwmp_data.sim.scenes import check_split, parse_families


def results_table(summary: dict, title: str) -> Table:
    t = Table(title=title, caption="contact: any obstacle touch; clean: success without contact; steps: mean length")
    for col in ("family", "n", "success", "contact", "fall", "timeout", "clean", "steps"):
        t.add_column(col, justify="right" if col != "family" else "left")
    for fam, s in summary.items():
        t.add_row(fam, str(s["episodes"]), *(f"{s[k]:.2f}" for k in ("success", "contact", "fall", "timeout", "clean_success")),
                  f"{s['mean_steps']:.0f}")  # fmt: skip
    return t


@friendly
def eval_command(
    policy: str = typer.Option("teacher", help="Policy spec: 'teacher' or 'teacher:<walking policy>' (fastsac | ppo)."),
    scenes: str = typer.Option("ceil,bar,narrow,mbar,mceilbar", help="Comma-separated obstacle families."),
    split: str = typer.Option("seen", help="Scene split: seen | unseen (held-out layouts)."),
    episodes: int = typer.Option(20, min=1, help="Episodes per family."),
    seed: int = typer.Option(0, min=0, help="Base seed; episode i of each family uses scene seed seed+i."),
    difficulty: float = typer.Option(0.0, min=0.0, max=1.0, help="0 = default (easy) ... 1 = hard obstacles."),
    exploration: str = typer.Option("0", help="Teacher exploration levels to draw from: '0' (expert), '0,1,2' or 'all'."),
    depth: bool = typer.Option(True, help="Render the depth camera (off: physics and policy only)."),
    contact_terminates: bool = typer.Option(False, help="End an episode at the first obstacle contact."),
    json_out: Path = typer.Option(None, "--json", help="Also write the rates (and every episode) as JSON here."),
) -> None:  # fmt: skip
    """Run a policy across obstacle families and print its outcome rates."""
    families = parse_families(scenes)
    check_split(split)
    pol = make_policy(policy, exploration)
    env_cfg = EnvConfig(render_depth=depth, contact_terminates=contact_terminates)
    total = len(families) * episodes
    columns = (TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(), TextColumn("success {task.fields[sr]}"),
               TimeElapsedColumn(), TextColumn("ETA"), TimeRemainingColumn())  # fmt: skip
    done = {"n": 0, "ok": 0}
    with Progress(*columns, console=console, transient=False) as bar:
        task = bar.add_task(f"eval {policy} {split}", total=total, sr="-")

        def tick(r):
            done["n"] += 1
            done["ok"] += r.outcome == "success"
            bar.update(task, advance=1, sr=f"{done['ok'] / done['n']:.2f}")

        results = evaluate(pol, families, split, episodes, seed, difficulty, env_cfg, progress=tick)
    summary = summarise(results)
    out.print(results_table(summary, f"{policy} on {split} scenes (difficulty {difficulty}, seed {seed})"))
    if json_out:
        write_json_atomic(json_out, {
            "policy": policy, "split": split, "episodes": episodes, "seed": seed, "difficulty": difficulty,
            "exploration": exploration, "depth": depth, "summary": summary,
            "results": [r.__dict__ for r in results],
        })  # fmt: skip
        console.print(f"wrote {json_out}")
