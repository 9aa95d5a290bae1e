"""``dwmp eval``: clean success, success with contacts allowed, contact / fall / timeout rates per obstacle family."""

from __future__ import annotations

from dataclasses import asdict
from pathlib import Path

import typer
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn
from rich.table import Table

from cli.common import console, contacts_table, friendly, out, write_json_atomic
from cli.options import EVAL_ROLLOUT, RolloutOptions, with_configs
from dwmp_data.locks import writable_file
from dwmp_data.rollout import contact_summary, evaluate, summarise

#: Contact rows shown per family (the rest are in --json).
CONTACT_ROWS = 5


def results_table(summary: dict, title: str) -> Table:
    t = Table(
        title=title,
        caption="clean success: reached the target without touching an obstacle (as the paper counts success); "
        "success: reached it, contacts allowed; contact: any obstacle touch; steps: mean length",
    )
    for col in ("family", "n", "clean success", "success (contacts allowed)", "contact", "fall", "timeout", "steps"):
        t.add_column(col, justify="right" if col != "family" else "left")
    for fam, s in summary.items():
        t.add_row(
            fam,
            str(s["episodes"]),
            *(f"{s[k]:.2f}" for k in ("clean_success", "success", "contact", "fall", "timeout")),
            f"{s['mean_steps']:.0f}",
        )
    return t


@friendly
@with_configs(rollout=EVAL_ROLLOUT)
def eval_command(
    rollout: RolloutOptions,
    episodes: int = typer.Option(20, min=1, help="Episodes per family."),
    json_out: Path = typer.Option(
        None,
        "--json",
        help="Also write the rates, the contact breakdown and every episode (with its contact events) as JSON here.",
    ),
) -> None:
    """Run a policy across obstacle families and print its outcome rates, clean success first."""
    r = rollout
    pol, env_cfg = r.policy_factory()(), r.env_config()
    total = len(r.families) * episodes
    columns = (
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("clean success {task.fields[clean]} (contacts allowed {task.fields[sr]})"),
        TimeElapsedColumn(),
        TextColumn("ETA"),
        TimeRemainingColumn(),
    )
    if json_out:
        writable_file(json_out, "the results JSON")  # before the episodes are simulated
    done = {"n": 0, "ok": 0, "clean": 0}
    with Progress(*columns, console=console, transient=False) as bar:
        task = bar.add_task(f"eval {r.policy} {r.split}", total=total, sr="-", clean="-")

        def tick(res):
            done["n"] += 1
            done["ok"] += res.outcome == "success"
            done["clean"] += res.clean_success
            bar.update(task, advance=1, sr=f"{done['ok'] / done['n']:.2f}", clean=f"{done['clean'] / done['n']:.2f}")

        results = evaluate(pol, list(r.families), r.split, episodes, r.seed, r.difficulty, env_cfg, progress=tick)
    summary, contacts = summarise(results), contact_summary(results)
    out.print(results_table(summary, f"{r.policy} on {r.split} scenes (difficulty {r.difficulty}, seed {r.seed})"))
    table = contacts_table(
        contacts,
        {f: s["episodes"] for f, s in summary.items()},
        "episodes: how many touched it; steps: control steps in contact, summed",
        limit=CONTACT_ROWS,
        more="--json",
    )
    if table is not None:
        out.print(table)
    if json_out:
        write_json_atomic(
            json_out,
            {
                **asdict(rollout),
                "episodes": episodes,
                "summary": summary,
                "contacts": contacts,
                "results": [asdict(x) for x in results],
            },
        )
        console.print(f"wrote {json_out}")
