"""How teacher and students pass under Ceil's ceiling: the robot's clearance to it, and whether they touch.

The teacher crouches (its walking policy fed a crouch posture) and passes a default ceiling with a
few centimetres to spare; a student touches it with its torso when its crouch is shallower or
later than the teacher's. Clean success says that it failed; this says by how much. Each policy runs
the same Ceil scenes (seen and unseen, the policy's mean, lockstep envs); every recorded step
within ``--window`` m of the ceiling is put back in the scene by forward kinematics, and the
clearance is the smallest distance between a collidable robot geom and the ceiling
(``mj_geomDistance``: negative inside it). ``u`` is the distance past the ceiling's centre plane
along its normal. The table takes per episode the smallest clearance and the pelvis height under the
ceiling (``|u|`` within its half depth), and when: the distance before the near face at which the
ceiling first comes into the depth camera's view (a student can react no earlier) and at which the
pelvis gets down; the PNG draws clearance and pelvis height against ``u``.

    python benchmarks/student_ceil.py --student dwmp=runs/student_dwmp [--episodes 10] \\
        [--out benchmarks/student_ceil.png]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import _record
import matplotlib
import mujoco
import numpy as np

matplotlib.use("Agg")
import matplotlib.pyplot as plt
from student_eval import add_scene_args
from student_lateral import draw, family_crossings, finish, lead_teachers

from dwmp_data.collect import item_scene
from dwmp_data.episodes import EpisodeData
from dwmp_data.rollout import EpisodeResult
from dwmp_data.sim.depth import DepthCamera, DepthConfig
from dwmp_data.sim.robot import OBSTACLE_PREFIX, ModelIndex, build_model, build_world_model, set_pose
from dwmp_data.sim.scenes import SPLITS, SceneRecord
from dwmp_data.spec import PRIVILEGED

#: Distances beyond this are not resolved (m): a clearance this large is "far".
FAR = 0.5
#: The ceiling is "in view" once this share of the depth image's pixels hits it (clean depth).
IN_VIEW = 0.005
#: Pelvis height (m) below which the robot counts as crouched: under the ceiling teacher and students
#: hold 0.64-0.67 m, upright walking 0.76-0.79 m.
DOWN_Z = 0.68


def clearance(ep: EpisodeData, scene: SceneRecord, near: np.ndarray) -> np.ndarray:
    """(T,) smallest distance between a collidable robot geom and the ceiling at the ``near`` steps
    (NaN elsewhere), from the recorded pose by forward kinematics."""
    m = build_model(scene)
    d = mujoco.MjData(m)
    idx = ModelIndex.of(m)
    robot = [g for g in idx.robot_geoms if m.geom_contype[g] or m.geom_conaffinity[g]]
    out = np.full(len(ep), np.nan)
    fromto = np.zeros(6)
    for t in np.flatnonzero(near):
        set_pose(d, idx, ep.state[t], ep.privileged[t])
        mujoco.mj_kinematics(m, d)
        out[t] = min(mujoco.mj_geomDistance(m, d, int(g), int(o), FAR, fromto) for g in robot for o in idx.obstacle_geoms)
    return out


def in_view(ep: EpisodeData, scene: SceneRecord, face: np.ndarray) -> float:
    """The distance before the ceiling's near face (m) at which the ceiling first fills ``IN_VIEW``
    of the depth camera's image, from the recorded pose (clean depth, every control step); NaN if never."""
    m, world = build_model(scene), build_world_model(scene)
    d = mujoco.MjData(m)
    idx = ModelIndex.of(m)
    cam = DepthCamera(world, idx.camera, DepthConfig())
    ceiling = [g for g in range(world.ngeom) if world.geom(g).name.startswith(OBSTACLE_PREFIX)]
    for t in np.flatnonzero(face > 0):
        set_pose(d, idx, ep.state[t], ep.privileged[t])
        mujoco.mj_kinematics(m, d)
        mujoco.mj_camlight(m, d)
        cam.render(d)
        if np.isin(cam.last_hits(), ceiling).mean() >= IN_VIEW:
            return float(face[t])
    return float("nan")


def down_at(face: np.ndarray, z: np.ndarray) -> float:
    """The distance before the near face (m; < 0: past it) at which the pelvis first gets below
    ``DOWN_Z``; NaN if never."""
    hit = np.flatnonzero((z < DOWN_Z) & (face > -2.0))
    return float(face[hit[0]]) if len(hit) else float("nan")


def summary(curves: list[dict], results: list[EpisodeResult]) -> dict:
    under = [c for c in curves if np.isfinite(c["under_z"]).any()]
    out = {
        "episodes": len(curves),
        "clean_success": float(np.mean([r.clean_success for r in results])),
        "success": float(np.mean([r.outcome == "success" for r in results])),
        "reached": len(under) / len(curves),
    }
    if under:
        lows = np.array([np.nanmin(c["clearance"]) for c in under])
        out.update(
            median_min_clearance_m=float(np.median(lows)),
            touched=float(np.mean(lows <= 0.0)),
            mean_pelvis_z_under=float(np.mean([np.nanmean(c["under_z"]) for c in under])),
            median_in_view_m=float(np.nanmedian([c["in_view_m"] for c in under])),
            median_down_m=float(np.nanmedian([c["down_m"] for c in under])),
        )
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_scene_args(ap, 10, "Ceil scenes per split", pooled=True)
    ap.add_argument("--window", type=float, default=1.0, help="m either side of the ceiling's centre plane measured")
    ap.add_argument(
        "--crouch-lead",
        type=float,
        action="append",
        default=[],
        help="also run the teacher with this PlannerConfig.crouch_lead (m before the ceiling's face; repeatable)",
    )
    ap.add_argument("--out", type=Path, default=Path("benchmarks/student_ceil.png"))
    _record.add_results_arg(ap, "student_ceil")
    args = ap.parse_args()
    clock = _record.start()
    fig, ax = plt.subplots(2, 1, figsize=(9, 8), sharex=True)
    rows, meta = {}, {}
    for k, (name, desc, eps, curves, items) in enumerate(
        family_crossings(args, "ceil", "ceil", lead_teachers("crouch_lead", args.crouch_lead, "lead"))
    ):
        results = [EpisodeResult.of(e.meta) for e in eps]
        for cv, ep, it in zip(curves, eps, items):
            scene = item_scene(it)
            half = next(c for c in scene.components if c.kind == "ceil").half_depth
            cv["clearance"] = clearance(ep, scene, np.abs(cv["u"]) <= args.window)
            z = np.array([PRIVILEGED.get(p, "base_pos_w")[2] for p in ep.privileged])
            cv["pelvis_z"], cv["under_z"] = z, np.where(np.abs(cv["u"]) <= half, z, np.nan)
            face = -cv["u"] - half
            cv["in_view_m"], cv["down_m"] = in_view(ep, scene, face), down_at(face, z)
        rows[name] = {
            split: summary([c for c, r in zip(curves, results) if r.split == split], [r for r in results if r.split == split])
            for split in SPLITS
        }
        meta[name] = desc
        draw(ax, curves, ("clearance", "pelvis_z"), f"C{k}", name, (-args.window, args.window))
        print(f"{name:16s} " + " ".join(f"{s}: {rows[name][s]}" for s in SPLITS))
    ax[0].axhline(0.0, color="k", lw=0.8, ls=":")
    labels = (
        "clearance to the ceiling (m; < 0: inside it)",
        "pelvis height (m)",
        "distance past the ceiling's centre plane along its normal (m)",
        "Passing under Ceil's ceiling: clearance and pelvis height",
    )
    finish(fig, ax, args, clock, "student_ceil", rows, meta, labels, window_m=args.window)


if __name__ == "__main__":
    main()
