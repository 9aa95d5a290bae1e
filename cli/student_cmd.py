"""``dwmp finetune-student`` (the paper's Phase 2, Algorithm 1) and ``dwmp export-onnx``."""

from __future__ import annotations

from dataclasses import fields, replace
from pathlib import Path

import typer
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

from cli.common import console, friendly, out
from cli.options import Group, RolloutOptions, with_configs
from cli.policies import teacher_config_of
from dwmp_data.sim.rewards import RewardConfig
from dwmp_models.config import FinetuneConfig, StudentConfig

#: The student's training scenes and sensors; the teacher spec names the walking policy that labels its states.
STUDENT_ROLLOUT = Group(
    RolloutOptions,
    "Scenes",
    rename={"policy": "teacher"},
    omit={
        "exploration": "the student executes its policy's mean; the teacher's labels are the expert's (level 0)",
        "depth": "the student sees depth, so it is always rendered",
        "seed": "--seed seeds the scene plan with the weights and batches",
    },
)


#: The env's task reward (dwmp_data/sim/rewards.py): what --lambda-rl's advantages are computed from.
STUDENT_REWARD = Group(
    RewardConfig,
    "Reward (the reward term's, --lambda-rl)",
    rename={f.name: "reward_" + f.name.removeprefix("w_") for f in fields(RewardConfig)},
)


@friendly
@with_configs(
    student=Group(StudentConfig, "Student"),
    cfg=Group(FinetuneConfig, "Algorithm 1"),
    rollout=STUDENT_ROLLOUT,
    reward=STUDENT_REWARD,
)
def finetune_student_command(
    student: StudentConfig,
    cfg: FinetuneConfig,
    rollout: RolloutOptions,
    reward: RewardConfig,
    teacher_dataset: Path = typer.Option(..., help="D_teacher: a LeRobot dataset of teacher episodes (`dwmp collect`)."),
    world_model: Path = typer.Option(
        None, help="`dwmp pretrain` run (or .pt) whose model gives the representation (all but --representation raw)."
    ),
    out_dir: Path = typer.Option(
        Path("runs/student_dwmp"),
        "--out",
        help="Run directory: last.pt, best.pt (best clean success), metrics.jsonl, summary.json.",
    ),
    student_dataset: Path = typer.Option(
        None, help="Where the student's episodes go as a LeRobot dataset (default: OUT/student_dataset)."
    ),
    resume: bool = typer.Option(False, "--resume", help="Continue the run in --out from its checkpoint (same settings)."),
) -> None:
    """Train a deployable student on the fused world-model latent (Algorithm 1): DAgger rollouts in
    lockstep environments, world-model encoders adapting on student data, behaviour cloning from the
    teacher on D_teacher and on the relabelled D_student.

    Ctrl-C (or SIGTERM) stops after the iteration in progress with a checkpoint; --resume continues
    to the same result as an uninterrupted run. Every --eval-every iterations the student is
    evaluated on every family, seen and unseen, and best.pt keeps the best clean success.
    """
    from dwmp_models.finetune import finetune_student

    teacher = teacher_config_of(rollout.policy)

    columns = (
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("{task.fields[rate]} env-steps/s"),
        TextColumn("train success {task.fields[sr]}"),
        TextColumn("eval clean {task.fields[ev]}"),
        TextColumn("bc {task.fields[bc]}"),
        TimeElapsedColumn(),
        TextColumn("ETA"),
        TimeRemainingColumn(),
    )
    with Progress(*columns, console=console) as bar:
        task = bar.add_task(f"student {student.representation}", total=cfg.iterations, rate="-", sr="-", ev="-", bc="-")

        def on_iteration(row):
            ev = row.get("eval_clean_success")
            bar.update(
                task,
                completed=row["iteration"],
                rate=f"{row['env_steps_per_s']:,.0f}",
                sr=f"{row['train_success']:.2f}",
                ev=f"{ev:.2f}" if ev is not None else bar.tasks[task].fields["ev"],
                bc=f"{row.get('policy_loss', float('nan')):.3g}",
            )

        try:
            summary = finetune_student(
                teacher_dataset,
                world_model,
                out_dir,
                cfg,
                student,
                rollout.families,
                rollout.split,
                rollout.difficulty,
                replace(rollout.env_config(), reward=reward),
                student_dataset=student_dataset,
                resume=resume,
                walking_policy=teacher.walking_policy,
                bar_residual=teacher.bar_residual,
                bar_search=teacher.bar_search,
                on_iteration=on_iteration,
                log=console.print,
            )
        except KeyboardInterrupt:
            raise typer.Exit(130) from None
    best = summary["best"]
    msg = f"{out_dir}: iteration {summary['iteration']}"
    if best:
        msg += f", best eval clean success {best['clean_success']:.2f} at iteration {best['iteration']} ({out_dir}/best.pt)"
    out.print(msg)


@friendly
def export_onnx_command(
    student: Path = typer.Option(..., help="`dwmp finetune-student` run directory (or a .pt file)."),
    out_path: Path = typer.Option(Path("student.onnx"), "--out", help="ONNX file to write."),
    which: str = typer.Option("best", help="best (best clean success) | last checkpoint of the run."),
) -> None:
    """The student's encoders and policy as one ONNX step function for the robot: normalised
    proprioception, depth in [0, 1] and the carried state in; the joint-target mean and the new state out."""
    from dwmp_models.export import export_student_onnx
    from dwmp_models.student import load_student

    model, norm, _ = load_student(student, which)
    names = export_student_onnx(model, norm, out_path)
    out.print(f"wrote {out_path} (inputs: {', '.join(names)})")
