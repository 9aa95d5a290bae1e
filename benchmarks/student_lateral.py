"""The paper's Fig. 6-7: the base's lateral velocity and lateral position while crossing Bar, for
students with and without the Koopman representation (and the teacher beside them).

Each student crosses the same Bar scenes (seen and unseen, the policy's mean, lockstep envs); every
episode is put in its bar's own frame: ``u`` the signed distance from the bar along its normal
(negative before it), ``lateral`` the position along the bar, and its rate. The PNG draws every
episode thinly and the mean per 5 cm bin of ``u`` boldly; the table gives the RMS lateral velocity
and the lateral range within ``--window`` metres of the bar (the paper's claim: the Koopman latent
gives a steadier, less swaying crossing).

    python benchmarks/student_lateral.py --student dwmp=runs/student_dwmp --student dwmp-nokoopman=runs/student_nokoop \\
        [--episodes 10] [--out benchmarks/student_lateral.png]

``--student NAME=RUN_A,RUN_B,RUN_C`` pools a row's seeds under one name (each seed on the same scenes).
"""

from __future__ import annotations

import argparse
import functools
import math
from pathlib import Path

import _record
import matplotlib
import numpy as np

matplotlib.use("Agg")
import matplotlib.pyplot as plt
from student_eval import add_scene_args, checkpoint_label, scenes

from dwmp_data.collect import item_scene
from dwmp_data.episodes import EpisodeData
from dwmp_data.sim.env import EnvConfig
from dwmp_data.sim.scenes import SPLITS, SceneRecord
from dwmp_data.spec import CONTROL_HZ, PRIVILEGED
from dwmp_data.teachers.planner import PlannerConfig
from dwmp_data.teachers.teacher import PrivilegedTeacher, TeacherConfig
from dwmp_data.vec_rollout import TeacherBatchPolicy, run_episodes
from dwmp_models.student import StudentBatchPolicy, load_student, torch_threads

BIN_M = 0.05


def obstacle_frame(scene: SceneRecord, kind: str = "bar") -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """(passage, normal, along, yaw of the normal) of the scene's first ``kind`` component in the
    world's xy plane; the passage is a bar's centre or a slit's centre."""
    comp = next(c for c in scene.components if c.kind == kind)
    n = np.array([math.cos(comp.yaw), math.sin(comp.yaw)])
    return np.asarray(comp.gate, float), n, np.array([-n[1], n[0]]), comp.yaw


def crossing(ep: EpisodeData, scene: SceneRecord, kind: str = "bar") -> dict[str, np.ndarray]:
    """The base in the obstacle's frame, every step: u (along the normal, < 0 before it), lateral, its
    rate, and the heading off the normal (rad, wrapped to (-pi, pi])."""
    c, n, t, yaw = obstacle_frame(scene, kind)
    xy = np.stack([PRIVILEGED.get(p, "base_pos_w")[:2] for p in ep.privileged]) - c
    w, x, y, z = np.stack([PRIVILEGED.get(p, "base_quat_w") for p in ep.privileged]).T
    heading = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)) - yaw
    u, lat = xy @ n, xy @ t
    if u[0] > 0:  # the robot starts on the far side of the normal: flip so it walks towards +u
        u, lat, heading = -u, -lat, heading + math.pi
    heading = np.angle(np.exp(1j * heading))
    return {"u": u, "lateral": lat, "v_lateral": np.gradient(lat) * CONTROL_HZ, "heading": heading}


def family_crossings(args, family: str, kind: str, teachers: dict[str, TeacherConfig] | None = None):
    """(name, description, episodes, curves, items) per policy (:func:`policies`) over ``family``'s
    scenes of student_eval.py, each episode in its first ``kind`` obstacle's frame (:func:`crossing`);
    a name with several runs (seeds) has every run's episodes on the same scenes, ``items`` aligned."""
    items = [it for it in scenes(args.episodes, args.seed, args.difficulty) if it.family == family]
    env_cfg = EnvConfig(max_time_s=args.max_episode_s)
    for name, (batch_policies, desc) in policies(args, teachers).items():
        eps = []
        for policy in batch_policies:
            with torch_threads(1):
                eps += run_episodes(policy, items, env_cfg, args.envs, 2)
        run_items = items * len(batch_policies)
        yield name, desc, eps, [crossing(e, item_scene(it), kind) for e, it in zip(eps, run_items)], run_items


def lead_teachers(field: str, leads: list[float], tag: str) -> dict[str, TeacherConfig]:
    """The default teacher, and one per extra value of a PlannerConfig lead (``field``), named
    ``teacher@<tag><value>``: the teachers a crossing benchmark compares its students with."""
    out = {"teacher": TeacherConfig()}
    for lead in leads:
        out[f"teacher@{tag}{lead:g}"] = TeacherConfig(planner=PlannerConfig(**{field: lead}))
    return out


def policies(args, teachers: dict[str, TeacherConfig] | None = None) -> dict:
    """NAME -> (batch policies, description): the privileged teacher(s) on the env's clock (``teachers``:
    NAME -> config; default the teacher as configured by default), then every --student
    NAME=RUN[,RUN...] (several runs: the seeds of one row, pooled under its name)."""
    out = {
        name: (
            [TeacherBatchPolicy(functools.partial(PrivilegedTeacher, cfg), shadow=True)],
            f"privileged teacher ({cfg.walking_policy}, crouch lead {cfg.planner.crouch_lead} m, sideways lead "
            f"{cfg.planner.sideways_lead} m), on the env's clock",
        )
        for name, cfg in (teachers or {"teacher": TeacherConfig()}).items()
    }
    for spec in args.student:
        name, _, runs = spec.partition("=")
        batch_policies, descs = [], []
        for run in runs.split(","):
            student, norm, ck = load_student(Path(run))
            descs.append(f"{run} ({student.cfg.representation}, {checkpoint_label(run, ck)})")
            batch_policies.append(StudentBatchPolicy(student, norm, args.envs, engine=args.engine))
        out[name] = (batch_policies, "; ".join(descs))
    return out


def summary(curves: list[dict], window: float) -> dict:
    """RMS lateral velocity and mean lateral range within ``window`` of the bar, over episodes that reach it."""
    v, span = [], []
    for cv in curves:
        near = np.abs(cv["u"]) < window
        if near.sum() >= 2:
            v.append(cv["v_lateral"][near])
            span.append(float(np.ptp(cv["lateral"][near])))
    if not v:
        return {"episodes": 0, "rms_v_lateral": None, "lateral_range": None}
    return {
        "episodes": len(v),
        "rms_v_lateral": float(np.sqrt(np.mean(np.concatenate(v) ** 2))),
        "lateral_range": float(np.mean(span)),
    }


def binned(curves: list[dict], key: str, lo: float, hi: float) -> tuple[np.ndarray, np.ndarray]:
    edges = np.arange(lo, hi + BIN_M, BIN_M)
    u = np.concatenate([c["u"] for c in curves])
    y = np.concatenate([c[key] for c in curves])
    idx = np.digitize(u, edges) - 1
    mean = np.array([y[idx == i].mean() if np.any(idx == i) else np.nan for i in range(len(edges) - 1)])
    return (edges[:-1] + edges[1:]) / 2, mean


def draw(ax, curves: list[dict], keys: tuple[str, str], colour: str, name: str, u_range: tuple[float, float]) -> None:
    """One policy's episodes against u, thin, and their mean per bin, bold: ``keys[i]`` in panel i."""
    lo, hi = u_range
    for cv in curves:
        keep = (cv["u"] > lo) & (cv["u"] < hi)
        for a, key in zip(ax, keys):
            a.plot(cv["u"][keep], cv[key][keep], color=colour, alpha=0.15, lw=0.7)
    for a, key in zip(ax, keys):
        x, m = binned(curves, key, lo, hi)
        a.plot(x, m, color=colour, lw=2.2, label=f"{name} (mean of {len(curves)})")


def finish(fig, ax, args, clock, benchmark: str, rows: dict, meta: dict, labels: tuple[str, str, str, str], **extra) -> None:
    """The two panels labelled (``labels``: upper y, lower y, x, title), the PNG saved to ``args.out`` and
    the record written: what student_lateral, student_slit and student_ceil end with."""
    ax[0].set_ylabel(labels[0])
    ax[1].set_ylabel(labels[1])
    ax[1].set_xlabel(labels[2])
    ax[0].set_title(labels[3])
    save(fig, ax, args.out)
    res = {"rows": rows, "policies": meta, "episodes": args.episodes, **extra, "png": str(args.out)}
    _record.write(args.results, benchmark, args, res, clock)


def save(fig, ax, out: Path) -> None:
    """The obstacle's plane marked, a grid and the legend, written to ``out``."""
    for a in ax:
        a.axvline(0.0, color="k", lw=1, ls="--")
        a.grid(alpha=0.3)
    ax[0].legend(loc="upper left", fontsize=8)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_scene_args(ap, 10, "Bar scenes per split", pooled=True)
    ap.add_argument("--window", type=float, default=0.5, help="metres either side of the bar the summary covers")
    ap.add_argument("--out", type=Path, default=Path("benchmarks/student_lateral.png"))
    _record.add_results_arg(ap, "student_lateral")
    args = ap.parse_args()
    if not args.student:
        ap.error("give at least one --student NAME=RUN_DIR")
    clock = _record.start()
    fig, ax = plt.subplots(2, 1, figsize=(9, 8), sharex=True)
    rows, meta = {}, {}
    lo, hi = -1.5, 1.0
    for k, (name, desc, eps, curves, _) in enumerate(family_crossings(args, "bar", "bar")):
        rows[name] = {split: summary([c for c, e in zip(curves, eps) if e.meta.split == split], args.window) for split in SPLITS}
        rows[name]["all"] = summary(curves, args.window)
        rows[name]["success"] = float(np.mean([e.meta.outcome == "success" for e in eps]))
        meta[name] = desc
        draw(ax, curves, ("v_lateral", "lateral"), f"C{k}", name, (lo, hi))
        print(f"{name:16s} " + " ".join(f"{s}: {rows[name][s]}" for s in (*SPLITS, "all")))
    labels = (
        "lateral velocity (m/s)",
        "lateral position (m)",
        "distance past the bar along its normal (m)",
        "Crossing Bar: lateral motion of the base (Fig. 6-7)",
    )
    finish(fig, ax, args, clock, "student_lateral", rows, meta, labels, window_m=args.window)


if __name__ == "__main__":
    main()
