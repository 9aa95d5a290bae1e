"""``dwmp import-mcap`` and ``dwmp export-mcap``: real G1 logs in, dataset episodes out to Foxglove / Rerun."""

from __future__ import annotations

from pathlib import Path

import typer
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

from cli.common import console, friendly, out
from dwmp_data.errors import ExistsError, UsageError
from dwmp_data.lerobot_io import check_schema, dataset_dir
from dwmp_data.locks import writable_file
from dwmp_data.mcap_io.foxglove_export import export_episode, read_dataset_episode
from dwmp_data.mcap_io.ros2_import import DATASET_CAMERA, ImportOptions, import_logs
from dwmp_data.mcap_io.topic_map import dump_map, load_map
from dwmp_data.spec import CONTROL_HZ


@friendly
def import_mcap_command(
    logs: list[Path] = typer.Argument(None, help="ROS 2 MCAP log(s); each gives one or more episodes (split at gaps)."),
    map_file: Path = typer.Option(
        None,
        "--map",
        help="A preset (unitree-ros2: Unitree's ROS 2 bridge; realsense: the RealSense driver's depth) or a YAML "
        "mapping of topics and joint names. Without it each role takes its default name (see --print-map), else the "
        "one known name of a preset in the log, else the one channel of its message type; an ambiguous role asks for --map. "
        "The depth camera's intrinsics come from the camera_info beside the depth topic, or depth_intrinsics in the map. "
        "A file written by export-mcap carries its own map.",
    ),
    repo_id: str = typer.Option("local/real_g1", help="Dataset id 'owner/name'."),
    root: Path = typer.Option(Path("datasets"), help="Dataset root; the dataset goes to ROOT/REPO_ID."),
    append: bool = typer.Option(False, "--append", help="Add the episodes to an existing dwmp dataset instead of creating one."),
    allow_partial: bool = typer.Option(
        False, "--allow-partial", help="Import the intact part of a truncated or corrupt log instead of refusing it."
    ),
    max_gap: float = typer.Option(
        0.5, "--max-gap", min=0.001, help="Seconds: a longer gap in joint states, IMU, odometry or depth ends an episode."
    ),
    episode_s: float = typer.Option(
        0.0, "--episode-s", min=0.0, help="Also cut episodes into pieces of at most this many seconds (0: only at gaps)."
    ),
    min_episode_s: float = typer.Option(1.0, "--min-episode-s", min=0.0, help="Drop pieces shorter than this many seconds."),
    checkpoint_s: float = typer.Option(10.0, min=0.0, help="Seconds between durable checkpoints while writing."),
    print_map: bool = typer.Option(
        False, "--print-map", help="Print the effective mapping (defaults merged with --map) as YAML and exit."
    ),
) -> None:
    """Import ROS 2 MCAP logs of a real G1 into a LeRobot v3 dataset (phase 'real', 50 Hz wire format).

    Joint states, IMU and odometry are interpolated onto the 50 Hz clock, depth images held at the
    camera's rate and reprojected through their own camera (camera_info) into the dataset's. Every log is converted before anything is written: a bad log changes nothing.
    Which topic fed each role, and every slot filled from another source (a substitution), is
    printed and recorded in each episode's metadata (`dwmp dataset info` shows them).
    """
    tm = load_map(map_file)
    if print_map:
        out.print(dump_map(tm), end="", highlight=False)
        return
    if not logs:
        raise UsageError("give at least one .mcap log (or --print-map)")
    opts = ImportOptions(max_gap_s=max_gap, episode_s=episode_s, min_episode_s=min_episode_s, allow_partial=allow_partial)
    path = dataset_dir(root, repo_id)
    with Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        TextColumn("{task.fields[amount]}"),
        TimeElapsedColumn(),
        console=console,
    ) as bar:
        tasks: dict[object, int] = {}

        def show(key, label: str, done: int, total: int, amount: str) -> None:
            if key not in tasks:
                tasks[key] = bar.add_task(label, total=total, amount="")
            bar.update(tasks[key], completed=done, amount=amount)

        def on_read(p: Path, done: int, total: int) -> None:
            show(p, f"read {p.name}", done, total, f"{done / 1e6:,.1f}/{total / 1e6:,.1f} MB")

        def on_write(done: int, total: int) -> None:
            show("write", f"write {repo_id}", done, total, f"{done:,}/{total:,} frames")

        try:
            res = import_logs(
                list(logs),
                tm,
                path,
                repo_id,
                opts,
                append=append,
                checkpoint_s=checkpoint_s,
                on_read=on_read,
                on_write=on_write,
                log=console.print,
            )
        except KeyboardInterrupt:
            console.print("[yellow]interrupted[/] while reading: nothing was written")
            raise typer.Exit(130) from None
    for lc in res.logs:
        seconds = lc.frames / CONTROL_HZ
        console.print(
            f"{lc.path.name}: {len(lc.episodes)} episode(s), {lc.frames} frames ({seconds:.1f} s)"
            + (f", {lc.dropped} piece(s) under {min_episode_s:g} s dropped" if lc.dropped else ""),
            highlight=False,
        )
        found = ", ".join(
            f"{r} {t}" + ("" if how in ("map", "default name") else f" ({how})") for r, (t, how) in lc.topics.items()
        )
        console.print(f"  topics: {found}" + ("" if lc.map_source == "defaults" else f" (map: {lc.map_source})"), highlight=False)
        if lc.camera is not None:
            cam, how = lc.camera
            console.print(
                f"  depth: {cam.width}x{cam.height} (fx {cam.fx:.1f}, fy {cam.fy:.1f}) from {how}, "
                f"reprojected into the dataset's {DATASET_CAMERA.width}x{DATASET_CAMERA.height} camera",
                highlight=False,
            )
        for slot, source in lc.substitutions.items():
            console.print(f"  substituted: {slot} <- {source}", highlight=False)
        for note in lc.notes:
            console.print(f"  note: {note}", highlight=False)
    if res.interrupted:
        console.print(f"[yellow]interrupted[/]: {res.written} episode(s) were written to {path}")
        raise typer.Exit(130)
    console.print(f"{path}: {res.written} episode(s) written ({res.frames} frames)")


@friendly
def export_mcap_command(
    dataset: Path = typer.Option(..., "--dataset", help="Dataset directory (ROOT/REPO_ID) written by dwmp."),
    episode: int = typer.Option(..., "--episode", min=0, help="Index of the episode to export."),
    out_file: Path = typer.Option(..., "--out", help="MCAP file to write (protobuf, Foxglove schemas)."),
    force: bool = typer.Option(False, "--force", help="Overwrite --out if it already exists."),
) -> None:
    """Export one dataset episode as MCAP for Foxglove or Rerun: joint states, base pose, camera transforms, depth with its calibration, scene, reward."""
    writable_file(out_file, "the MCAP export")  # before reading the dataset: fail fast
    if out_file.exists() and not force:
        raise ExistsError(f"{out_file} already exists; pass --force to overwrite it")
    check_schema(dataset)
    ep = read_dataset_episode(dataset, episode, log=console.print)
    res = export_episode(ep, out_file, force=force, source=f"{dataset}#episode{episode}")
    console.print(
        f"{res.path}: episode {episode} ({ep.meta.family}, {ep.meta.phase}), {res.frames} frames, "
        f"{sum(res.messages.values())} messages on {len(res.messages)} topics, {res.bytes / 1e6:.1f} MB. "
        f"Open it in Foxglove, or `rerun {res.path}`",
        highlight=False,
    )
