"""Sim + teacher + depth speed vs the physics-only loop, measured in the same run on one core.

The teacher crosses a fixed set of scenes with depth at 10 Hz; the joint targets it produced
are then replayed through ``mj_step`` alone on the same scenes (same states, same contacts), so
the ratio isolates what the teacher, the observation and the depth camera add to the physics.

    python benchmarks/sim_speed.py [--episodes-per-family 2] [--policy teacher+none] [--baseline teacher+bar_wip]

``--baseline``: another teacher's full loop on the same scenes, each scene run by both in turn (the
machine's load falls on both alike), so the two can be compared as a ratio.
"""

from __future__ import annotations

import argparse
import os
import time

import _record
import mujoco
import numpy as np

from cli.policies import make_policy
from dwmp_data.sim.env import EnvConfig, G1ObstacleEnv
from dwmp_data.sim.scenes import FAMILIES, make_scene
from dwmp_data.spec import CONTROL_HZ, DECIMATION

#: Issue 2's target for the full loop on one core (x real time).
TARGET_RT = 35.0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--episodes-per-family", type=int, default=2)
    ap.add_argument("--policy", default="teacher", help="teacher spec (teacher+none: without the bar residual)")
    ap.add_argument("--baseline", help="a teacher spec whose full loop runs beside, scene by scene")
    _record.add_results_arg(ap, "sim_speed")
    args = ap.parse_args()
    clock = _record.start()
    os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})  # one core
    scenes = [make_scene(f, "seen", s) for f in FAMILIES for s in range(args.episodes_per_family)]
    teacher = make_policy(args.policy)
    baseline = make_policy(args.baseline) if args.baseline else None
    env = G1ObstacleEnv(EnvConfig())  # default: depth 64x64 at 10 Hz with noise

    full_s, steps, logs, base_s, base_steps = 0.0, 0, [], 0.0, 0
    for i, sc in enumerate(scenes):
        actions, dt = full_loop(env, teacher, sc, i)
        full_s += dt
        steps += len(actions)
        logs.append(np.asarray(actions))
        if baseline is not None:
            actions, dt = full_loop(env, baseline, sc, i)
            base_s, base_steps = base_s + dt, base_steps + len(actions)

    phys_s = 0.0
    for sc, actions in zip(scenes, logs):
        env.reset(sc, seed=0)
        m, d = env.m, env.d
        t0 = time.perf_counter()
        for a in actions:
            d.ctrl[:] = a
            mujoco.mj_step(m, d, nstep=DECIMATION)
        phys_s += time.perf_counter() - t0

    sim_s = steps / CONTROL_HZ
    print(f"scenes: {len(scenes)} ({args.episodes_per_family} per family), control steps: {steps} ({sim_s:.0f} s simulated)")
    print(f"physics only          : {sim_s / phys_s:6.1f}x real time ({phys_s / steps * 1e6:.0f} us/step)")
    print(f"sim + teacher + depth : {sim_s / full_s:6.1f}x real time ({full_s / steps * 1e6:.0f} us/step)")
    print(f"ratio full / physics  : {phys_s / full_s:.2f}")
    extra = {}
    if baseline is not None:
        base_rt = base_steps / CONTROL_HZ / base_s
        print(f"baseline {args.baseline}: {base_rt:6.1f}x real time ({base_s / base_steps * 1e6:.0f} us/step)")
        extra = {
            "baseline_id": baseline.policy_id,
            "baseline_rt": base_rt,
            "baseline_us_per_step": base_s / base_steps * 1e6,
            "baseline_control_steps": base_steps,
        }
    _record.write(
        args.results,
        "sim_speed",
        args,
        {
            "scenes": len(scenes),
            "control_steps": steps,
            "simulated_s": sim_s,
            "physics_s": phys_s,
            "full_s": full_s,
            "physics_rt": sim_s / phys_s,
            "full_rt": sim_s / full_s,
            "physics_us_per_step": phys_s / steps * 1e6,
            "full_us_per_step": full_s / steps * 1e6,
            "ratio_full_physics": phys_s / full_s,
            "target_full_rt": TARGET_RT,
            "policy_id": teacher.policy_id,
            **extra,
        },
        clock,
    )


def full_loop(env: G1ObstacleEnv, teacher, scene, seed: int) -> tuple[list[np.ndarray], float]:
    """(joint targets, seconds) of the teacher crossing ``scene`` with depth, observation and all."""
    obs = env.reset(scene, seed=seed)
    teacher.reset(scene, seed)
    actions = []
    t0 = time.perf_counter()
    while True:
        a = teacher.act(obs)
        obs, _, term, trunc, _ = env.step(a, teacher.gait_phase)
        actions.append(a)
        if term or trunc:
            return actions, time.perf_counter() - t0


if __name__ == "__main__":
    main()
