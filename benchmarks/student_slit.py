"""How teacher and students pass Narrow's slit: turned sideways (the teacher's way through a slit
narrower than the robot's shoulders), how far off the slit's centre, and whether they touch it.

A slit of 0.40-0.55 m leaves ~5 cm either side of the robot's 0.29 m depth and is narrower than its
0.43 m tucked width, so the teacher stops ~0.7 m before the wall, turns 90 degrees in place and
strafes through. A student that walks on facing the wall squeezes through with contacts, or not at
all. Clean success says that it failed; this says how. Each policy runs the same Narrow scenes
(seen and unseen, the policy's mean, lockstep envs), every episode in its slit's frame: ``u`` the
distance past the wall's centre plane along its normal, ``lateral`` the offset from the slit's
centre along the wall, ``heading`` the base's yaw off the normal. At the step the base crosses the
wall's centre plane the table takes the turn error (degrees off sideways, 0 = the teacher's pose)
and the offset, and where the turn was done (the distance before that plane at which the heading
first came within 20 degrees of sideways); the PNG draws the heading and the offset against ``u``.

    python benchmarks/student_slit.py --student dwmp=runs/student_dwmp [--episodes 10] \\
        [--out benchmarks/student_slit.png]
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import _record
import matplotlib
import numpy as np

matplotlib.use("Agg")
import matplotlib.pyplot as plt
from student_eval import add_scene_args
from student_lateral import draw, family_crossings, finish, lead_teachers

from dwmp_data.rollout import EpisodeResult
from dwmp_data.sim.scenes import SPLITS

#: A crossing counts as sideways within this many degrees of the teacher's 90-degree turn.
SIDEWAYS_DEG = 20.0


def at_wall(curve: dict[str, np.ndarray]) -> dict | None:
    """Turn error (deg off sideways) and |offset| (m) at the first step past the wall's centre plane;
    None when the episode never gets there."""
    past = np.flatnonzero(curve["u"] >= 0.0)
    if not len(past):
        return None
    i = int(past[0])
    errors = np.abs(90.0 - np.degrees(np.abs(curve["heading"][: i + 1])))
    turned = np.flatnonzero(errors <= SIDEWAYS_DEG)
    return {
        "turn_error_deg": float(errors[i]),
        "offset_m": abs(float(curve["lateral"][i])),
        "turned_m": -float(curve["u"][turned[0]]) if len(turned) else math.nan,
    }


def summary(crossings: list[dict | None], results: list[EpisodeResult]) -> dict:
    reached = [c for c in crossings if c is not None]
    out = {
        "episodes": len(crossings),
        "reached_wall": len(reached) / len(crossings),
        "clean_success": float(np.mean([r.clean_success for r in results])),
        "success": float(np.mean([r.outcome == "success" for r in results])),
    }
    if reached:
        turn = np.array([c["turn_error_deg"] for c in reached])
        out.update(
            sideways=float(np.mean(turn <= SIDEWAYS_DEG)),
            median_turn_error_deg=float(np.median(turn)),
            mean_offset_m=float(np.mean([c["offset_m"] for c in reached])),
        )
        turned = [c["turned_m"] for c in reached if not math.isnan(c["turned_m"])]
        out["median_turned_m"] = float(np.median(turned)) if turned else None
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_scene_args(ap, 10, "Narrow scenes per split", pooled=True)
    ap.add_argument(
        "--sideways-lead",
        type=float,
        action="append",
        default=[],
        help="also run the teacher with this PlannerConfig.sideways_lead (m before the wall's face; repeatable)",
    )
    ap.add_argument("--out", type=Path, default=Path("benchmarks/student_slit.png"))
    _record.add_results_arg(ap, "student_slit")
    args = ap.parse_args()
    clock = _record.start()
    fig, ax = plt.subplots(2, 1, figsize=(9, 8), sharex=True)
    rows, meta = {}, {}
    lo, hi = -1.5, 1.0
    for k, (name, desc, eps, curves, _) in enumerate(
        family_crossings(args, "narrow", "narrow", lead_teachers("sideways_lead", args.sideways_lead, "side"))
    ):
        results = [EpisodeResult.of(e.meta) for e in eps]
        walls = [at_wall(c) for c in curves]
        rows[name] = {
            split: summary([w for w, r in zip(walls, results) if r.split == split], [r for r in results if r.split == split])
            for split in SPLITS
        }
        meta[name] = desc
        for cv in curves:
            cv["heading_deg"] = np.degrees(np.abs(cv["heading"]))
        draw(ax, curves, ("heading_deg", "lateral"), f"C{k}", name, (lo, hi))
        print(f"{name:16s} " + " ".join(f"{s}: {rows[name][s]}" for s in SPLITS))
    ax[0].axhline(90.0, color="k", lw=0.8, ls=":")
    labels = (
        "|heading off the wall's normal| (deg; 90 = sideways)",
        "offset from the slit's centre (m)",
        "distance past the wall's centre plane along its normal (m)",
        "Passing Narrow's slit: turn and offset of the base",
    )
    finish(fig, ax, args, clock, "student_slit", rows, meta, labels, sideways_deg=SIDEWAYS_DEG)


if __name__ == "__main__":
    main()
