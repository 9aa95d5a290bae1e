"""``dwmp pretrain`` and ``dwmp eval-wm``: Phase-1 world-model training and its metrics."""

from __future__ import annotations

from pathlib import Path

import typer
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn
from rich.table import Table

from cli.common import console, friendly, out, write_json_atomic


def _csv(text: str | None) -> tuple[str, ...] | None:
    return tuple(t.strip() for t in text.split(",") if t.strip()) if text else None


SHOWN = ("loss", "koopman", "rssm", "depth_mse", "kl")


@friendly
def pretrain_command(
    dataset: Path = typer.Option(..., help="LeRobot dataset directory written by `dwmp collect` (ROOT/REPO_ID)."),
    out_dir: Path = typer.Option(Path("runs/wm_dwmp"), "--out", help="Run directory: checkpoint last.pt, metrics.csv, val.jsonl, tb/."),
    model: str = typer.Option("dwmp", help="dwmp (Koopman + DepthDreamer) | dreamer (one RSSM on proprio+depth) | vae (per-frame)."),
    latent_dim: int = typer.Option(16, min=1, help="Koopman latent d_k and stochastic state size (the paper uses 2, 8, 16)."),
    deter_dim: int = typer.Option(128, min=1, help="GRU recurrent state size."),
    hidden: int = typer.Option(128, min=8, help="Width of every MLP."),
    channels: str = typer.Option("8,16,32,64", help="Conv encoder widths, one stride-2 layer each."),
    koopman_layers: int = typer.Option(1, min=1, help="Hidden layers of the Koopman encoder phi and decoder psi."),
    pred_horizon: int = typer.Option(8, min=0, help="H of the multi-step Koopman term K^h (0: the paper's one-step loss only)."),
    alpha_vis: float = typer.Option(1.0, min=0.0, help="alpha_vis in L_world = L_koopman + alpha_vis * L_rssm."),
    beta: float = typer.Option(1.0, min=0.0, help="KL weight beta."),
    free_nats: float = typer.Option(1.0, min=0.0, help="KL free nats (0: none)."),
    kl_balance: float = typer.Option(0.8, min=0.0, max=1.0, help="Share of the KL gradient training the prior (0.5: plain KL)."),
    steps: int = typer.Option(20000, min=1, help="Optimiser steps in total (with --resume: continue up to this)."),
    batch: int = typer.Option(32, min=1, help="Windows per step (per process under torchrun)."),
    seq_len: int = typer.Option(32, min=2, help="Window length T in steps."),
    lr: float = typer.Option(3e-4, min=0.0, help="Adam learning rate."),
    seed: int = typer.Option(0, min=0, help="Seed for weights and window sampling (same seed, same run)."),
    splits: str = typer.Option(None, help="Train only on these scene splits, e.g. 'seen' (default: all)."),
    families: str = typer.Option(None, help="Train only on these obstacle families, comma-separated (default: all)."),
    val_every: int = typer.Option(500, min=1, help="Validate on held-out episodes every N steps."),
    ckpt_every: int = typer.Option(500, min=1, help="Write the checkpoint every N steps (and on Ctrl-C)."),
    log_every: int = typer.Option(25, min=1, help="Log training scalars every N steps."),
    val_windows: int = typer.Option(64, min=1, help="Held-out windows per validation group (seen / unseen)."),
    val_context: int = typer.Option(8, min=1, help="Validation: observed steps before open-loop imagination."),
    val_horizon: int = typer.Option(16, min=1, help="Validation: open-loop steps imagined after the context."),
    resume: bool = typer.Option(False, "--resume", help="Continue the run in --out from its checkpoint (same settings)."),
    device: str = typer.Option("cpu", help="cpu | cuda."),
) -> None:  # fmt: skip
    """Pretrain a world model offline on collected episodes (the paper's Phase 1).

    Ctrl-C (or SIGTERM) stops at the next step boundary with a checkpoint; --resume continues to
    the same result as an uninterrupted run. Runs under `torchrun --nproc-per-node N` as DDP.
    """
    from dwmp_models.evaluate import EvalConfig
    from dwmp_models.pretrain import PretrainConfig, pretrain
    from dwmp_models.world_model import WorldModelConfig

    chans = tuple(int(c) for c in channels.split(","))
    mcfg = WorldModelConfig(kind=model, latent_dim=latent_dim, deter_dim=deter_dim, hidden=hidden, channels=chans,
                            koopman_layers=koopman_layers, pred_horizon=pred_horizon, alpha_vis=alpha_vis, beta=beta, free_nats=free_nats,
                            kl_balance=kl_balance)  # fmt: skip
    tcfg = PretrainConfig(steps=steps, batch=batch, seq_len=seq_len, lr=lr, seed=seed, val_every=val_every,
                          ckpt_every=ckpt_every, log_every=log_every, splits=_csv(splits), families=_csv(families),
                          device=device)  # fmt: skip
    columns = (TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(), TextColumn("{task.fields[rate]} win-steps/s"),
               TextColumn("{task.fields[terms]}"), TimeElapsedColumn(), TextColumn("ETA"), TimeRemainingColumn())  # fmt: skip
    import os

    quiet = int(os.environ.get("RANK", "0")) != 0
    with Progress(*columns, console=console, disable=quiet) as bar:
        task = bar.add_task(f"pretrain {model}", total=steps, rate="-", terms="")

        def on_log(row):
            terms = " ".join(f"{k} {row[k]:.4g}" for k in SHOWN if k in row)
            bar.update(task, completed=row["step"], rate=f"{row['window_steps_per_s']:,.0f}", terms=terms)

        try:
            ecfg = EvalConfig(context=val_context, horizon=val_horizon, windows=val_windows, val_fraction=tcfg.val_fraction)
            summary = pretrain(dataset, out_dir, mcfg, tcfg, ecfg, resume=resume, on_log=on_log, log=console.print)
        except KeyboardInterrupt:
            raise typer.Exit(130) from None
    if quiet:
        return
    val = summary["val"].get("all", {})
    msg = f"{out_dir}: step {summary['step']}" + (f", val depth MSE {val['depth_mse']:.5f}" if "depth_mse" in val else "")
    if "koopman_spectrum" in summary:
        msg += f", K spectral radius {summary['koopman_spectrum']['spectral_radius']:.4f}"
    out.print(msg)


@friendly
def eval_wm_command(
    checkpoint: Path = typer.Option(..., help="Run directory (or .pt file) written by `dwmp pretrain`."),
    dataset: Path = typer.Option(..., help="Dataset to evaluate on (ROOT/REPO_ID)."),
    part: str = typer.Option("all", help="Episodes: all | val (the held-out part) | train."),
    context: int = typer.Option(8, min=1, help="Observed steps before open-loop imagination."),
    horizon: int = typer.Option(16, min=1, help="Open-loop steps predicted after the context."),
    windows: int = typer.Option(64, min=1, help="Windows per group (evenly spaced, deterministic)."),
    by_family: bool = typer.Option(False, help="Also report each obstacle family separately."),
    json_out: Path = typer.Option(None, "--json", help="Also write the metrics to this JSON file."),
) -> None:  # fmt: skip
    """Reconstruction and prediction metrics of a world model, per scene split (and family)."""
    from dwmp_data.sampler import FrameStore
    from dwmp_models.checkpoint import load_world_model
    from dwmp_models.evaluate import HORIZONS, EvalConfig, evaluate

    model, norm, ck = load_world_model(checkpoint)
    store = FrameStore.open(dataset, log=console.print)
    cfg = EvalConfig(context=context, horizon=horizon, windows=windows, part=part, by_family=by_family,
                     val_fraction=ck["train_config"]["val_fraction"])  # fmt: skip
    res = evaluate(model, store, norm, cfg)
    if not res:
        raise ValueError(f"{dataset} has no {part} windows of {cfg.seq_len} steps (try --part all or a shorter --horizon)")
    result = {"checkpoint": str(checkpoint), "model": ck["model_config"]["kind"], "step": ck["step"],
              "dataset": str(dataset), "part": part, "context": context, "horizon": horizon, "groups": res}  # fmt: skip
    if hasattr(model, "koopman"):
        result["koopman_spectrum"] = model.koopman.spectrum()
    hs = [k for k in HORIZONS if k <= horizon]
    rows = ["depth_mse", *[f"openloop_mse@{k}" for k in hs], *[f"copy_last_mse@{k}" for k in hs],
            *[f"koopman_mse@{k}" for k in hs], *[f"prop_pred_mse@{k}" for k in hs]]  # fmt: skip
    rows = [r for r in rows if any(r in m for m in res.values())]
    t = Table(title=f"{result['model']} @ step {result['step']} on {dataset} ({part})")
    t.add_column("metric")
    for g in res:
        t.add_column(f"{g} ({res[g]['windows']} win)", justify="right")
    for r in rows:
        t.add_row(r, *[f"{res[g][r]:.5f}" if r in res[g] else "-" for g in res])
    out.print(t)
    if "koopman_spectrum" in result:
        sp = result["koopman_spectrum"]
        out.print(f"K spectral radius {sp['spectral_radius']:.4f}; leading |eigenvalues| "
                  + " ".join(f"{abs(complex(r, i)):.3f}" for r, i in list(zip(sp["real"], sp["imag"]))[:8]))  # fmt: skip
    if json_out:
        write_json_atomic(json_out, result)
        out.print(f"metrics written to {json_out}")
