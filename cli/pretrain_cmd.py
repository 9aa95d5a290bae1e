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


#: The proprioception k-step predictors of eval-wm's second table: column -> metric prefix.
PROP_COLUMNS = {"koopman": "koopman_mse", "dmd": "dmd_mse", "dmdc": "dmdc_mse", "copy-last": "copy_last_prop_mse"}


@friendly
@with_configs(**EVAL_WM)
def eval_wm_command(
    cfg: EvalConfig,
    checkpoint: Path = typer.Option(..., help="Run directory (or .pt file) written by `dwmp pretrain`."),
    dataset: Path = typer.Option(..., help="Dataset to evaluate on (ROOT/REPO_ID)."),
    json_out: Path = typer.Option(None, "--json", help="Also write the metrics to this JSON file."),
) -> None:
    """Reconstruction and prediction metrics of a world model, per scene split (and family).

    Depth: posterior reconstruction (mean and worst episode), open-loop imagination beside copying
    the last frame, over valid (non-zero) truth pixels. Proprioception, k steps ahead from every
    anchor: the Koopman model (dwmp) beside the baselines copy-last, DMD (o' = A o + c) and DMDc
    (o' = A o + B a + c, logged actions), the linear ones fitted by least squares on the
    checkpoint's own training episodes (on the evaluated dataset's train part, with a note, when the
    training dataset is not at its recorded path).
    """
    from dwmp_data.locks import writable_file
    from dwmp_data.sampler import FrameStore
    from dwmp_models.checkpoint import load_world_model
    from dwmp_models.evaluate import HORIZONS, evaluate

    if json_out:
        writable_file(json_out, "the metrics JSON")  # before minutes of evaluation
    from dwmp_models.prop_baselines import fit_for_checkpoint

    model, norm, ck = load_world_model(checkpoint)
    store = FrameStore.open(dataset, log=console.print)
    cfg = replace(cfg, val_fraction=ck["train_config"]["val_fraction"])
    try:
        baselines, fit_info = fit_for_checkpoint(ck, store, norm, log=console.print)
    except DatasetError as e:
        console.print(f"no DMD baselines: {e}")
        baselines, fit_info = {}, None
    res = evaluate(model, store, norm, cfg, baselines=baselines)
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
        "baselines_fit": fit_info,
        "groups": res,
    }
    if model.spectrum() is not None:
        result["koopman_spectrum"] = model.spectrum()
    if model.can_imagine:
        result["stream_drift"] = _stream_drift(model, norm, dataset, store, cfg, int(ck["train_config"]["seq_len"]))
    hs = [k for k in HORIZONS if k <= cfg.horizon]
    rows = [
        "depth_mse",
        "depth_mse_max",
        *[f"openloop_mse@{k}" for k in hs],
        *[f"copy_last_mse@{k}" for k in hs],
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
    for g, m in res.items():
        cols = {name: key for name, key in PROP_COLUMNS.items() if any(f"{key}@{k}" in m for k in hs)}
        pt = Table(title=f"proprioception k-step MSE (normalised units), {g} ({m['windows']} win)")
        pt.add_column("k", justify="right")
        for name in cols:
            pt.add_column(name, justify="right")
        for k in hs:
            pt.add_row(str(k), *[f"{m[f'{key}@{k}']:.5f}" if f"{key}@{k}" in m else "-" for key in cols.values()])
        if fit_info:
            pt.caption = (
                f"dmd / dmdc fitted on {fit_info['episodes']} episodes ({fit_info['pairs']} step pairs) of {fit_info['dataset']}"
            )
        out.print(pt)
    if "koopman_spectrum" in result:
        sp = result["koopman_spectrum"]
        out.print(
            f"K spectral radius {sp['spectral_radius']:.4f}; leading |eigenvalues| "
            + " ".join(f"{abs(complex(r, i)):.3f}" for r, i in list(zip(sp["real"], sp["imag"]))[:8])
        )
    if result.get("stream_drift"):
        d = result["stream_drift"]
        out.print(
            f"windowed vs streamed features ({d['window']}-step windows from the zero state, {d['windows']} windows of "
            f"{d['episodes']} episodes), median relative error at offset j: "
            + ", ".join(f"j={j} {v['median']:.3f}" for j, v in d["offsets"].items())
        )
    if json_out:
        write_json_atomic(json_out, result)
        out.print(f"metrics written to {json_out}")


#: Episodes eval-wm streams to measure the windowed-vs-streamed drift (each is encoded whole).
DRIFT_EPISODES = 4


def _stream_drift(model, norm, dataset: Path, store, cfg: EvalConfig, window: int) -> dict | None:
    """:func:`dwmp_models.evaluate.streaming_drift` over the first DRIFT_EPISODES episodes of the evaluated part."""
    import numpy as np

    from dwmp_data.sampler import WindowSampler, read_dataset_episodes
    from dwmp_models.evaluate import streaming_drift
    from dwmp_models.imagination import episode_batch

    eps = WindowSampler(store, seq_len=1, keys=(), part=cfg.part, val_fraction=cfg.val_fraction).episodes[:DRIFT_EPISODES]
    acc: dict[int, list[float]] = {}
    for ep in read_dataset_episodes(dataset, [r["episode_index"] for r in eps]):
        if len(ep) > window:
            for j, v in streaming_drift(model, episode_batch(ep, norm), window).items():
                acc.setdefault(j, []).extend(v.tolist())
    if not acc:
        return None
    offsets = {j: {"median": float(np.median(v)), "p95": float(np.percentile(v, 95))} for j, v in acc.items()}
    return {"window": window, "episodes": len(eps), "windows": len(acc[0]), "offsets": offsets}
