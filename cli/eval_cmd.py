"""``dwmp eval``: success / contact / fall / timeout rates per obstacle family."""

from __future__ import annotations

from dataclasses import asdict
from pathlib import Path

import typer
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn
from rich.table import Table

from cli.common import console, friendly, out, write_json_atomic
from cli.options import EVAL_ROLLOUT, RolloutOptions, with_configs
from dwmp_data.rollout import evaluate, summarise


def results_table(summary: dict, title: str) -> Table:
    t = Table(title=title, caption="contact: any obstacle touch; clean: success without contact; steps: mean length")
    for col in ("family", "n", "success", "contact", "fall", "timeout", "clean", "steps"):
        t.add_column(col, justify="right" if col != "family" else "left")
    for fam, s in summary.items():
        t.add_row(
            fam,
            str(s["episodes"]),
            *(f"{s[k]:.2f}" for k in ("success", "contact", "fall", "timeout", "clean_success")),
            f"{s['mean_steps']:.0f}",
        )
    return t


@friendly
@with_configs(rollout=EVAL_ROLLOUT)
def eval_command(
    rollout: RolloutOptions,
    episodes: int = typer.Option(20, min=1, help="Episodes per family."),
    json_out: Path = typer.Option(None, "--json", help="Also write the rates (and every episode) as JSON here."),
) -> None:
    """Run a policy across obstacle families and print its outcome rates."""
    r = rollout
    pol, env_cfg = r.policy_factory()(), r.env_config()
    total = len(r.families) * episodes
    columns = (
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("success {task.fields[sr]}"),
        TimeElapsedColumn(),
        TextColumn("ETA"),
        TimeRemainingColumn(),
    )
    done = {"n": 0, "ok": 0}
    with Progress(*columns, console=console, transient=False) as bar:
        task = bar.add_task(f"eval {r.policy} {r.split}", total=total, sr="-")

        def tick(res):
            done["n"] += 1
            done["ok"] += res.outcome == "success"
            bar.update(task, advance=1, sr=f"{done['ok'] / done['n']:.2f}")

        results = evaluate(pol, list(r.families), r.split, episodes, r.seed, r.difficulty, env_cfg, progress=tick)
    summary = summarise(results)
    out.print(results_table(summary, f"{r.policy} on {r.split} scenes (difficulty {r.difficulty}, seed {r.seed})"))
    if json_out:
        write_json_atomic(
            json_out, {**asdict(rollout), "episodes": episodes, "summary": summary, "results": [r.__dict__ for r in results]}
        )
        console.print(f"wrote {json_out}")
