"""``dwmp pretrain`` and ``dwmp eval-wm``: Phase-1 world-model training and its metrics."""

from __future__ import annotations

import os
from dataclasses import replace
from pathlib import Path

import typer
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn
from rich.table import Table

from cli.common import console, friendly, out, write_json_atomic
from cli.options import Group, with_configs
from dwmp_data.errors import DatasetError, UsageError
from dwmp_data.features import DEPTH_KEY
from dwmp_data.lerobot_io import depth_shape_of, read_info
from dwmp_models.config import EvalConfig, PretrainConfig, WorldModelConfig

SHOWN = ("loss", "koopman", "rssm", "depth_mse", "kl")


#: ``dwmp pretrain``'s options: every field of these configs but the ones ``omit`` names.
PRETRAIN = {
    "model": Group(
        WorldModelConfig,
        "Model",
        rename={"kind": "model"},
        omit={"depth_shape": "data, not a hyperparameter: taken from the dataset's depth feature"},
    ),
    "train": Group(PretrainConfig, "Training"),
    "val": Group(
        EvalConfig,
        "Validation",
        prefix="val_",
        omit={
            "part": "validation scores the held-out episodes ('val') by definition",
            "val_fraction": "the held-out share is training's --val-fraction",
        },
    ),
}
#: ``dwmp eval-wm`` scores every episode by default: it is mostly run on another dataset (unseen layouts).
EVAL_WM = {
    "cfg": Group(
        EvalConfig,
        "Evaluation",
        defaults={"part": "all"},
        omit={"val_fraction": "read from the checkpoint, so --part val is the run's own held-out part"},
    )
}


@friendly
@with_configs(**PRETRAIN)
def pretrain_command(
    model: WorldModelConfig,
    train: PretrainConfig,
    val: EvalConfig,
    dataset: Path = typer.Option(..., help="LeRobot dataset directory written by `dwmp collect` (ROOT/REPO_ID)."),
    out_dir: Path = typer.Option(
        Path("runs/wm_dwmp"), "--out", help="Run directory: checkpoint last.pt, metrics.csv, val.jsonl, tb/."
    ),
    resume: bool = typer.Option(False, "--resume", help="Continue the run in --out from its checkpoint (same settings)."),
) -> None:
    """Pretrain a world model offline on collected episodes (the paper's Phase 1).

    Ctrl-C (or SIGTERM) stops at the next step boundary with a checkpoint; --resume continues to
    the same result as an uninterrupted run. Runs under `torchrun --nproc-per-node N` as DDP.
    """
    from dwmp_models.pretrain import pretrain

    shape = depth_shape_of(read_info(dataset))
    if shape is None:
        raise DatasetError(f"{dataset} has no depth feature {DEPTH_KEY!r}; the world models learn from depth")
    mcfg, ecfg = replace(model, depth_shape=shape), replace(val, val_fraction=train.val_fraction)
    columns = (
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("{task.fields[rate]} win-steps/s"),
        TextColumn("{task.fields[terms]}"),
        TimeElapsedColumn(),
        TextColumn("ETA"),
        TimeRemainingColumn(),
    )
    quiet = int(os.environ.get("RANK", "0")) != 0
    with Progress(*columns, console=console, disable=quiet) as bar:
        task = bar.add_task(f"pretrain {mcfg.kind}", total=train.steps, rate="-", terms="")

        def on_log(row):
            terms = " ".join(f"{k} {row[k]:.4g}" for k in SHOWN if k in row)
            bar.update(task, completed=row["step"], rate=f"{row['window_steps_per_s']:,.0f}", terms=terms)

        try:
            summary = pretrain(dataset, out_dir, mcfg, train, ecfg, resume=resume, on_log=on_log, log=console.print)
        except KeyboardInterrupt:
            raise typer.Exit(130) from None
    if quiet:
        return
    held_out = summary["val"].get("all", {})
    msg = f"{out_dir}: step {summary['step']}" + (
        f", val depth MSE {held_out['depth_mse']:.5f}" if "depth_mse" in held_out else ""
    )
    if "koopman_spectrum" in summary:
        msg += f", K spectral radius {summary['koopman_spectrum']['spectral_radius']:.4f}"
    out.print(msg)


@friendly
@with_configs(**EVAL_WM)
def eval_wm_command(
    cfg: EvalConfig,
    checkpoint: Path = typer.Option(..., help="Run directory (or .pt file) written by `dwmp pretrain`."),
    dataset: Path = typer.Option(..., help="Dataset to evaluate on (ROOT/REPO_ID)."),
    json_out: Path = typer.Option(None, "--json", help="Also write the metrics to this JSON file."),
) -> None:
    """Reconstruction and prediction metrics of a world model, per scene split (and family)."""
    from dwmp_data.sampler import FrameStore
    from dwmp_models.checkpoint import load_world_model
    from dwmp_models.evaluate import HORIZONS, evaluate

    model, norm, ck = load_world_model(checkpoint)
    store = FrameStore.open(dataset, log=console.print)
    cfg = replace(cfg, val_fraction=ck["train_config"]["val_fraction"])
    res = evaluate(model, store, norm, cfg)
    if not res:
        raise UsageError(f"{dataset} has no {cfg.part} windows of {cfg.seq_len} steps (try --part all or a shorter --horizon)")
    result = {
        "checkpoint": str(checkpoint),
        "model": ck["model_config"]["kind"],
        "step": ck["step"],
        "dataset": str(dataset),
        "part": cfg.part,
        "context": cfg.context,
        "horizon": cfg.horizon,
        "groups": res,
    }
    if model.spectrum() is not None:
        result["koopman_spectrum"] = model.spectrum()
    hs = [k for k in HORIZONS if k <= cfg.horizon]
    rows = [
        "depth_mse",
        *[f"openloop_mse@{k}" for k in hs],
        *[f"copy_last_mse@{k}" for k in hs],
        *[f"koopman_mse@{k}" for k in hs],
        *[f"prop_pred_mse@{k}" for k in hs],
    ]
    rows = [r for r in rows if any(r in m for m in res.values())]
    t = Table(title=f"{result['model']} @ step {result['step']} on {dataset} ({cfg.part})")
    t.add_column("metric")
    for g in res:
        t.add_column(f"{g} ({res[g]['windows']} win)", justify="right")
    for r in rows:
        t.add_row(r, *[f"{res[g][r]:.5f}" if r in res[g] else "-" for g in res])
    out.print(t)
    if "koopman_spectrum" in result:
        sp = result["koopman_spectrum"]
        out.print(
            f"K spectral radius {sp['spectral_radius']:.4f}; leading |eigenvalues| "
            + " ".join(f"{abs(complex(r, i)):.3f}" for r, i in list(zip(sp["real"], sp["imag"]))[:8])
        )
    if json_out:
        write_json_atomic(json_out, result)
        out.print(f"metrics written to {json_out}")
