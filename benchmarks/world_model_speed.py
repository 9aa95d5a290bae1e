"""World-model speed: inference per control step and training throughput, every model side by side.

Inference: batch 1, one CPU thread, the fused encode of both models (Koopman phi + RSSM posterior
step for dwmp; the single RSSM step for dreamer), in torch eager and as one ONNX Runtime graph
(dwmp_models.export). The paper's times (Table IV) are 1.25 / 8.67 / 22.12 ms at latent 2 / 8 / 16;
the target is <= 1/10 of them and no slower than the Dreamer baseline measured in the same run.
Training: window-steps/s (batch x seq_len per optimiser step) on real windows, all CPU threads.
Writes benchmarks/results/world_model_speed.json (the source of RESULTS.md's tables).

    .venv/bin/python benchmarks/world_model_speed.py --dataset datasets/local/demo_teacher
"""

from __future__ import annotations

import argparse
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
    """(eager and ONNX callables for one fused encode step, ONNX-vs-torch max abs diff, feature dim)."""
    torch.manual_seed(0)
    model = build_world_model(WorldModelConfig(kind=kind, latent_dim=latent)).eval()
    ins = example_inputs(model)
    ins["depth"] = torch.rand_like(ins["depth"])
    state = model.initial_state(1)

    def eager():
        with torch.inference_mode():
            model.encode_step(state, ins["prop"], ins["depth"], ins["prev_action"])

    path = tmp / f"{kind}_{latent}.onnx"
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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dataset", type=Path, default=Path("datasets/local/demo_teacher"))
    ap.add_argument("--calls", type=int, default=2000)
    ap.add_argument("--train-steps", type=int, default=10)
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--seq-len", type=int, default=32)
    _record.add_results_arg(ap, "world_model_speed")
    args = ap.parse_args()
    clock = _record.start()
    res: dict = {"paper_ms": PAPER_MS, "inference": {}, "training": {}}
    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as tmp:
        for latent in PAPER_MS:
            fns, diffs = {}, {}
            for kind in ("dwmp", "dreamer"):
                f, diffs[kind], _ = step_fns(latent, kind, Path(tmp))
                fns.update(f)
            ms = best_block_ms(fns, args.calls)
            res["inference"][latent] = {**ms, "onnx_max_abs_diff": diffs}
            print(
                f"latent {latent:2d} (paper {PAPER_MS[latent]} ms, target <= {PAPER_MS[latent] / 10:.3f} ms): "
                + "  ".join(f"{k} {v:.3f} ms" for k, v in ms.items())
                + f"  | onnx vs torch max diff {max(diffs.values()):.1e}"
            )
    torch.set_num_threads(os.cpu_count() or 1)
    for kind in MODEL_KINDS:
        rate = training(args.dataset, kind, args.batch, args.seq_len, args.train_steps)
        res["training"][kind] = rate
        print(
            f"training {kind:8s}: {rate:,.0f} window-steps/s (batch {args.batch} x seq {args.seq_len}, {torch.get_num_threads()} threads)"
        )
    res["training_threads"] = torch.get_num_threads()
    _record.write(args.results, "world_model_speed", args, res, clock)


if __name__ == "__main__":
    main()
