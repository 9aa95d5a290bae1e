"""``dwmp train-bar-teacher``: the bar-crossing residual of the privileged teacher, trained with PPO (issue 12)."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import typer
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

from cli.common import console, friendly, out
from cli.options import Group, with_configs
from dwmp_data.errors import UsageError
from dwmp_data.teachers.bar_residual import BarResidualConfig
from dwmp_data.teachers.bar_training import BarRewardConfig, BarTrainConfig

TRAIN = Group(
    BarTrainConfig,
    "PPO and curriculum",
    omit={"reward": "its weights are the Reward options", "residual": "its scales are the Residual options"},
)


#: Settings a --resume may change: how long and on how many processes, not what is trained.
RESUMABLE = ("iterations", "workers")


def _with_defaults(saved: dict, defaults: dict) -> dict:
    """``saved`` with the settings it lacks (nested ones too) at their ``defaults``."""
    out = dict(defaults)
    for k, v in saved.items():
        out[k] = _with_defaults(v, defaults[k]) if isinstance(v, dict) and isinstance(defaults.get(k), dict) else v
    return out


@friendly
@with_configs(cfg=TRAIN, reward=Group(BarRewardConfig, "Reward", prefix="w_"), residual=Group(BarResidualConfig, "Residual"))
def train_bar_teacher_command(
    cfg: BarTrainConfig,
    reward: BarRewardConfig,
    residual: BarResidualConfig,
    out_dir: Path = typer.Option(
        Path("runs/bar_teacher"),
        "--out",
        help="Run directory: last.pt, model_N.pt, residual.onnx (use it with --policy teacher+OUT/residual.onnx), metrics.jsonl.",
    ),
    resume: bool = typer.Option(
        False,
        "--resume",
        help="Continue the run in --out from last.pt: the same settings, except --iterations (the new total) and "
        "--workers (how the environments are spread over processes does not change what they compute).",
    ),
    init_from: Path | None = typer.Option(
        None,
        "--init-from",
        help="Start a new run from another run's checkpoint (its last.pt or a model_N.pt): networks, optimiser and "
        "curriculum level (held within this run's --d-start..--d-final), with this run's settings (e.g. other --scenes); "
        "iterations count from 0 again.",
    ),
) -> None:
    """Train the teacher's bar-crossing residual with PPO (rsl-rl-lib) in the project's MuJoCo world:
    one-bar scenes of both splits' bands (and, with --scenes, the multi-obstacle families' own
    scenes), every step in contact penalised and episodes ending at the
    scene's target, a fall or a stall, a curriculum from the default bar (or a lowered one,
    --d-start < 0) up to the hard 0.18 m bar. Checkpoints double as exploration levels: an earlier
    model_N.pt is a teacher still in training; --init-from fine-tunes another run's residual."""
    from dwmp_data.teachers.bar_training import train

    cfg = dataclasses.replace(cfg, reward=reward, residual=residual)
    saved = out_dir / "config.json"
    if init_from is not None and resume:
        raise UsageError("--init-from starts a new run; --resume continues one: pass one of them")
    if init_from is not None and not init_from.is_file():
        raise UsageError(f"--init-from {init_from}: no such checkpoint file")
    if resume and saved.exists():
        # Settings a run's config.json predates ran at their defaults.
        before = _with_defaults(json.loads(saved.read_text()), json.loads(json.dumps(dataclasses.asdict(BarTrainConfig()))))
        now = json.loads(json.dumps(dataclasses.asdict(cfg)))
        changed = sorted(k for k in now if k not in RESUMABLE and before.get(k) != now[k])
        if changed:
            raise UsageError(f"--resume with other settings than {saved}: {', '.join(changed)}")
    elif not resume and (out_dir / "last.pt").exists():
        raise UsageError(f"{out_dir} already holds a run; pass --resume to continue it or choose another --out")
    columns = (
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("{task.fields[rate]} env-steps/s"),
        TextColumn("crossed {task.fields[crossed]}"),
        TextColumn("level {task.fields[level]}"),
        TimeElapsedColumn(),
        TextColumn("ETA"),
        TimeRemainingColumn(),
    )
    with Progress(*columns, console=console) as bar:
        task = bar.add_task("bar residual", total=cfg.iterations, rate="-", crossed="-", level=f"{cfg.d_start:.2f}")

        def on_iteration(row):
            bar.update(
                task,
                completed=row["iteration"] + 1,
                rate=f"{row['steps_per_s']:,.0f}",
                crossed=f"{row['crossed']:.2f}",
                level=f"{row['d_max']:.2f}",
            )

        try:
            summary = train(cfg, out_dir, resume=resume, progress=on_iteration, init_from=init_from)
        except KeyboardInterrupt:
            raise typer.Exit(130) from None
    out.print(
        f"{out_dir}: {summary['iterations']} iterations, level {summary['d_max']:.2f}, crossed {summary['crossed']:.2f} ({out_dir}/residual.onnx)"
    )
