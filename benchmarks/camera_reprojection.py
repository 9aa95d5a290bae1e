"""Real depth reprojected into the dataset's camera (issue 13): how close, and what the real
geometry would cost the simulator.

For each family and seed the G1 stands in a seen scene and, every ``--every`` control steps
(``--frames`` times), the same simulator state is rendered noise-free through a RealSense D435
decimated to 106x60 (87 x 58 degrees) and through the dataset's 64x64 / 90 degree camera; the D435
image is reprojected into 64x64 (``dwmp_data.camera.reproject_depth``) and compared where both are
valid and short of the far clip. "Kept" is the share of the 64x64 pixels inside the D435's view that
come out valid, noise-free and with the simulator's sensor noise (``DepthNoise()``: Gaussian
growing with z squared, dropouts, holes) on the D435 image. Then one D435 frame vs one dataset frame
and one frame of the D435's field of view at 64x64 are timed (best of 5 x 300 renders, taking
turns), and the reprojection of one frame::

    python benchmarks/camera_reprojection.py [--seeds 3 4] [--frames 3] [--every 20]
"""

from __future__ import annotations

import argparse
import time

import _record
import numpy as np

TARGET_MM = 10


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--families", nargs="+", default=["ceil", "narrow", "bar", "mbar", "mceilbar"])
    ap.add_argument("--seeds", nargs="+", type=int, default=[3, 4])
    ap.add_argument("--frames", type=int, default=3)
    ap.add_argument("--every", type=int, default=20)
    _record.add_results_arg(ap, "camera_reprojection")
    args = ap.parse_args()
    clock = _record.start()
    from dwmp_data.camera import Pinhole, reproject_depth
    from dwmp_data.episodes import depth_to_mm
    from dwmp_data.sim.depth import DepthCamera, DepthConfig, DepthNoise, apply_noise
    from dwmp_data.sim.env import EnvConfig, G1ObstacleEnv
    from dwmp_data.sim.scenes import make_scene
    from dwmp_data.spec import DEFAULT_JOINT_POS, DEPTH_FAR

    d435 = Pinhole.centred(106, 60, 87.0, 58.0)
    clean = DepthNoise(enabled=False)
    far_mm = DEPTH_FAR * 1000
    dst = DepthConfig().camera
    u, v = d435.project(dst.rays())
    inside = ((u >= 0) & (u <= d435.width - 1) & (v >= 0) & (v <= d435.height - 1)).reshape(dst.height, dst.width)
    rng = np.random.default_rng(0)
    rows, env, real, real_mm = [], None, None, None
    for family in args.families:
        for seed in args.seeds:
            env = G1ObstacleEnv(EnvConfig(depth=DepthConfig(noise=clean)), seed=seed)
            env.reset(make_scene(family, "seen", seed))
            real = DepthCamera(
                env.camera.world, env.camera.cam_id, DepthConfig(height=60, width=106, intrinsics=d435, noise=clean)
            )
            errs, kept, kept_noisy = [], [], []
            for _ in range(args.frames):
                for _ in range(args.every):
                    env.step(DEFAULT_JOINT_POS.copy())
                clean_m = real.render(env.d)
                real_mm, sim_mm = depth_to_mm(clean_m), depth_to_mm(env.camera.render(env.d))
                out = reproject_depth(real_mm, d435, dst)
                both = (out > 0) & (sim_mm > 0) & (sim_mm < far_mm) & (out < far_mm)
                errs.append(np.abs(out.astype(np.int64) - sim_mm.astype(np.int64))[both])
                kept.append((out[inside] > 0).mean())
                noisy = depth_to_mm(apply_noise(clean_m, DepthNoise(), DEPTH_FAR, rng))
                kept_noisy.append((reproject_depth(noisy, d435, dst)[inside] > 0).mean())
            err = np.concatenate(errs)
            row = {
                "family": family,
                "seed": seed,
                "valid_px": int(err.size),
                "max_mm": int(err.max()),
                "over_10mm": int((err > TARGET_MM).sum()),
                "p99_mm": float(np.percentile(err, 99)),
                "mean_mm": float(err.mean()),
                "kept": float(np.mean(kept)),
                "kept_noisy": float(np.mean(kept_noisy)),
            }
            rows.append(row)
            print(
                f"{family:9s} seed {seed}: {row['valid_px']} px, max {row['max_mm']} mm, > 10 mm {row['over_10mm']}, "
                f"p99 {row['p99_mm']:.1f} mm, kept {row['kept']:.3f} (noisy {row['kept_noisy']:.3f})"
            )

    def best_ms(*fs, n=300) -> list[float]:
        """Best of 5 rounds per function, the functions taking turns (the host drifts)."""
        best = [float("inf")] * len(fs)
        for _ in range(5):
            for i, f in enumerate(fs):
                t0 = time.perf_counter()
                for _ in range(n):
                    f()
                best[i] = min(best[i], (time.perf_counter() - t0) / n)
        return [b * 1e3 for b in best]

    # the D435's field of view at the dataset's 64x64: what a simulator matched to the robot would render
    matched_cam = Pinhole.centred(64, 64, 87.0, 58.0)
    matched = DepthCamera(env.camera.world, env.camera.cam_id, DepthConfig(intrinsics=matched_cam, noise=clean))
    mu, mv = d435.project(matched_cam.rays())
    matched_inside = float(((mu >= 0) & (mu <= d435.width - 1) & (mv >= 0) & (mv <= d435.height - 1)).mean())
    matched_kept = float((reproject_depth(real_mm, d435, matched_cam) > 0).mean())
    sim_ms, real_ms, matched_ms = best_ms(
        lambda: env.camera.render(env.d), lambda: real.render(env.d), lambda: matched.render(env.d)
    )
    print(f"64x64 at 87 x 58 degrees: {matched_ms:.3f} ms; inside the D435's view {matched_inside:.3f}, kept {matched_kept:.3f}")
    (reproject_ms,) = best_ms(lambda: reproject_depth(real_mm, d435, dst), n=50)
    print(
        f"render: 64x64 {sim_ms:.3f} ms, D435 106x60 {real_ms:.3f} ms ({real_ms / sim_ms:.2f}x); reproject {reproject_ms:.2f} ms"
    )
    _record.write(
        args.results,
        "camera_reprojection",
        args,
        {
            "source_camera": vars(d435),
            "rows": rows,
            "render_ms": {"dataset_64x64": sim_ms, "d435_106x60": real_ms, "d435_fov_64x64": matched_ms},
            "d435_fov_64x64": {"inside": matched_inside, "kept": matched_kept},
            "reproject_ms": reproject_ms,
            "target_mm": TARGET_MM,
        },
        clock,
    )


if __name__ == "__main__":
    main()
