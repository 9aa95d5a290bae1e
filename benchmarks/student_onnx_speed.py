"""The deployable student's step latency: encoders + policy as one ONNX Runtime graph on one CPU
thread (``dwmp export-onnx``), beside the world model's own encode step exported the same way and
the torch eager step, all in one process (issue 10's target: <= 0.2 ms per step with the policy head).

The graphs are fed a carried sequence (the state each step returns is the next step's input) of a
real student episode's inputs; the ONNX-vs-torch difference is the largest over that sequence.

    python benchmarks/student_onnx_speed.py --student dwmp=runs/student_dwmp [--student raw=runs/student_raw]
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import _record
import numpy as np
import torch
from world_model_speed import best_block_ms

from dwmp_data.collect import CollectPlan, item_scene
from dwmp_data.sim.env import EnvConfig, G1ObstacleEnv
from dwmp_data.spec import CONTROL_HZ
from dwmp_models.export import _StudentStep, export_step_onnx, export_student_onnx, onnx_session
from dwmp_models.student import StudentPolicy, load_student, network_inputs, torch_threads

TARGET_MS = 0.2


def episode_inputs(student, norm, steps: int) -> list[dict[str, np.ndarray]]:
    """Per-step graph inputs (batch 1) along one student episode on a ceil scene, made by the same
    ``network_inputs`` the rollouts feed the networks with."""
    item = CollectPlan(("ceil",), "seen", 0).item(0)
    scene = item_scene(item)
    env, policy = G1ObstacleEnv(EnvConfig(max_time_s=steps / CONTROL_HZ)), StudentPolicy(student, norm)
    obs, out = env.reset(scene, seed=item.seed), []
    policy.reset(scene, item.seed)
    with torch_threads(1):
        for t in range(steps):
            prop, depth, prev = network_inputs([obs], np.array([t == 0]), norm, student.depth_shape)
            out.append({"prop": prop, "depth": depth, "prev_action": prev})
            obs, _, terminated, truncated, _ = env.step(policy.act(obs), None)
            if terminated or truncated:
                break
    return out


def carried_diff(sess, step: _StudentStep, initial: dict[str, torch.Tensor], inputs) -> float:
    """Largest |ONNX - torch| of the joint targets over a carried sequence (each step's new state
    is the next step's input, on both sides)."""
    names = [i.name for i in sess.get_inputs()]
    state_np, state_t = {k: v.numpy() for k, v in initial.items()}, dict(initial)
    worst = 0.0
    for ins in inputs:
        feed = {**ins, **state_np}
        outs = sess.run(None, {k: feed[k] for k in names})
        with torch.inference_mode():
            args = (torch.from_numpy(ins[k]) for k in ("prop", "depth", "prev_action"))
            ref = step(*args, *(state_t[k] for k in step.state_keys))
        worst = max(worst, float(np.abs(outs[0] - ref[0].numpy()).max()))
        state_np = dict(zip(step.state_keys, outs[1:]))
        state_t = dict(zip(step.state_keys, ref[1:]))
    return worst


def measure(run: Path, steps: int, calls: int, tmp: Path) -> dict:
    """One student's ONNX, eager and world-model-only step times, and its ONNX-vs-torch difference."""
    student, norm, ck = load_student(run)
    inputs = episode_inputs(student, norm, steps)
    path = tmp / "student.onnx"
    export_student_onnx(student, norm, path)
    sess = onnx_session(path, threads=1)
    step = _StudentStep(student, norm).eval()
    initial = student.representation.initial_state(1)
    keys = step.state_keys
    diff = carried_diff(sess, step, initial, inputs)
    feed0 = {**inputs[len(inputs) // 2], **{k: v.numpy() for k, v in initial.items()}}
    feed = {i.name: feed0[i.name] for i in sess.get_inputs()}
    t_in = {k: torch.from_numpy(v) for k, v in feed0.items()}

    def eager():
        with torch.inference_mode():
            step(t_in["prop"], t_in["depth"], t_in["prev_action"], *(t_in[k] for k in keys))

    fns = {"student onnx": lambda: sess.run(None, feed), "student eager": eager}
    model = student.representation.world_model
    if model is not None:
        export_step_onnx(model, tmp / "world_model.onnx")
        wsess = onnx_session(tmp / "world_model.onnx", threads=1)
        wfeed = {i.name: feed0[i.name] for i in wsess.get_inputs()}
        fns["world-model step onnx"] = lambda: wsess.run(None, wfeed)
    return {
        "run": str(run),
        "representation": student.cfg.representation,
        "iteration": ck["iteration"],
        "ms": best_block_ms(fns, calls),
        "max_abs_diff": diff,
        "steps_compared": len(inputs),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--student", action="append", required=True, help="NAME=RUN_DIR (repeatable)")
    ap.add_argument("--steps", type=int, default=100, help="length of the carried input sequence")
    ap.add_argument("--calls", type=int, default=2000, help="timed calls per candidate")
    _record.add_results_arg(ap, "student_onnx_speed")
    args = ap.parse_args()
    clock = _record.start()
    torch.set_num_threads(1)
    rows = {}
    for spec in args.student:
        name, _, run = spec.partition("=")
        with tempfile.TemporaryDirectory() as tmp:
            rows[name] = measure(Path(run), args.steps, args.calls, Path(tmp))
        ms = rows[name]["ms"]
        print(name, {k: round(v, 4) for k, v in ms.items()}, f"onnx vs torch {rows[name]['max_abs_diff']:.2e}")
    _record.write(args.results, "student_onnx_speed", args, {"rows": rows, "target_ms": TARGET_MS}, clock)


if __name__ == "__main__":
    main()
