"""``dwmp collect``: teacher (or student) episodes into a LeRobot v3 dataset."""

from __future__ import annotations

import time
from pathlib import Path

import typer
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

from cli.common import console, friendly
from cli.policies import policy_factory
from dwmp_data.collect import CollectPlan, collect_to_dataset
from dwmp_data.lerobot_io import dataset_dir
from dwmp_data.sim.depth import DepthConfig, DepthNoise
from dwmp_data.sim.env import EnvConfig
from dwmp_data.sim.scenes import parse_families


@friendly
def collect_command(
    policy: str = typer.Option("teacher", help="Policy spec: 'teacher' or 'teacher:<walking policy>' (fastsac | ppo)."),
    scenes: str = typer.Option("ceil,bar,narrow,mbar,mceilbar", help="Comma-separated obstacle families, visited round-robin."),
    split: str = typer.Option("seen", help="Scene split: seen | unseen."),
    episodes: int = typer.Option(20, min=1, help="Total episodes the dataset should hold (with --resume: continue up to this)."),
    root: Path = typer.Option(Path("datasets"), help="Dataset root; the dataset goes to ROOT/REPO_ID."),
    repo_id: str = typer.Option("local/teacher_explore", help="Dataset id 'owner/name'."),
    seed: int = typer.Option(0, min=0, help="Base seed: plan item i uses scene seed seed+i (same seed, same data)."),
    difficulty: float = typer.Option(0.0, min=0.0, max=1.0, help="0 = default (easy) ... 1 = hard obstacles."),
    exploration: str = typer.Option("all", help="Exploration levels drawn per episode: 'all', '0' (expert) or e.g. '0,1,2'."),
    workers: int = typer.Option(1, min=0, help="Simulation worker processes (0: simulate in the writer's process)."),
    resume: bool = typer.Option(False, "--resume", help="Continue an interrupted collection to --episodes, same arguments."),
    depth_noise: bool = typer.Option(True, help="Apply the depth noise model (Gaussian, holes)."),
    depth_latency: bool = typer.Option(False, help="Show the policy the previous depth frame (one-frame latency)."),
    contact_terminates: bool = typer.Option(False, help="End an episode at the first obstacle contact."),
    checkpoint_s: float = typer.Option(10.0, min=0.0, help="Seconds between durable checkpoints (0: after every episode)."),
) -> None:  # fmt: skip
    """Collect episodes in simulation and write them as a LeRobot v3 dataset.

    Interrupt with Ctrl-C at any time: the episode in progress is finished and kept, then the
    dataset is finalized and --resume continues. A run killed outright rolls back to its last
    checkpoint (at most --checkpoint-s of work is lost).
    """
    families = parse_families(scenes)
    plan = CollectPlan(tuple(families), split, seed, difficulty)
    factory = policy_factory(policy, exploration)
    noise = DepthNoise(enabled=depth_noise, latency_frames=int(depth_latency))
    env_cfg = EnvConfig(depth=DepthConfig(noise=noise), contact_terminates=contact_terminates)
    path = dataset_dir(root, repo_id)
    columns = (TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(), TextColumn("{task.fields[fps]} frames/s"),
               TextColumn("success {task.fields[sr]}"), TimeElapsedColumn(), TextColumn("ETA"), TimeRemainingColumn())  # fmt: skip
    stats = {"n": 0, "ok": 0, "frames": 0, "t0": time.perf_counter()}
    with Progress(*columns, console=console) as bar:
        task = bar.add_task(f"collect {repo_id}", total=episodes, fps="-", sr="-")

        def tick(ep):
            stats["n"] += 1
            stats["ok"] += ep.meta.outcome == "success"
            stats["frames"] += len(ep)
            rate = stats["frames"] / (time.perf_counter() - stats["t0"])
            bar.update(task, advance=1, fps=f"{rate:,.0f}", sr=f"{stats['ok'] / stats['n']:.2f}")

        def started(already):
            bar.update(task, completed=already)

        res = collect_to_dataset(plan, episodes, factory, env_cfg, workers, path, repo_id, resume=resume,
                                 checkpoint_s=checkpoint_s, on_episode=tick, log=console.print,
                                 on_start=started)  # fmt: skip
    held = res.skipped + res.written
    if res.interrupted:
        console.print(f"[yellow]interrupted[/]: {held} episodes are in {path}; continue with the same command plus --resume")
        raise typer.Exit(130)
    console.print(f"{path}: {held} episodes ({res.written} new, {res.frames} frames)")
