"""Rollout throughput with the student's encoders and policy in the loop vs the simulation-only loop,
at the same env count, in one run (issue 10's target: >= 0.7x).

The student (a trained run's best checkpoint, or an untrained one on a world model) crosses a fixed
set of scenes in ``--envs`` lockstep environments (``dwmp_data.vec_rollout``); the joint targets it
produced are then replayed through the same lockstep machinery with no network (same states, same
contacts, same depth renders): the sim-only loop. The student runs as ``dwmp finetune-student``
runs it (``--engine onnx``: its exported step in onnxruntime), and once more in torch eager; a last
pass adds the teacher's DAgger labels, as finetune-student rolls out.

    python benchmarks/student_rollout_speed.py --student runs/student_dwmp2 [--envs 16] [--episodes 16]
    python benchmarks/student_rollout_speed.py --world-model runs/wm_dwmp      # an untrained student
"""

from __future__ import annotations

import argparse
import functools
import time
from pathlib import Path

import _record
import numpy as np
import torch

from dwmp_data.collect import CollectPlan
from dwmp_data.sim.env import EnvConfig
from dwmp_data.sim.scenes import FAMILIES
from dwmp_data.teachers.teacher import PrivilegedTeacher
from dwmp_data.vec_rollout import run_episodes
from dwmp_models.checkpoint import load_world_model
from dwmp_models.config import StudentConfig, WorldModelConfig
from dwmp_models.student import StudentBatchPolicy, build_student, load_student, torch_threads

TARGET_RATIO = 0.7


class Replay:
    """Replays recorded joint targets per plan item: the loop without any network."""

    policy_id = "replay"

    def __init__(self, actions: dict[int, np.ndarray], seeds: dict[int, int], slots: int):
        self.actions, self.by_seed = actions, seeds
        self.cursor = [0] * slots
        self.current = [None] * slots

    def reset(self, slot, scene, seed):
        self.current[slot], self.cursor[slot] = self.actions[self.by_seed[seed]], 0

    def act(self, slots, obs):
        out = []
        for s in slots:
            out.append(self.current[s][self.cursor[s]])
            self.cursor[s] += 1
        return np.stack(out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--student", type=Path, help="a dwmp finetune-student run (its best checkpoint)")
    ap.add_argument("--world-model", type=Path, help="without --student: an untrained dwmp student on this model")
    ap.add_argument("--envs", type=int, default=16)
    ap.add_argument("--episodes", type=int, default=16)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--max-episode-s", type=float, default=10.0)
    ap.add_argument("--repeats", type=int, default=3, help="interleaved passes of each loop; the best of each is kept")
    _record.add_results_arg(ap, "student_rollout_speed")
    args = ap.parse_args()
    clock = _record.start()
    if args.student:
        student, norm, ck = load_student(args.student)
        what = f"{args.student} (iteration {ck['iteration']})"
    else:
        model, norm, ck = load_world_model(args.world_model)
        torch.manual_seed(0)
        student = build_student(StudentConfig(), model, WorldModelConfig().channels, model.depth_shape)
        what = f"untrained on {args.world_model}"
    items = CollectPlan(FAMILIES, "seen", 0).items(0, args.episodes)
    env_cfg = EnvConfig(max_time_s=args.max_episode_s)
    labeler = functools.partial(PrivilegedTeacher)

    def timed(policy, labels=None):
        t0 = time.perf_counter()
        with torch_threads(1):  # as dwmp finetune-student rolls out
            eps = run_episodes(policy, items, env_cfg, args.envs, args.threads, labeler=labels)
        return eps, time.perf_counter() - t0

    def policy(engine: str) -> StudentBatchPolicy:
        return StudentBatchPolicy(student, norm, args.envs, engine=engine)

    t0 = time.perf_counter()
    policy("onnx")
    export_s = time.perf_counter() - t0  # once per iteration in finetune-student, not per step
    eps, _ = timed(policy("onnx"))
    steps = sum(len(e) for e in eps)
    replay = Replay({e.meta.plan_index: e.action for e in eps}, {it.seed: it.index for it in items}, args.envs)
    loops = {
        "sim_only": lambda: timed(replay),
        "student": lambda: timed(policy("onnx")),
        "student_torch": lambda: timed(policy("torch")),
        "student_labelled": lambda: timed(policy("onnx"), labels=labeler),
    }
    best = {}  # the loops interleaved, best of --repeats each: the machine's noise is one-sided
    for _ in range(args.repeats):
        for k, run in loops.items():
            got, t = run()
            n = sum(len(e) for e in got)
            if k == "sim_only":
                assert [len(e) for e in got] == [len(e) for e in eps], "the replay must retrace the student's episodes"
            best[k] = max(best.get(k, 0.0), n / t)
    rates = best
    for k, v in rates.items():
        print(f"{k:17s}: {v:8,.0f} env-steps/s")
    ratio = rates["student"] / rates["sim_only"]
    print(
        f"student / sim-only: {ratio:.2f} (target >= {TARGET_RATIO}); torch engine {rates['student_torch'] / rates['sim_only']:.2f}; "
        f"with DAgger labels {rates['student_labelled'] / rates['sim_only']:.2f}; ONNX export {export_s:.1f} s"
    )
    _record.write(
        args.results,
        "student_rollout_speed",
        args,
        {
            "student": what,
            "representation": student.cfg.representation,
            "episodes": len(eps),
            "env_steps": steps,
            "envs": args.envs,
            "threads": args.threads,
            "rates": rates,
            "ratio": ratio,
            "ratio_labelled": rates["student_labelled"] / rates["sim_only"],
            "target_ratio": TARGET_RATIO,
            "onnx_export_s": export_s,
        },
        clock,
    )


if __name__ == "__main__":
    main()
