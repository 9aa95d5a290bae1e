"""Real depth reprojected into the dataset's camera (issue 13): how close, and what the real
geometry would cost the simulator.

For each family and seed the G1 stands ``--steps`` control steps into a seen scene; the same
simulator state is rendered noise-free through a RealSense D435 decimated to 106x60 (87 x 58
degrees) and through the dataset's 64x64 / 90 degree camera, the D435 image is reprojected into
64x64 (``dwmp_data.camera.reproject_depth``) and compared where both are valid and short of the far
clip. Then one D435 frame vs one dataset frame is timed (best of 5 x 300 renders)::

    python benchmarks/camera_reprojection.py [--seeds 3 4] [--steps 20]
"""

from __future__ import annotations

import argparse
import time

import _record
import numpy as np

TARGET_MM = 10


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--families", nargs="+", default=["ceil", "narrow", "bar", "mceilbar"])
    ap.add_argument("--seeds", nargs="+", type=int, default=[3, 4])
    ap.add_argument("--steps", type=int, default=20)
    _record.add_results_arg(ap, "camera_reprojection")
    args = ap.parse_args()
    clock = _record.start()
    from dwmp_data.camera import Pinhole, reproject_depth
    from dwmp_data.episodes import depth_to_mm
    from dwmp_data.sim.depth import DepthCamera, DepthConfig, DepthNoise
    from dwmp_data.sim.env import EnvConfig, G1ObstacleEnv
    from dwmp_data.sim.scenes import make_scene
    from dwmp_data.spec import DEFAULT_JOINT_POS, DEPTH_FAR

    d435 = Pinhole.centred(106, 60, 87.0, 58.0)
    clean = DepthNoise(enabled=False)
    far_mm = DEPTH_FAR * 1000
    rows, env, real = [], None, None
    for family in args.families:
        for seed in args.seeds:
            env = G1ObstacleEnv(EnvConfig(depth=DepthConfig(noise=clean)), seed=seed)
            env.reset(make_scene(family, "seen", seed))
            for _ in range(args.steps):
                env.step(DEFAULT_JOINT_POS.copy())
            real = DepthCamera(
                env.camera.world, env.camera.cam_id, DepthConfig(height=60, width=106, intrinsics=d435, noise=clean)
            )
            real_mm, sim_mm = depth_to_mm(real.render(env.d)), depth_to_mm(env.camera.render(env.d))
            out = reproject_depth(real_mm, d435, DepthConfig().camera)
            both = (out > 0) & (sim_mm > 0) & (sim_mm < far_mm) & (out < far_mm)
            err = np.abs(out.astype(np.int64) - sim_mm.astype(np.int64))[both]
            row = {
                "family": family,
                "seed": seed,
                "valid_px": int(both.sum()),
                "max_mm": int(err.max()),
                "p99_mm": float(np.percentile(err, 99)),
                "mean_mm": float(err.mean()),
            }
            rows.append(row)
            print(f"{family:9s} seed {seed}: {row['valid_px']} px, max {row['max_mm']} mm, p99 {row['p99_mm']:.1f} mm")

    def best_ms(f, n=300) -> float:
        best = float("inf")
        for _ in range(5):
            t0 = time.perf_counter()
            for _ in range(n):
                f()
            best = min(best, (time.perf_counter() - t0) / n)
        return best * 1e3

    sim_ms, real_ms = best_ms(lambda: env.camera.render(env.d)), best_ms(lambda: real.render(env.d))
    print(f"render: 64x64 {sim_ms:.3f} ms, D435 106x60 {real_ms:.3f} ms ({real_ms / sim_ms:.2f}x)")
    _record.write(
        args.results,
        "camera_reprojection",
        args,
        {
            "source_camera": vars(d435),
            "rows": rows,
            "render_ms": {"dataset_64x64": sim_ms, "d435_106x60": real_ms},
            "target_mm": TARGET_MM,
        },
        clock,
    )


if __name__ == "__main__":
    main()
