"""Table III: success per obstacle family, seen and unseen, for the teacher and trained students, on
the same scenes and seeds.

Clean success (reached the target without touching any obstacle) is the paper's metric: its
episodes end at a collision, and since episodes are deterministic, an episode is clean exactly when
the same episode with ``--contact-terminates`` succeeds. Success with contacts allowed is beside it.
The teacher runs as ``dwmp eval`` runs it (its own gait clock); students run in lockstep envs
(``dwmp_data.vec_rollout``), their best checkpoints, the policy's mean.

    python benchmarks/student_eval.py --student dwmp=runs/student_dwmp [--student raw=runs/student_raw] [--episodes 20]

A student trained on another teacher's data and labels (``finetune-student --teacher
teacher+bar_wip+search``) is compared with that teacher: ``--teacher teacher+bar_wip+search``. Its
teacher row then differs from the default teacher's, which student_table.py refuses to merge: write
it outside that script's default ``student_eval*.json`` (``--results
benchmarks/results/student_search_eval.json``).
"""

from __future__ import annotations

import argparse
import json
import shutil
import time
from pathlib import Path

import _record

from cli.policies import teacher_config_of
from dwmp_data.collect import PlanItem
from dwmp_data.rollout import EpisodeResult, contact_summary, evaluate, summarise
from dwmp_data.sim.env import EnvConfig
from dwmp_data.sim.scenes import FAMILIES, SPLITS
from dwmp_data.teachers.teacher import PrivilegedTeacher
from dwmp_data.vec_rollout import run_episodes
from dwmp_models.student import StudentBatchPolicy, load_student, torch_threads

#: The paper's Table III (success per family: ceil, bar, narrow, mbar, mceilbar).
PAPER = {
    "DWMP": (0.95, 0.85, 0.90, 0.90, 0.85),
    "HumanoidPF": (0.90, 0.85, 0.85, 0.80, 0.90),
    "Dreamer-v3": (0.85, 0.65, 0.75, 0.70, 0.85),
    "VAE": (0.80, 0.80, 0.85, 0.80, 0.70),
    "direct distillation": (0.85, 0.90, 0.90, 0.75, 0.80),
}


#: finetune-student settings added after runs were first evaluated, with the default that reproduces
#: those runs: left out of a run's setup at that default, so that a run trained since still counts as
#: a seed of the same recipe.
ADDED_AT_DEFAULT = {"nll_beta": 0.0, "nll_beta_per": "joint", "clone": "label"}

#: The test scenes' first seed: apart from finetune-student's validation scenes (EVAL_SEED, 1,000,000 on).
TEST_SEED = 2_000_000


def scenes(episodes: int, seed: int, difficulty: float) -> list[PlanItem]:
    """``episodes`` scenes per family and split; scene seed ``seed + k``: the scenes ``rollout.evaluate``
    (the teacher's row) runs, as plan items for the students' lockstep envs."""
    items = []
    for split in SPLITS:
        for fam in FAMILIES:
            for k in range(episodes):
                items.append(PlanItem(len(items), fam, split, seed + k, difficulty))
    return items


def run_record(run: str, ck: dict, representation: str) -> dict:
    """How a student was trained: its seed, and everything that must match for two runs to count
    as seeds of one row (the budget, the teacher data, the world model's settings)."""
    st = ck["settings"]
    ft = dict(st["finetune"])
    seed = ft.pop("seed")
    for k in ("threads", "device"):  # how fast, not what is learned
        ft.pop(k, None)
    for k, default in ADDED_AT_DEFAULT.items():  # at its default, a later setting changes nothing learned
        if ft.get(k, default) == default:
            ft.pop(k, None)
    setup = {"finetune": ft, "student": st["student"], "env": st["env"], "world_model": ck.get("world_model_config")}
    if st.get("bar_residual") or st.get("bar_search"):  # a labeller other than the default teacher's
        setup["labeller"] = {k: st.get(k) for k in ("walking_policy", "bar_residual", "bar_search")}
    return {
        "run": run,
        "representation": representation,
        "seed": seed,
        "best_iteration": ck["iteration"],
        "iterations_run": iterations_run(Path(run)),
        "teacher_dataset": ck["teacher_dataset"]["identity"],
        "setup": setup,
    }


def iterations_run(run: Path) -> int | None:
    """The last iteration the run finished (a run stopped early has fewer than it was set to)."""
    f = run / "metrics.jsonl"
    lines = [ln for ln in f.read_text().splitlines() if ln] if f.is_file() else []
    return json.loads(lines[-1])["iteration"] if lines else None


def checkpoint_label(run: str, ck: dict) -> str:
    """Which checkpoint of a run was loaded: a run directory's best.pt, or the file given (e.g. last.pt)."""
    which = "best checkpoint" if Path(run).is_dir() else Path(run).name
    return f"{which}: iteration {ck['iteration']}"


def keep_metrics(run: Path, name: str, seed: int) -> str | None:
    """A copy of the run's per-iteration metrics beside the results (student_curves.py reads it):
    the run directory does not outlive the machine it trained on."""
    src = run / "metrics.jsonl"
    if not src.is_file():
        return None
    dst = _record.RESULTS_DIR / "student_runs" / f"{name}-seed{seed}.jsonl"
    dst.parent.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(src, dst)
    return _record._rel(str(dst))


def table_of(results: list[EpisodeResult]) -> dict:
    return {split: summarise([r for r in results if r.split == split]) for split in SPLITS}


def add_scene_args(ap, episodes: int, what: str, pooled: bool = False) -> None:
    """The students and the scenes they are compared on (this script's and student_lateral's; ``pooled``:
    a name may hold several runs, its seeds)."""
    student = (
        "NAME=RUN_DIR[,RUN_DIR...] (repeatable; several runs: one row's seeds, pooled)" if pooled else "NAME=RUN_DIR (repeatable)"
    )
    ap.add_argument("--student", action="append", default=[], help=student)
    ap.add_argument("--episodes", type=int, default=episodes, help=what)
    ap.add_argument("--seed", type=int, default=TEST_SEED)
    ap.add_argument("--difficulty", type=float, default=0.0)
    ap.add_argument("--envs", type=int, default=16)
    ap.add_argument("--max-episode-s", type=float, default=30.0)
    ap.add_argument("--engine", choices=("onnx", "torch"), default="onnx", help="what runs the students (as finetune-student)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_scene_args(ap, 20, "per family and split")
    ap.add_argument("--teacher", default="teacher", help="the teacher's row: a teacher spec as dwmp eval takes it")
    _record.add_results_arg(ap, "student_eval")
    args = ap.parse_args()
    clock = _record.start()
    items = scenes(args.episodes, args.seed, args.difficulty)
    env_cfg = EnvConfig(max_time_s=args.max_episode_s)
    rows, walls = {}, {}

    teacher = PrivilegedTeacher(teacher_config_of(args.teacher))
    t0 = time.perf_counter()
    res = [
        r
        for split in SPLITS
        for r in evaluate(teacher, list(FAMILIES), split, args.episodes, args.seed, args.difficulty, env_cfg)
    ]
    rows["teacher"], walls["teacher"] = table_of(res), time.perf_counter() - t0
    touched = {"teacher": contact_summary(res)}  # per family, both splits: what a clean cell failed on
    who = "fastsac" if args.teacher == "teacher" else args.teacher
    meta = {"teacher": f"privileged teacher ({who}), exploration 0"}
    runs = {}  # what student_table.py checks before it averages runs as seeds of one row

    for spec in args.student:
        name, _, run = spec.partition("=")
        t0 = time.perf_counter()
        student, norm, ck = load_student(Path(run))
        with torch_threads(1):
            eps = run_episodes(StudentBatchPolicy(student, norm, args.envs, engine=args.engine), items, env_cfg, args.envs, 2)
        res = [EpisodeResult.of(e.meta) for e in eps]
        rows[name], walls[name] = table_of(res), time.perf_counter() - t0
        touched[name] = contact_summary(res)
        done, planned = iterations_run(Path(run)), ck["settings"]["finetune"]["iterations"]
        stopped = f", stopped after {done} of {planned} iterations" if done is not None and done < planned else ""
        meta[name] = f"{run} ({student.cfg.representation}, {checkpoint_label(run, ck)}{stopped})"
        runs[name] = {**run_record(run, ck, student.cfg.representation), "engine": args.engine}
        runs[name]["metrics"] = keep_metrics(Path(run), name, runs[name]["seed"])
    for name, t in rows.items():
        for split in SPLITS:
            line = " ".join(f"{f} {t[split][f]['clean_success']:.2f}/{t[split][f]['success']:.2f}" for f in FAMILIES)
            print(f"{name:10s} {split:6s} clean/success: {line}")
    _record.write(
        args.results,
        "student_eval",
        args,
        {
            "families": list(FAMILIES),
            "rows": rows,
            "contacts": touched,
            "policies": meta,
            "runs": runs,
            "wall_s": walls,
            "paper": PAPER,
            "episodes": args.episodes,
        },
        clock,
    )


if __name__ == "__main__":
    main()
