"""``dwmp dataset info|validate|merge``: look at a dataset, check it against the wire format, join shards."""

from __future__ import annotations

import json
from pathlib import Path

import typer
from rich.table import Table

from cli.common import console, contacts_table, friendly, out
from dwmp_data.dataset_check import content_hash, dataset_info, episode_info, validate
from dwmp_data.errors import DatasetError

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
    episode: int = typer.Option(
        None,
        "--episode",
        min=0,
        help="Show this episode instead: its metadata and which robot body touched which obstacle, when.",
    ),
) -> None:
    """Episodes, frames, per-family counts, success rates and obstacle contacts, features and size on disk."""
    if episode is not None:
        _episode(path, episode, as_json)
        return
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
    fam = Table(
        title="episodes per family",
        caption="clean success: reached the target without obstacle contact; success: contacts allowed",
    )
    for c in ("family", "episodes", "frames", "clean success", "success (contacts allowed)", "contact"):
        fam.add_column(c, justify="left" if c == "family" else "right")
    for k, v in sorted(info["families"].items()):
        rates = (f"{v[r]:.2f}" for r in ("clean_success_rate", "success_rate", "contact_rate"))
        fam.add_row(k, str(v["episodes"]), str(v["frames"]), *rates)
    out.print(fam)
    ct = contacts_table(
        dict(sorted(info["contacts"].items())),
        {k: v["episodes"] for k, v in info["families"].items()},
        "episodes: how many touched it; steps: in contact, summed; --episode N lists one episode's",
    )
    if ct is not None:
        out.print(ct)
    st = substitutions_table(info["substitutions"])
    if st is not None:
        out.print(st)
    ft = Table(title="features")
    for c in ("feature", "dtype", "shape"):
        ft.add_column(c)
    for k, v in info["features"].items():
        ft.add_row(k, v["dtype"], str(tuple(v["shape"])))
    out.print(ft)
    if hash_:
        out.print(f"content hash {info['content_hash']}")


def substitutions_table(subs: dict[str, dict[str, int]]) -> Table | None:
    """Imported episodes' slots that another source filled (import-mcap records each); None if none."""
    if not subs:
        return None
    t = Table(title="substitutions in imported episodes", caption="slot filled from another source than its own signal")
    for c in ("slot", "filled from", "episodes"):
        t.add_column(c, justify="right" if c == "episodes" else "left")
    for slot, sources in subs.items():
        for source, n in sorted(sources.items()):
            t.add_row(slot, source, str(n))
    return t


def _episode(path: Path, episode: int, as_json: bool) -> None:
    row = episode_info(path, episode)
    if as_json:
        out.print_json(json.dumps(row))
        return
    out.print(
        f"[bold]{path}[/] episode {episode}: {row.get('family')} / {row.get('split')} seed {row.get('seed')}, "
        f"{row['length']} frames, outcome {row.get('outcome')}, {row.get('contact_steps')} contact step(s), "
        f"policy {row.get('policy_id')} ({row.get('phase')}), exploration {row.get('exploration')}",
        highlight=False,
    )
    rec = row.get("import")
    if rec is not None:
        found = ", ".join(f"{r} {t[0] if isinstance(t, list) else t}" for r, t in rec["map"]["topics"].items() if t)
        out.print(f"imported from topics: {found}", highlight=False)
        cam = rec.get("depth_camera")
        if cam is not None:
            k = cam["intrinsics"]
            out.print(
                f"depth camera: {k['width']}x{k['height']} fx {k['fx']:.1f} fy {k['fy']:.1f} cx {k['cx']:.1f} cy {k['cy']:.1f} "
                f"from {cam['from']}, reprojected into the dataset's camera",
                highlight=False,
            )
        st = substitutions_table({k: {v: 1} for k, v in rec.get("substitutions", {}).items()})
        if st is not None:
            out.print(st)
    if row["contacts"] is None:
        out.print("contacts: not recorded (dataset written before dwmp recorded them)")
        return
    if row.get("contact_terminates") is not None:
        out.print(f"collected with --{'' if row['contact_terminates'] else 'no-'}contact-terminates")
    if not row["contacts"]:
        out.print("no obstacle contact")
        return
    t = Table(title="obstacle contacts", caption="steps are frame indices (50 Hz)")
    for c in ("robot body", "obstacle", "first step", "last step", "steps in contact"):
        t.add_column(c, justify="left" if c in ("robot body", "obstacle") else "right")
    for e in row["contacts"]:
        t.add_row(e["body"], e["obstacle"], str(e["first_step"]), str(e["last_step"]), str(e["steps"]))
    out.print(t)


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


@app.command("merge")
@friendly
def merge_command(
    shards: list[Path] = typer.Argument(..., help="Shard datasets written by `dwmp collect --shard K/N`, in any order."),
    out_dir: Path = typer.Option(..., "--out", help="The merged dataset's directory (ROOT/REPO_ID); must not exist."),
) -> None:
    """Join the shards of one collection into one dataset (lerobot's own aggregation), in plan order:
    it holds the same data, with the same `dataset info --hash`, as the unsharded run."""
    from dwmp_data.lerobot_io.merge import merge_shards

    n = merge_shards(out_dir, shards, log=console.print)
    problems = validate(out_dir)
    if problems:
        raise DatasetError(f"the merged dataset {out_dir} is not valid: {problems[0]}")
    out.print(f"{out_dir}: {n} episodes from {len(shards)} shards; content hash {content_hash(out_dir)}")
