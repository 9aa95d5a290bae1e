"""Phase 1 of the paper: pretrain a world model offline on teacher episodes.

One loop for every model kind (cleanrl style: the whole procedure reads top to bottom):
sample windows -> loss (L_world for dwmp) -> Adam step; CSV + TensorBoard scalars every
``log_every`` steps; validation on held-out episodes (split by seen / unseen) every
``val_every``; an atomic checkpoint every ``ckpt_every`` and on Ctrl-C / SIGTERM. Every RNG the
loop draws from (window sampler, torch) is in the checkpoint, and validation draws from none, so
``resume`` reproduces an uninterrupted run exactly.

Under ``torchrun --nproc-per-node N`` it trains with DistributedDataParallel (gloo on CPU, nccl
on CUDA): each rank samples its own windows (seed + rank), gradients are averaged, rank 0 writes.
"""

from __future__ import annotations

import csv
import json
import os
import time
from dataclasses import asdict
from pathlib import Path

import torch

from dwmp_data.errors import ExistsError, MissingError, UsageError
from dwmp_data.locks import DirLock
from dwmp_data.provenance import code_starts
from dwmp_data.sampler import FrameStore, WindowFilter, WindowSampler
from dwmp_data.signals import StopRequest
from dwmp_data.spec import wire_signature
from dwmp_models.batch import WINDOW_KEYS, Batch, Normalizer
from dwmp_models.checkpoint import FORMAT, LAST, CheckpointError, dataset_identity, load_checkpoint, save_checkpoint
from dwmp_models.config import PretrainConfig, WorldModelConfig
from dwmp_models.evaluate import EvalConfig, evaluate
from dwmp_models.factory import build_world_model
from dwmp_models.prop_baselines import fit_baselines

#: Settings a resumed run may change; anything else must match the checkpoint.
RESUMABLE = frozenset({"steps", "val_every", "ckpt_every", "log_every", "device"})


def _dist(device: str):
    """(rank, world size) from torchrun's environment; joins the process group (gloo on CPU)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return 0, 1
    import torch.distributed as dist

    if not dist.is_initialized():
        dist.init_process_group("nccl" if device == "cuda" else "gloo")
    return dist.get_rank(), world


def _rng_state(sampler: WindowSampler) -> dict:
    return {"torch": torch.get_rng_state(), "numpy": sampler.rng.bit_generator.state}


def _set_rng_state(sampler: WindowSampler, st: dict) -> None:
    torch.set_rng_state(st["torch"])
    sampler.rng.bit_generator.state = st["numpy"]


def _check_resume(ck: dict, model_cfg: WorldModelConfig, cfg: PretrainConfig, identity: str, world: int) -> None:
    f = "the checkpoint"
    if ck["model_config"] != model_cfg.to_dict():
        diff = {k: (ck["model_config"].get(k), v) for k, v in model_cfg.to_dict().items() if ck["model_config"].get(k) != v}
        raise CheckpointError(f"--resume: model settings differ from {f} (checkpoint, now): {diff}")
    old = ck["train_config"]
    diff = {k: (old.get(k), v) for k, v in _listify(cfg).items() if k not in RESUMABLE and old.get(k) != v}
    if diff:
        raise CheckpointError(f"--resume: training settings differ from {f} (checkpoint, now): {diff}")
    if ck["dataset"]["identity"] != identity:
        raise CheckpointError(f"--resume: {f} was trained on another dataset ({ck['dataset']['path']})")
    if len(ck["rng"]) != world:
        raise CheckpointError(f"--resume: {f} was written by {len(ck['rng'])} process(es), this run has {world}")


def _listify(cfg: PretrainConfig) -> dict:
    d = asdict(cfg)
    return {k: list(v) if isinstance(v, tuple) else v for k, v in d.items()}


def pretrain(dataset: Path | str, out: Path | str, model_cfg: WorldModelConfig, cfg: PretrainConfig, *args, **kwargs) -> dict:
    """Train (or continue) a world model; returns the run summary (also written to summary.json).

    Only one process may train into ``out`` at a time (:class:`~dwmp_data.locks.DirLock`).
    Under torchrun the process group is torn down on the way out, whatever happened: a gloo group
    left to the interpreter's exit can abort a rank ("terminate called without an active exception").
    """
    # One run per --out: rank 0 holds the directory's lock (a second pretrain is refused, naming this one).
    lock = DirLock(out, "run").acquire() if int(os.environ.get("RANK", "0")) == 0 else None
    try:
        return _pretrain(dataset, out, model_cfg, cfg, *args, **kwargs)
    finally:
        if lock is not None:
            lock.release()
        if int(os.environ.get("WORLD_SIZE", "1")) > 1:
            import torch.distributed as dist

            if dist.is_initialized():
                dist.destroy_process_group()


def _pretrain(
    dataset: Path | str,
    out: Path | str,
    model_cfg: WorldModelConfig,
    cfg: PretrainConfig,
    eval_cfg: EvalConfig | None = None,
    resume: bool = False,
    on_log=None,
    log=print,
) -> dict:
    """:func:`pretrain`'s body."""
    dataset, out = Path(dataset), Path(out)
    rank, world = _dist(cfg.device)
    main = rank == 0
    eval_cfg = eval_cfg or EvalConfig(val_fraction=cfg.val_fraction)
    if cfg.device == "cuda" and not torch.cuda.is_available():
        raise UsageError("--device cuda: no CUDA device is available here")
    device = torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0"))) if cfg.device == "cuda" else torch.device("cpu")
    if world > 1 and cfg.device == "cpu":
        torch.set_num_threads(max(1, (os.cpu_count() or 1) // int(os.environ.get("LOCAL_WORLD_SIZE", world))))
    ck_path = out / LAST
    if not resume and ck_path.exists():
        raise ExistsError(f"{out} already holds a run; pass --resume to continue it, or choose another --out")
    if resume and not ck_path.exists():
        raise MissingError(f"--resume: no checkpoint at {ck_path}")

    # Rank 0 builds the frame cache first (others would race on it).
    if main:
        store = FrameStore.open(dataset, log=log)
    if world > 1:
        torch.distributed.barrier()
    if not main:
        store = FrameStore.open(dataset)
    filt = WindowFilter(families=cfg.families, splits=cfg.splits)
    sampler = WindowSampler(
        store,
        seq_len=cfg.seq_len,
        keys=WINDOW_KEYS,
        filter=filt,
        part="train",
        val_fraction=cfg.val_fraction,
        seed=cfg.seed + rank,
    )
    identity = dataset_identity(dataset, store.episodes)

    torch.manual_seed(cfg.seed + rank)
    model = build_world_model(model_cfg).to(device)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    start, code = 0, []
    if resume:
        ck = load_checkpoint(ck_path)
        code = ck.get("code", [])  # runs before 2026-12-24 did not record it
        _check_resume(ck, model_cfg, cfg, identity, world)
        model.load_state_dict(ck["model"])
        opt.load_state_dict(ck["optim"])
        norm = Normalizer.from_dict(ck["normalizer"])
        _set_rng_state(sampler, ck["rng"][rank])
        start = int(ck["step"])
        if main:
            log(f"resuming {out} at step {start}")
    else:
        norm = Normalizer.fit(store, sampler.episodes)
    code = code_starts(code, start, log if main else None)  # the code of every (re)start
    # The proprioception baselines scored beside the model at every validation, fitted once on
    # exactly this run's training episodes (with its families / splits filter).
    baselines = fit_baselines(store, sampler.episodes, norm) if main else {}
    net = model
    if world > 1:
        from torch.nn.parallel import DistributedDataParallel

        net = DistributedDataParallel(model, device_ids=[device.index] if device.type == "cuda" else None)

    csv_path, val_path = out / "metrics.csv", out / "val.jsonl"
    tb = None
    if main:
        out.mkdir(parents=True, exist_ok=True)
        _truncate_logs(csv_path, val_path, start)
        from torch.utils.tensorboard import SummaryWriter

        tb = SummaryWriter(str(out / "tb"), purge_step=start if resume else None)

    def checkpoint(step: int) -> None:
        rng = _rng_state(sampler)
        if world > 1:
            gathered = [None] * world
            torch.distributed.all_gather_object(gathered, rng)
            rng = gathered
        else:
            rng = [rng]
        if main:
            save_checkpoint(
                ck_path,
                {
                    "format": FORMAT,
                    "step": step,
                    "model_config": model_cfg.to_dict(),
                    "train_config": _listify(cfg),
                    "normalizer": norm.to_dict(),
                    "wire": wire_signature(model_cfg.depth_shape),
                    "dataset": {"path": str(dataset), "identity": identity, "episodes": len(store.episodes)},
                    "model": model.state_dict(),
                    "optim": opt.state_dict(),
                    "rng": rng,
                    "code": code,
                },
            )

    def validate(step: int) -> dict:
        res = evaluate(model, store, norm, eval_cfg, device, baselines=baselines) if main else {}
        if main:
            if not res:
                log(f"step {step}: no held-out windows of {eval_cfg.seq_len} steps; validation skipped")
            for group, metrics in res.items():
                for k, v in metrics.items():
                    tb.add_scalar(f"val/{group}/{k}", v, step)
            with open(val_path, "a") as f:
                f.write(json.dumps({"step": step, **res}, sort_keys=True) + "\n")
        return res

    step, last_val, interrupted = start, {}, False
    t_log, n_log = time.perf_counter(), 0
    window_steps = cfg.batch * cfg.seq_len * world
    with StopRequest(second_interrupts=True) as stop:
        for step in range(start + 1, cfg.steps + 1):
            batch = Batch.from_windows(sampler.sample(cfg.batch), norm, device)
            loss, terms = net(batch)
            if not torch.isfinite(loss):
                raise FloatingPointError(f"step {step}: loss is {float(loss)} ({ {k: float(v) for k, v in terms.items()} })")
            opt.zero_grad(set_to_none=True)
            loss.backward()
            grad_norms = model.clip_grad_norms(cfg.grad_clip)  # per module (WorldModel.clip_groups)
            opt.step()
            n_log += 1
            if step % cfg.log_every == 0 or step == cfg.steps:
                dt = time.perf_counter() - t_log
                row = {
                    "step": step,
                    "window_steps_per_s": n_log * window_steps / dt,
                    **{k: float(v.detach()) for k, v in terms.items()},
                    **{f"grad_norm_{k}": v for k, v in grad_norms.items()},
                }
                t_log, n_log = time.perf_counter(), 0
                if main:
                    _append_csv(csv_path, row)
                    for k, v in row.items():
                        if k != "step":
                            tb.add_scalar(f"train/{k}", v, step)
                    if on_log:
                        on_log(row)
            if step % cfg.val_every == 0 or step == cfg.steps:
                last_val = validate(step)
            if step % cfg.ckpt_every == 0 or step == cfg.steps:
                checkpoint(step)
            elif _stop_everywhere(stop.requested, world, device):
                checkpoint(step)
                interrupted = True
                if main:
                    log(f"interrupted: checkpoint at step {step} in {ck_path}; continue with --resume")
                break
    if tb is not None:
        tb.close()
    summary = {
        "out": str(out),
        "model": model_cfg.kind,
        "step": step,
        "steps": cfg.steps,
        "interrupted": interrupted,
        "val": last_val,
        "dataset": str(dataset),
        "episodes_train": len(sampler.episodes),
        "code": code,
    }
    if model.spectrum() is not None:
        summary["koopman_spectrum"] = model.spectrum()
    if main:
        (out / "summary.json").write_text(json.dumps(summary, indent=2, sort_keys=True))
    if interrupted:
        raise KeyboardInterrupt
    return summary


def _stop_everywhere(local: bool, world: int, device) -> bool:
    """Under DDP every rank must stop at the same step (a signal may reach only some)."""
    if world == 1:
        return local
    flag = torch.tensor([1.0 if local else 0.0], device=device)
    torch.distributed.all_reduce(flag)
    return bool(flag.item() > 0)


def _append_csv(path: Path, row: dict) -> None:
    new = not path.exists()
    with open(path, "a", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(row))
        if new:
            w.writeheader()
        w.writerow(row)


def _truncate_logs(csv_path: Path, val_path: Path, step: int) -> None:
    """Drop log lines written after the checkpoint a resumed run starts from (a killed run's tail)."""
    if csv_path.exists():
        with open(csv_path, newline="") as f:
            rows = list(csv.DictReader(f))
        csv_path.unlink()
        for r in rows:
            if int(r["step"]) <= step:
                _append_csv(csv_path, r)
    if val_path.exists():
        keep = [ln for ln in val_path.read_text().splitlines() if ln and json.loads(ln)["step"] <= step]
        val_path.write_text("".join(ln + "\n" for ln in keep))
