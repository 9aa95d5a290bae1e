"""Choose a student run's checkpoint again, on more validation episodes than its training evaluations had.

Why: ``finetune-student`` keeps ``best.pt`` by ``--eval-episodes`` (4) a cell, and its evaluated
iterations differ by more than four episodes can tell apart (a ceil cell at 1.00, then 0.00 five
iterations later). It keeps every evaluated checkpoint (``evals/itNNNN.pt``) so that a longer
evaluation can choose afterwards: this one. Each is run on the validation scenes (scene seeds from
1,000,000, as the training evaluations' are; ``student_eval.py``'s test scenes start at 2,000,000, so
choosing here does not look at the test), ``--episodes`` a family and split, and the best by
``finetune-student``'s own rule (clean success over every cell, ties by success with contacts
allowed, then the earlier iteration) is copied to ``--out``, a student checkpoint like any other.

    python benchmarks/student_select.py runs/s_e2e_s2 --episodes 12 --out runs/s_e2e_s2/selected.pt \\
        --results benchmarks/results/select_e2e_s2.json
    python benchmarks/student_eval.py --student dwmp-e2e-sel=runs/s_e2e_s2/selected.pt --episodes 20 ...
"""

from __future__ import annotations

import argparse
import json
import shutil
import time
from pathlib import Path

import _record
from student_eval import TEST_SEED, scenes, table_of

from dwmp_data.rollout import EpisodeResult
from dwmp_data.sim.env import EnvConfig
from dwmp_data.sim.scenes import FAMILIES, SPLITS
from dwmp_data.vec_rollout import run_episodes
from dwmp_models.finetune import EVAL_SEED, EVALS, METRICS, mean_success
from dwmp_models.student import BEST, StudentBatchPolicy, load_student, torch_threads


def kept_iterations(run: Path) -> dict[int, Path]:
    """The run's evaluated checkpoints by iteration."""
    files = sorted((run / EVALS).glob("it*.pt"))
    return {int(f.stem[2:]): f for f in files}


def training_scores(run: Path) -> dict[int, float]:
    """The clean success each evaluated iteration had in training (its ``--eval-episodes`` a cell)."""
    f = run / METRICS
    rows = [json.loads(ln) for ln in f.read_text().splitlines() if ln] if f.is_file() else []
    return {r["iteration"]: r["eval_clean_success"] for r in rows if "eval_clean_success" in r}


def choose(scores: dict[int, tuple[float, float]]) -> int:
    """finetune-student's rule: clean success, ties by success with contacts allowed, then the earlier."""
    return max(scores, key=lambda it: (scores[it][0], scores[it][1], -it))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run", type=Path, help="a finetune-student run directory (its evals/ kept: --keep-evals, the default)")
    ap.add_argument("--out", type=Path, required=True, help="where to copy the chosen checkpoint (never overwritten)")
    ap.add_argument("--episodes", type=int, default=12, help="validation episodes per family and split")
    ap.add_argument("--iterations", default=None, help="comma-separated evaluated iterations to compare (default: all kept)")
    ap.add_argument("--seed", type=int, default=EVAL_SEED, help="first validation scene seed (test scenes start at 2,000,000)")
    ap.add_argument("--difficulty", type=float, default=0.0)
    ap.add_argument("--envs", type=int, default=16)
    ap.add_argument("--max-episode-s", type=float, default=30.0)
    ap.add_argument("--engine", choices=("onnx", "torch"), default="onnx", help="what runs the students (as finetune-student)")
    _record.add_results_arg(ap, "student_select")
    args = ap.parse_args()

    kept = kept_iterations(args.run)
    if not kept:
        raise SystemExit(f"{args.run} has no evaluated checkpoints in {EVALS}/ (finetune-student keeps them with --keep-evals)")
    if args.episodes < 1:
        raise SystemExit(f"--episodes must be at least 1, got {args.episodes}")
    if args.iterations:
        want = _record.int_list(args.iterations, "--iterations")
        missing = [i for i in want if i not in kept]
        if missing:
            raise SystemExit(f"{args.run} kept no checkpoint of iteration(s) {missing}; kept: {sorted(kept)}")
        kept = {i: kept[i] for i in want}
    if args.out.exists():
        raise SystemExit(f"{args.out} exists; choose another --out (nothing is overwritten)")
    if args.seed + args.episodes > TEST_SEED:
        raise SystemExit(f"validation scenes would reach the test scenes' seeds ({TEST_SEED:,}): lower --seed or --episodes")

    clock = _record.start()
    items = scenes(args.episodes, args.seed, args.difficulty)
    env_cfg = EnvConfig(max_time_s=args.max_episode_s)
    trained = training_scores(args.run)
    rows, scores = {}, {}
    for it, path in sorted(kept.items()):
        t0 = time.perf_counter()
        student, norm, _ = load_student(path)
        with torch_threads(1):
            eps = run_episodes(StudentBatchPolicy(student, norm, args.envs, engine=args.engine), items, env_cfg, args.envs, 2)
        table = table_of([EpisodeResult.of(e.meta) for e in eps])
        scores[it] = (mean_success(table), mean_success(table, "success"))
        rows[str(it)] = {
            "table": table,
            "clean_success": scores[it][0],
            "success": scores[it][1],
            "training_clean_success": trained.get(it),
            "wall_s": time.perf_counter() - t0,
        }
        cells = " ".join(f"{f} {table[s][f]['clean_success']:.2f}" for s in SPLITS for f in ("ceil", "narrow"))
        print(f"iteration {it:4d}: validation clean {scores[it][0]:.3f} (training {trained.get(it)}), {cells}", flush=True)

    chosen = choose(scores)
    best_it = load_student(args.run / BEST)[2]["iteration"] if (args.run / BEST).exists() else None
    args.out.parent.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(kept[chosen], args.out)
    print(f"chosen: iteration {chosen} (best.pt: iteration {best_it}) -> {args.out}")
    _record.write(
        args.results,
        "student_select",
        args,
        {
            "run": str(args.run),
            "families": list(FAMILIES),
            "episodes": args.episodes,
            "iterations": rows,
            "chosen": chosen,
            "best_pt_iteration": best_it,
            "out": str(args.out),
        },
        clock,
    )


if __name__ == "__main__":
    main()
