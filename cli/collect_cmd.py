"""``dwmp collect``: teacher (or student) episodes into a LeRobot v3 dataset."""

from __future__ import annotations

import time
from pathlib import Path

import typer
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

from cli.common import console, friendly
from cli.options import COLLECT_ROLLOUT, RolloutOptions, with_configs
from cli.policies import labeler_factory
from dwmp_data.collect import CollectPlan, collect_to_dataset, parse_shard, shard_range
from dwmp_data.lerobot_io import dataset_dir
from dwmp_data.rollout import is_clean_success


@friendly
@with_configs(rollout=COLLECT_ROLLOUT)
def collect_command(
    rollout: RolloutOptions,
    episodes: int = typer.Option(20, min=1, help="Total episodes the dataset should hold (with --resume: continue up to this)."),
    root: Path = typer.Option(Path("datasets"), help="Dataset root; the dataset goes to ROOT/REPO_ID."),
    repo_id: str = typer.Option("local/teacher_explore", help="Dataset id 'owner/name'."),
    workers: int = typer.Option(1, min=0, help="Simulation worker processes (0: simulate in the writer's process)."),
    resume: bool = typer.Option(False, "--resume", help="Continue an interrupted collection to --episodes, same arguments."),
    checkpoint_s: float = typer.Option(10.0, min=0.0, help="Seconds between durable checkpoints (0: after every episode)."),
    shard: str = typer.Option(
        None,
        help="K/N: collect only the K-th (0..N-1) contiguous share of the --episodes plan items, a complete "
        "dataset of its own, e.g. one per SLURM array task; join them with `dwmp dataset merge`.",
    ),
    label: str = typer.Option(
        None,
        help="Teacher spec (e.g. 'teacher'): also store, for every frame, that teacher's exploration-free action for "
        "the state (action.teacher, a DAgger label shadowing what was executed). A student cloning an exploring "
        "teacher's dataset then imitates the expert's answer in its off-expert states, not the noise executed there; "
        "`dwmp finetune-student` clones the labels when a D_teacher has them (--clone). Works for a student --policy too. "
        "A dataset is labelled throughout or not at all: --resume needs the same choice.",
    ),
) -> None:
    """Collect episodes in simulation and write them as a LeRobot v3 dataset.

    An episode ends at the first obstacle contact, as in the paper's Phase 1, unless
    --no-contact-terminates; every episode records which robot body touched which obstacle, when.

    Interrupt with Ctrl-C at any time: the episode in progress is finished and kept, then the
    dataset is finalized and --resume continues. A run killed outright rolls back to its last
    checkpoint (at most --checkpoint-s of work is lost).
    """
    plan = CollectPlan(rollout.families, rollout.split, rollout.seed, rollout.difficulty)
    share = parse_shard(shard)
    factory, env_cfg = rollout.policy_factory(), rollout.env_config()
    labels = labeler_factory(label) if label is not None else None
    path = dataset_dir(root, repo_id)
    columns = (
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("{task.fields[fps]} frames/s"),
        TextColumn("clean success {task.fields[clean]} (contacts allowed {task.fields[sr]})"),
        TimeElapsedColumn(),
        TextColumn("ETA"),
        TimeRemainingColumn(),
    )
    stats = {"n": 0, "ok": 0, "clean": 0, "frames": 0, "t0": time.perf_counter()}
    with Progress(*columns, console=console) as bar:
        task = bar.add_task(f"collect {repo_id}", total=len(shard_range(episodes, share)), fps="-", sr="-", clean="-")

        def tick(ep):
            stats["n"] += 1
            stats["ok"] += ep.meta.outcome == "success"
            stats["clean"] += is_clean_success(ep.meta.outcome, ep.meta.contact_steps)
            stats["frames"] += len(ep)
            rate = stats["frames"] / (time.perf_counter() - stats["t0"])
            n = stats["n"]
            bar.update(task, advance=1, fps=f"{rate:,.0f}", sr=f"{stats['ok'] / n:.2f}", clean=f"{stats['clean'] / n:.2f}")

        def started(already):
            bar.update(task, completed=already)

        res = collect_to_dataset(
            plan,
            episodes,
            factory,
            env_cfg,
            workers,
            path,
            repo_id,
            resume=resume,
            checkpoint_s=checkpoint_s,
            on_episode=tick,
            log=console.print,
            on_start=started,
            shard=share,
            labeler_factory=labels,
        )
    if res.interrupted:
        console.print(f"[yellow]interrupted[/]: {res.total} episodes are in {path}; continue with the same command plus --resume")
        raise typer.Exit(130)
    msg = f"{path}: {res.total} episodes ({res.written} new, {res.frames} frames)"
    if res.total > len(shard_range(episodes, share)):
        msg += f"; --episodes {episodes} asks for plan items the dataset already holds: pass more to add episodes"
    if stats["n"]:
        n = stats["n"]
        ends = "episodes end at the first obstacle contact" if env_cfg.contact_terminates else "contact does not end an episode"
        msg += (
            f"; new episodes: clean success {stats['clean'] / n:.2f}, success with contacts allowed {stats['ok'] / n:.2f} "
            f"({ends})"
        )
    console.print(msg)
