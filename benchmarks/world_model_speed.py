"""World-model speed: inference per control step and training throughput, every model side by side.

Inference: batch 1, one CPU thread, the fused encode of both models (Koopman phi + RSSM posterior
step for dwmp; the single RSSM step for dreamer), in torch eager and as one ONNX Runtime graph
(dwmp_models.export). The paper's times (Table IV) are 1.25 / 8.67 / 22.12 ms at latent 2 / 8 / 16;
the target is <= 1/10 of them and no slower than the Dreamer baseline measured in the same run.
The dwmp ONNX step is also compared with the table RESULTS.md held before this JSON existed
(``BASELINE_MS``, 0.104 / 0.104 / 0.108 ms): a ratio above ``MAX_REGRESSION`` (1.2) is a regression.
Training: window-steps/s (batch x seq_len per optimiser step) on real windows, all CPU threads.

``--runs OUT`` (the ``--out`` of ``benchmarks/world_model_compare.py --latents 2,8,16``) also times the
eager and ONNX step of the *trained* checkpoints of its latent sweep (``load_world_model``) and puts
beside each the worst-episode depth MSE (``depth_mse_max``, seen and unseen) that the compare run
recorded in ``OUT/compare.json`` (read, not re-evaluated) and the paper's Table IV: one table.
Writes benchmarks/results/world_model_speed.json (the source of RESULTS.md's tables).

    .venv/bin/python benchmarks/world_model_speed.py --dataset datasets/local/demo_teacher [--runs runs/compare]
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

import _record
import numpy as np
import torch

from dwmp_data.sampler import FrameStore, WindowSampler
from dwmp_models.batch import WINDOW_KEYS, Batch, Normalizer
from dwmp_models.config import MODEL_KINDS, WorldModelConfig
from dwmp_models.export import example_inputs, export_step_onnx, onnx_session
from dwmp_models.factory import build_world_model

PAPER_MS = {2: 1.25, 8: 8.67, 16: 22.12}
#: The paper's Table IV: (inference ms, max reconstruction MSE) per latent size; our dreamer is its "DreamerV4" row.
PAPER_TABLE_IV = {
    "dwmp": {"name": "Dreamer-Koopman", 2: (1.25, 0.023), 8: (8.67, 0.018), 16: (22.12, 0.016)},
    "dreamer": {"name": "DreamerV4", 2: (2.38, 0.027), 8: (24.85, 0.014), 16: (42.40, 0.016)},
}
#: dwmp's ONNX step (random weights, default sizes) in RESULTS.md's table before this JSON existed.
BASELINE_MS = {2: 0.104, 8: 0.104, 16: 0.108}
#: Dreamer's ONNX step in that run: (dwmp / Dreamer now) / (dwmp / Dreamer then) discounts a loaded machine.
BASELINE_DREAMER_MS = {2: 0.103, 8: 0.103, 16: 0.109}
BASELINE_SOURCE = "RESULTS.md's hand-copied table, run of 2026-12-13"
#: A dwmp ONNX step more than this many times BASELINE_MS is a regression (issue 11: at most 20 % slower).
MAX_REGRESSION = 1.2


def best_block_ms(fns: dict, n: int, blocks: int = 10, warmup: int = 50) -> dict[str, float]:
    """Best per-call time over ``blocks`` blocks, the candidates' blocks interleaved so that a noisy
    neighbour slows them alike."""
    for fn in fns.values():
        for _ in range(warmup):
            fn()
    best = {k: float("inf") for k in fns}
    per = max(1, n // blocks)
    for _ in range(blocks):
        for k, fn in fns.items():
            t0 = time.perf_counter()
            for _ in range(per):
                fn()
            best[k] = min(best[k], (time.perf_counter() - t0) / per * 1e3)
    return best


def step_fns(latent: int, kind: str, tmp: Path) -> tuple[dict, float, int]:
    """(eager and ONNX callables for one fused encode step, ONNX-vs-torch max abs diff, feature dim)
    of a freshly built model (random weights)."""
    torch.manual_seed(0)
    model = build_world_model(WorldModelConfig(kind=kind, latent_dim=latent)).eval()
    return model_step_fns(model, kind, tmp / f"{kind}_{latent}.onnx")


def model_step_fns(model, kind: str, path: Path) -> tuple[dict, float, int]:
    """:func:`step_fns` for a given model (exported to ``path``)."""
    torch.manual_seed(0)
    ins = example_inputs(model)
    ins["depth"] = torch.rand_like(ins["depth"])
    state = model.initial_state(1)

    def eager():
        with torch.inference_mode():
            model.encode_step(state, ins["prop"], ins["depth"], ins["prev_action"])

    names = export_step_onnx(model, path)
    sess = onnx_session(path, threads=1)
    feed = {k: ins[k].numpy() for k in names}
    ref = model.encode_step(state, ins["prop"], ins["depth"], ins["prev_action"])[0].detach().numpy()
    diff = float(np.abs(ref - sess.run(["x"], feed)[0]).max())
    return {f"{kind} eager": eager, f"{kind} onnx": lambda: sess.run(None, feed)}, diff, model.feature_dim


def training(dataset: Path, kind: str, batch: int, seq_len: int, steps: int) -> float:
    torch.manual_seed(0)
    store = FrameStore.open(dataset)
    s = WindowSampler(store, seq_len=seq_len, keys=WINDOW_KEYS, part="all", seed=0)
    norm = Normalizer.fit(store, s.episodes)
    model = build_world_model(WorldModelConfig(kind=kind))
    opt = torch.optim.Adam(model.parameters(), 3e-4)
    batches = [Batch.from_windows(s.sample(batch), norm) for _ in range(steps + 2)]
    for i, b in enumerate(batches):
        if i == 2:
            t0 = time.perf_counter()
        loss, _ = model(b)
        opt.zero_grad()
        loss.backward()
        opt.step()
    return steps * batch * seq_len / (time.perf_counter() - t0)


def compare_runs(path: Path) -> tuple[Path, dict]:
    """(the compare JSON, its results) for ``--runs`` (a compare ``--out`` directory or the JSON itself)."""
    f = path / "compare.json" if path.is_dir() else path
    if not f.exists():
        raise SystemExit(f"--runs: no {f} (run benchmarks/world_model_compare.py --out {path} --latents 2,8,16 first)")
    rec = json.loads(f.read_text())
    return f, rec.get("results", rec)  # OUT/compare.json, or a results/*.json record


def trained_rows(runs: Path, calls: int, tmp: Path) -> dict:
    """Eager and ONNX step of every checkpoint of the compare run's latent sweep (the first seed of each
    size; without a sweep, its main runs at their one latent size), beside its recorded depth MSEs."""
    from dwmp_models.checkpoint import load_world_model

    f, cmp = compare_runs(runs)
    if "settings" not in cmp:
        raise SystemExit(f"{f} was written by an older world_model_compare.py (no seeds, no sweep): re-run it with --latents")
    sweep = cmp.get("latents") or {
        kind: {str(cmp["settings"]["latent_dim"]): x} for kind, x in cmp["models"].items() if kind in PAPER_TABLE_IV
    }
    latents = sorted({int(latent) for per in sweep.values() for latent in per})
    rows = []
    for latent in latents:
        fns, meta = {}, {}
        for kind, per in sweep.items():
            entry = per.get(str(latent))
            if entry is None or kind not in PAPER_TABLE_IV:
                continue
            seed, run = next(iter(entry["runs"].items()))
            model, _, ck = load_world_model(run["run"])
            if ck["model_config"]["latent_dim"] != latent:
                raise SystemExit(f"{run['run']}: latent {ck['model_config']['latent_dim']}, the compare JSON says {latent}")
            f_, diff, _ = model_step_fns(model, kind, tmp / f"trained_{kind}_{latent}.onnx")
            fns.update(f_)
            stats = entry["stats"]
            paper = PAPER_TABLE_IV[kind].get(latent, (None, None))
            meta[kind] = {
                "kind": kind,
                "latent": latent,
                "seed": int(seed),
                "seeds": len(entry["runs"]),
                "run": run["run"],
                "step": int(ck["step"]),
                "onnx_max_abs_diff": diff,
                "paper_name": PAPER_TABLE_IV[kind]["name"],
                "paper_ms": paper[0],
                "paper_max_mse": paper[1],
                **{f"{k}_{split}": stats[split].get(k) for k in ("depth_mse_max", "depth_mse") for split in ("seen", "unseen")},
            }
        ms = best_block_ms(fns, calls)
        for kind, m in meta.items():
            m.update(onnx_ms=ms[f"{kind} onnx"], eager_ms=ms[f"{kind} eager"])
            rows.append(m)
            mx = m["depth_mse_max_unseen"] or {}
            print(
                f"trained {kind:8s} latent {latent:2d}: onnx {m['onnx_ms']:.3f} ms, eager {m['eager_ms']:.3f} ms "
                f"(paper {m['paper_ms']} ms); worst-episode depth MSE unseen {mx.get('mean') or float('nan'):.4f} "
                f"(paper max {m['paper_max_mse']})"
            )
    rows.sort(key=lambda m: (list(PAPER_TABLE_IV).index(m["kind"]), m["latent"]))  # the paper's row order
    return {
        "source": _record._rel(str(f)),
        "mse_from": "read from the compare JSON: evaluate() of each checkpoint on the seen dataset's held-out "
        "episodes and on every unseen episode",
        "steps": cmp.get("settings", {}).get("steps"),
        "windows": cmp.get("settings", {}).get("windows"),
        "rows": rows,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dataset", type=Path, default=Path("datasets/local/demo_teacher"))
    ap.add_argument("--calls", type=int, default=2000)
    ap.add_argument("--train-steps", type=int, default=10)
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--seq-len", type=int, default=32)
    ap.add_argument(
        "--runs",
        type=Path,
        default=None,
        help="also time the trained checkpoints of this world_model_compare.py --out (its --latents sweep), "
        "beside their recorded worst-episode depth MSE and the paper's Table IV",
    )
    _record.add_results_arg(ap, "world_model_speed")
    args = ap.parse_args()
    clock = _record.start()
    if args.runs is not None:
        compare_runs(args.runs)  # fail before measuring anything
    res: dict = {
        "paper_ms": PAPER_MS,
        "baseline_ms": BASELINE_MS,
        "baseline_dreamer_ms": BASELINE_DREAMER_MS,
        "baseline_source": BASELINE_SOURCE,
        "max_regression": MAX_REGRESSION,
        "inference": {},
        "training": {},
    }
    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as tmp:
        for latent in PAPER_MS:
            fns, diffs = {}, {}
            for kind in ("dwmp", "dreamer"):
                f, diffs[kind], _ = step_fns(latent, kind, Path(tmp))
                fns.update(f)
            ms = best_block_ms(fns, args.calls)
            ratio = ms["dwmp onnx"] / BASELINE_MS[latent]
            res["inference"][latent] = {
                **ms,
                "onnx_max_abs_diff": diffs,
                "baseline_ms": BASELINE_MS[latent],
                "dwmp_onnx_vs_baseline": ratio,
                # the same ratio with both runs' dwmp step measured in units of their own Dreamer step
                "dwmp_onnx_vs_baseline_per_dreamer": ratio / (ms["dreamer onnx"] / BASELINE_DREAMER_MS[latent]),
                "regressed": ratio > MAX_REGRESSION,
            }
            print(
                f"latent {latent:2d} (paper {PAPER_MS[latent]} ms, target <= {PAPER_MS[latent] / 10:.3f} ms): "
                + "  ".join(f"{k} {v:.3f} ms" for k, v in ms.items())
                + f"  | onnx vs torch max diff {max(diffs.values()):.1e}"
                + f"  | dwmp onnx / baseline {BASELINE_MS[latent]} ms = {ratio:.2f}"
                + (" REGRESSED" if ratio > MAX_REGRESSION else "")
            )
        if args.runs is not None:
            res["trained"] = trained_rows(args.runs, args.calls, Path(tmp))
    torch.set_num_threads(os.cpu_count() or 1)
    for kind in MODEL_KINDS if args.train_steps > 0 else ():
        rate = training(args.dataset, kind, args.batch, args.seq_len, args.train_steps)
        res["training"][kind] = rate
        print(
            f"training {kind:8s}: {rate:,.0f} window-steps/s (batch {args.batch} x seq {args.seq_len}, {torch.get_num_threads()} threads)"
        )
    res["training_threads"] = torch.get_num_threads()
    _record.write(args.results, "world_model_speed", args, res, clock)


if __name__ == "__main__":
    main()
