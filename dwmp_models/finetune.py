"""Phase 2 of the paper: Algorithm 1, student policy training with world-model finetuning.

    1  initialise pi_theta, D_student <- {}                          init(), warm_start()
    2  for iteration = 1 .. N:
    3      roll out pi_theta in the environment                        rollout()
    4      store the transitions in D_student (+ the LeRobot dataset)  store()
    5      update the Koopman model and the RSSM on D_student          update_world_model()
    6      update pi_theta with L_student on D_student and D_teacher   update_policy()
       (every --eval-every iterations: evaluate on every family, seen and unseen; keep the best)

Line 1 initialises pi_theta by ``bc_warmup_steps`` of behaviour cloning on D_teacher alone. Pure
behaviour cloning is not enough here (measured: a student fitting the teacher's actions to -8 to -10
nats falls after 70-100 steps, whether or not a_{t-1} is in its input and whether or not the
exploring teacher episodes are left out): the DAgger iterations that follow are what make it walk,
and the warm start makes their first states the teacher's rather than a random policy's.

Line 3 runs ``envs`` environments in lockstep with one batched forward pass of the encoders and
the policy per control step (:mod:`dwmp_data.vec_rollout`); the executed action is the policy's
mean (or, with ``beta`` > 0, DAgger's mixture: on that share of steps the teacher's label). Every
student step is labelled by the privileged teacher for that state (DAgger): the
teacher shadows the executed history (``PrivilegedTeacher.label``), and the student carries the
env's own gait clock.

Line 5 trains the encoders (Koopman phi/psi, the depth VAE, the posterior, decoders) by the world
model's own loss on student windows; the transition layers (K, the GRU and the prior) stay as
pretrained (the paper's Fig. 1). ``warmup=False`` starts the world model from random weights
(Fig. 4's ablation); its validation depth reconstruction on held-out teacher windows is logged
every iteration (``val_depth_mse``) to draw Fig. 4.

Line 6, Eq. (student_loss): lambda_bc x the Gaussian negative log-likelihood of the teacher's
actions, on D_teacher windows (what the teacher executed, or its exploration-free labels where the
dataset stores them: ``dwmp collect --label``, ``--clone``) and on relabelled D_student windows (the
label of the student's own states), plus the reward term ``lambda_rl`` x advantage-weighted regression
(AWR) on D_student: the executed actions' log-likelihood weighted by exp(advantage), advantages from
a critic fitted to the env's discounted return. Rollouts with the policy's mean execute nothing
but the mean, so the term needs ``explore_std`` > 0 (noise on the mean in training rollouts; the
paper samples a_t ~ pi_theta). Off by default. ``nll_beta`` > 0 weights the BC term by the
policy's std (beta-NLL, per joint or per step), so that states where it is unsure keep their pull on its mean.

Every iteration ends with a checkpoint (policy, world model, optimisers, every RNG, the replay
buffer as a pointer into the run's LeRobot dataset, evaluation history): a run killed at any point
resumes with ``resume=True`` to the same result as an uninterrupted run. The dataset is written
before the checkpoint; an iteration whose episodes reached the dataset but whose checkpoint did
not is re-run on resume (its rollouts are deterministic) without writing them twice.
"""

from __future__ import annotations

import functools
import json
import math
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import torch

from dwmp_data.collect import CollectPlan, PlanItem
from dwmp_data.episodes import EpisodeData
from dwmp_data.errors import DatasetError, ExistsError, MissingError, UsageError
from dwmp_data.features import DEPTH_KEY, MODEL_KEYS, TEACHER_ACTION_KEY
from dwmp_data.lerobot_io import EpisodeWriter, episode_table
from dwmp_data.provenance import code_starts
from dwmp_data.rollout import EpisodeResult, is_clean_success, summarise
from dwmp_data.sampler import FrameStore, WindowSampler, read_dataset_episodes
from dwmp_data.signals import StopRequest
from dwmp_data.sim.env import EnvConfig
from dwmp_data.sim.scenes import SPLITS
from dwmp_data.spec import wire_signature
from dwmp_data.teachers.bar_search import BarSearchConfig
from dwmp_data.teachers.teacher import PrivilegedTeacher, TeacherConfig
from dwmp_data.vec_rollout import run_episodes
from dwmp_models.batch import Batch, Normalizer
from dwmp_models.checkpoint import CheckpointError, dataset_identity, load_world_model, save_checkpoint
from dwmp_models.config import FinetuneConfig, StudentConfig, WorldModelConfig
from dwmp_models.evaluate import masked_depth_mse
from dwmp_models.factory import build_world_model
from dwmp_models.layers import masked_mean, mlp
from dwmp_models.replay import ReplayBuffer
from dwmp_models.student import BEST, LAST, STUDENT_FORMAT, Student, StudentBatchPolicy, build_student, torch_threads

#: Evaluation scenes use their own seeds, far from the training plan's (seed + i).
EVAL_SEED = 1_000_000
#: Settings a resumed run may change; anything else must match the checkpoint. (The warm start is
#: done before the first checkpoint, so its length cannot change what a resumed run does.)
RESUMABLE = frozenset({"iterations", "eval_every", "threads", "device", "bc_warmup_steps", "engine", "keep_evals"})
VAL_WINDOWS = 32
METRICS = "metrics.jsonl"
EVALS = "evals"  # every evaluated iteration's checkpoint (FinetuneConfig.keep_evals)


# ---------------------------------------------------------------- line 1
def init_world_model(world_model: Path | None, scfg: StudentConfig, warmup: bool, store: FrameStore, train_eps, seed: int):
    """(world model or None, normaliser, its config or None) for the representation."""
    kind = scfg.model_kind
    if kind is None:
        if world_model is not None:
            raise UsageError("--representation raw trains its own encoder: it takes no --world-model")
        return None, Normalizer.fit(store, train_eps), None
    if world_model is None:
        raise UsageError(f"--representation {scfg.representation} reads a {kind} world model: pass --world-model RUN_DIR")
    model, norm, ck = load_world_model(world_model)
    if model.kind != kind:
        raise UsageError(
            f"--representation {scfg.representation} needs a {kind} world model; {world_model} holds a {model.kind} model"
        )
    cfg = WorldModelConfig.from_dict(ck["model_config"])
    if not warmup:  # Fig. 4's ablation: the same architecture from random weights, statistics from the teacher data
        torch.manual_seed(seed)
        model, norm = build_world_model(cfg), Normalizer.fit(store, train_eps)
    return model.train(), norm, cfg


def freeze_transitions(student: Student) -> None:
    model = student.representation.world_model
    if model is not None:
        for p in model.transition_parameters():
            p.requires_grad_(False)


def policy_param_groups(student: Student, cfg: FinetuneConfig) -> list[dict]:
    """What L_student trains: the head (and raw's own encoder) at --lr; a world model's encoders at
    --wm-lr when the policy loss trains them too (``policy_trains_encoders``): pretrained, they move
    at the rate their own loss moves them."""
    rep = student.representation
    groups = [{"params": list(student.head.parameters()), "lr": cfg.lr}]
    if rep.trained_by_policy_loss:
        if rep.world_model is None:
            groups[0]["params"] += list(rep.parameters())
        else:
            groups.append({"params": rep.world_model.encoder_parameters(), "lr": cfg.wm_lr})
    return groups


def lr_scale(cfg: FinetuneConfig, iteration: int) -> float:
    """--lr-final's cosine: 1 at iteration 1, ``lr_final`` at ``iterations``."""
    if cfg.iterations <= 1:
        return 1.0
    progress = min(1.0, (iteration - 1) / (cfg.iterations - 1))
    return cfg.lr_final + (1.0 - cfg.lr_final) * 0.5 * (1.0 + math.cos(math.pi * progress))


def set_policy_lr(opt, base_lrs: list[float], cfg: FinetuneConfig, iteration: int) -> float:
    """Every L_student group (``policy_param_groups``' order) at its start rate times ``lr_scale``;
    returns the policy head's rate. The start rates come from the settings, not from the optimiser,
    whose groups a resumed checkpoint overwrites."""
    scale = lr_scale(cfg, iteration)
    for g, base in zip(opt.param_groups, base_lrs, strict=True):
        g["lr"] = base * scale
    return opt.param_groups[0]["lr"]


# ---------------------------------------------------------------- line 3
def iteration_items(plan: CollectPlan, cfg: FinetuneConfig, iteration: int) -> list[PlanItem]:
    n = cfg.episodes_per_iter
    return plan.items((iteration - 1) * n, iteration * n)


def rollout(
    student: Student,
    norm: Normalizer,
    items: list[PlanItem],
    env_cfg: EnvConfig,
    cfg: FinetuneConfig,
    teacher_cfg: TeacherConfig,
    labels: bool = True,
    beta: float = 0.0,
    explore_std: float = 0.0,
) -> list[EpisodeData]:
    """The student in ``min(envs, len(items))`` lockstep environments, labelled by the teacher (DAgger);
    ``beta``: the share of steps where the label is executed instead; ``explore_std``: noise on the mean."""
    envs = min(cfg.envs, len(items))
    policy = StudentBatchPolicy(student, norm, envs, cfg.device, explore_std=explore_std, engine=cfg.engine)
    labeler = functools.partial(PrivilegedTeacher, teacher_cfg) if labels else None
    with torch_threads(1):
        return run_episodes(policy, items, env_cfg, envs, cfg.threads, labeler=labeler, phase="student", beta=beta)


# ---------------------------------------------------------------- line 4
def store(buffer: ReplayBuffer, writer: EpisodeWriter, episodes: list[EpisodeData], written: set[int]) -> None:
    for ep in episodes:
        buffer.add(ep)
        if ep.meta.plan_index not in written:  # a re-run iteration after a crash: already in the dataset
            writer.write(ep)
            written.add(ep.meta.plan_index)
    writer.checkpoint()


# ---------------------------------------------------------------- line 5
def update_world_model(model, buffer: ReplayBuffer, norm: Normalizer, opt, cfg: FinetuneConfig, device) -> dict:
    if model is None or cfg.wm_steps == 0 or not len(buffer):
        return {}
    model.train()
    acc: dict[str, float] = {}
    for _ in range(cfg.wm_steps):
        loss, terms = model(Batch.from_windows(buffer.sample(cfg.batch), norm, device))
        opt.zero_grad(set_to_none=True)
        loss.backward()
        model.clip_grad_norms(cfg.grad_clip, only=model.encoder_parameters())
        opt.step()
        for k, v in terms.items():
            acc[f"wm_{k}"] = acc.get(f"wm_{k}", 0.0) + float(v.detach()) / cfg.wm_steps
    return acc


# ---------------------------------------------------------------- line 6
def after_burn_in(v: torch.Tensor | None, burn_in: int) -> torch.Tensor | None:
    """A window tensor's steps after the burn-in, the only ones with a loss: the recurrent state has
    seen ``burn_in`` frames of the window there (the head then runs on a quarter of the steps)."""
    return None if v is None else v[:, burn_in:]


@dataclass
class Part:
    """One dataset's share of a policy minibatch: features, the teacher's labels, the loss mask, and for
    D_student the executed actions and discounted returns the reward term reads."""

    name: str  # bc_teacher | bc_student
    x: torch.Tensor  # (B, T, F)
    labels: torch.Tensor  # (B, T, A) normalised teacher actions
    mask: torch.Tensor  # (B, T)
    share: float
    executed: torch.Tensor | None = None  # (B, T, A) normalised executed actions
    returns: torch.Tensor | None = None  # (B, T)

    def take(self, idx: torch.Tensor) -> Part:
        opt = lambda v: None if v is None else v[idx]
        return Part(self.name, self.x[idx], self.labels[idx], self.mask[idx], self.share, opt(self.executed), opt(self.returns))

    @staticmethod
    def cat(parts: list[Part]) -> Part:
        opt = lambda vs: None if vs[0] is None else torch.cat(vs)
        p = parts[0]
        return Part(
            p.name,
            torch.cat([q.x for q in parts]),
            torch.cat([q.labels for q in parts]),
            torch.cat([q.mask for q in parts]),
            p.share,
            opt([q.executed for q in parts]),
            opt([q.returns for q in parts]),
        )


def student_loss(student: Student, parts: list[Part], cfg: FinetuneConfig, critic=None) -> tuple:
    """Eq. (student_loss): lambda_bc * -log pi(a_teacher | x) on D_teacher and on the relabelled D_student,
    plus, with ``lambda_rl`` > 0, the reward term as advantage-weighted regression (AWR) on D_student:
    lambda_rl * -mean(w_t log pi(a_t | x_t)) over the executed actions, w_t = exp(A_t / temperature)
    (clipped), A_t = G_t - V(x_t) normalised by its std; the critic V fits G_t (its loss is returned apart)."""
    terms, bc = {}, 0.0
    for p in parts:
        # logged: the plain NLL (comparable across --nll-beta) and the mean's squared error (what is executed)
        loss, terms[p.name], terms[f"{p.name}_mse"] = student.bc_terms(p.x, p.labels, p.mask, cfg.nll_beta, cfg.nll_beta_per)
        bc = bc + p.share * loss
    total = cfg.lambda_bc * bc
    critic_loss = None
    if critic is not None:
        p = next((q for q in parts if q.returns is not None), None)  # D_student's part
        if p is not None:
            v = critic(p.x.detach()).squeeze(-1)  # the critic never shapes the features (raw trains them)
            critic_loss = masked_mean((v - p.returns).square(), p.mask)
            adv = (p.returns - v).detach()
            valid = p.mask > 0
            adv = adv / adv[valid].std().clamp_min(1e-6) if valid.sum() > 1 else adv
            w = torch.exp((adv / cfg.awr_temperature).clamp(max=math.log(cfg.awr_max_weight)))
            rl = masked_mean(w * student.step_nll(p.x, p.executed), p.mask)
            terms.update(rl_awr=rl, critic_loss=critic_loss, awr_weight=masked_mean(w, p.mask))
            total = total + cfg.lambda_rl * rl
    terms["policy_loss"] = total
    return total, critic_loss, terms


def teacher_keys(store: FrameStore, cfg: FinetuneConfig, log=print) -> tuple[str, ...]:
    """What D_teacher's windows hold: the model's inputs, and the teacher's labels when the dataset
    stores them (``dwmp collect --label``) and ``cfg.clone`` is ``label``."""
    if TEACHER_ACTION_KEY not in store.arrays:
        return MODEL_KEYS
    if cfg.clone == "executed":
        log(f"D_teacher stores teacher labels ({TEACHER_ACTION_KEY}); cloning the executed actions (--clone executed)")
        return MODEL_KEYS
    log(f"D_teacher stores teacher labels ({TEACHER_ACTION_KEY}): cloning them, not the executed actions (--clone label)")
    return (*MODEL_KEYS, TEACHER_ACTION_KEY)


def draw(teacher: WindowSampler, buffer: ReplayBuffer, norm: Normalizer, n: int, cfg: FinetuneConfig, device) -> list:
    """``n`` windows, ``teacher_share`` of them from D_teacher (all while D_student is empty), as
    (name, Batch, normalised teacher actions, share, returns or None) per dataset. D_teacher's
    teacher actions are its labels where its windows hold them (:func:`teacher_keys`), else the
    executed ones."""
    n_teacher = n if not len(buffer) else round(n * cfg.teacher_share)
    out = []
    if n_teacher:
        w = teacher.sample(n_teacher)
        tb = Batch.from_windows(w, norm, device)
        labels = torch.from_numpy(norm.action(w[TEACHER_ACTION_KEY])).to(device) if TEACHER_ACTION_KEY in w else tb.action
        out.append(("bc_teacher", tb, labels, cfg.teacher_share if len(buffer) else 1.0, None))
    if n - n_teacher > 0:
        w = buffer.sample(n - n_teacher)
        labels = torch.from_numpy(norm.action(w[TEACHER_ACTION_KEY])).to(device)
        returns = torch.from_numpy(w["return"]).to(device)
        out.append(("bc_student", Batch.from_windows(w, norm, device), labels, 1.0 - cfg.teacher_share, returns))
    return out


def drawn_parts(student: Student, teacher, buffer, norm, cfg: FinetuneConfig, device) -> list[Part]:
    """One minibatch's :class:`Part` per dataset, its features encoded now."""
    k = cfg.burn_in
    return [
        Part(
            name,
            after_burn_in(student.features(b, k), k),  # features over the whole window, then its loss steps
            after_burn_in(labels, k),
            after_burn_in(b.mask, k),
            share,
            after_burn_in(b.action, k) if ret is not None else None,
            after_burn_in(ret, k),
        )
        for name, b, labels, share, ret in draw(teacher, buffer, norm, cfg.batch, cfg, device)
    ]


def update_policy(
    student: Student,
    teacher: WindowSampler,
    buffer: ReplayBuffer,
    norm: Normalizer,
    opt,
    params,
    cfg: FinetuneConfig,
    device,
    steps: int | None = None,
    critic=None,
    opt_critic=None,
) -> dict:
    """``steps`` (default ``policy_steps``) Adam steps on L_student (and on the critic's fit when the
    reward term is on). A world model's features only change when its encoders do (line 5), so a pool
    of ``policy_windows`` windows is encoded once and the steps draw minibatches from it; the raw
    representation, trained by this loss, encodes every minibatch anew."""
    steps = cfg.policy_steps if steps is None else steps
    acc: dict[str, float] = {}
    pool = None
    if not student.representation.trained_by_policy_loss:
        drawn: dict[str, list[Part]] = {}
        for _ in range(max(1, cfg.policy_windows // cfg.batch)):
            for p in drawn_parts(student, teacher, buffer, norm, cfg, device):
                drawn.setdefault(p.name, []).append(p)
        pool = [Part.cat(ps) for ps in drawn.values()]
    for _ in range(steps):
        if pool is None:
            parts = drawn_parts(student, teacher, buffer, norm, cfg, device)
        else:
            parts = [p.take(torch.randint(len(p.x), (max(1, round(cfg.batch * p.share)),))) for p in pool]
        loss, critic_loss, terms = student_loss(student, parts, cfg, critic)
        opt.zero_grad(set_to_none=True)
        if critic_loss is not None:
            opt_critic.zero_grad(set_to_none=True)
            loss = loss + critic_loss  # disjoint parameters: the critic's fit does not move the policy
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip)
        opt.step()
        if critic_loss is not None:
            torch.nn.utils.clip_grad_norm_(critic.parameters(), cfg.grad_clip)
            opt_critic.step()
        for k, v in terms.items():
            acc[k] = acc.get(k, 0.0) + float(v.detach()) / steps
    return acc


def warm_start(student, teacher: WindowSampler, norm: Normalizer, opt, params, cfg: FinetuneConfig, device) -> dict:
    """Line 1: ``bc_warmup_steps`` of behaviour cloning on D_teacher alone, a fresh pool of windows every
    ``policy_steps``; the mean of the last chunk's terms, prefixed ``warmup_``."""
    empty = ReplayBuffer(1, cfg.seq_len)
    terms: dict[str, float] = {}
    left = cfg.bc_warmup_steps
    while left > 0:
        n = min(left, cfg.policy_steps)
        terms = update_policy(student, teacher, empty, norm, opt, params, cfg, device, steps=n)
        left -= n
    return {f"warmup_{k}": v for k, v in terms.items()}


# ---------------------------------------------------------------- evaluation
def eval_items(families: tuple[str, ...], cfg: FinetuneConfig, difficulty: float) -> list[PlanItem]:
    """``eval_episodes`` scenes per family and split, the same for every iteration and every run."""
    items = []
    for split in SPLITS:
        plan = CollectPlan(families, split, EVAL_SEED, difficulty)
        items += plan.items(0, cfg.eval_episodes * len(families))
    return items


def evaluate_student(student, norm, families, cfg: FinetuneConfig, difficulty, env_cfg, teacher_cfg: TeacherConfig) -> dict:
    """Success and clean success (no obstacle contact, the paper's metric) per split and family."""
    eps = rollout(student, norm, eval_items(families, cfg, difficulty), env_cfg, cfg, teacher_cfg, labels=False)
    out = {}
    for split in SPLITS:
        rs = [EpisodeResult.of(e.meta) for e in eps if e.meta.split == split]
        out[split] = summarise(rs)
    return out


def mean_success(summary: dict, key: str = "clean_success") -> float:
    vals = [s[key] for split in summary.values() for s in split.values()]
    return float(np.mean(vals)) if vals else 0.0


@torch.no_grad()
def val_depth_mse(model, batch: Batch | None) -> float | None:
    """Fig. 4: per-pixel depth reconstruction MSE of held-out teacher windows (units of the far clip),
    over the valid pixels only, as ``dwmp pretrain`` and ``eval-wm`` report it."""
    if model is None or batch is None:
        return None
    was = model.training
    model.eval()
    out = float(masked_depth_mse(model.reconstruct(batch)["depth"], batch.depth))
    model.train(was)
    return out


# ---------------------------------------------------------------- the run
def finetune_student(
    teacher_dataset: Path | str,
    world_model: Path | str | None,
    out: Path | str,
    cfg: FinetuneConfig,
    scfg: StudentConfig,
    families: tuple[str, ...],
    split: str = "seen",
    difficulty: float = 0.0,
    env_cfg: EnvConfig = EnvConfig(),
    student_dataset: Path | str | None = None,
    resume: bool = False,
    walking_policy: str = "fastsac",
    bar_residual: str | None = None,
    bar_search: BarSearchConfig | None = None,
    on_iteration=None,
    log=print,
) -> dict:
    """Algorithm 1; returns the run summary (also written to OUT/summary.json)."""
    teacher_dataset, out = Path(teacher_dataset), Path(out)
    world_model = Path(world_model) if world_model is not None else None
    student_dataset = Path(student_dataset) if student_dataset is not None else out / "student_dataset"
    device = torch.device(cfg.device)
    if cfg.device == "cuda" and not torch.cuda.is_available():
        raise UsageError("--device cuda: no CUDA device is available here")
    ck_path = out / LAST
    if not resume and ck_path.exists():
        raise ExistsError(f"{out} already holds a student run; pass --resume to continue it, or choose another --out")
    if resume and not ck_path.exists():
        raise MissingError(f"--resume: no student checkpoint at {ck_path}")
    if not resume and student_dataset.exists():
        raise ExistsError(f"{student_dataset} already exists; choose another --student-dataset (or --resume)")
    env_cfg = replace(env_cfg, max_time_s=cfg.max_episode_s)
    # the DAgger labeller (with bar_search: the search's labels, up to 16 simulated futures every 20 steps near a bar)
    teacher_cfg = TeacherConfig(walking_policy=walking_policy, bar_residual=bar_residual, bar_search=bar_search)
    if not env_cfg.render_depth:
        raise UsageError("the student sees depth: the environment must render it")

    # Line 1: pi_theta, the world model, D_teacher, D_student.
    if not teacher_dataset.exists():
        raise MissingError(f"--teacher-dataset {teacher_dataset} does not exist (collect one with `dwmp collect`)")
    tstore = FrameStore.open(teacher_dataset, log=log)
    teacher = WindowSampler(
        tstore,
        seq_len=cfg.seq_len,
        keys=teacher_keys(tstore, cfg, log),
        part="train",
        val_fraction=cfg.val_fraction,
        seed=cfg.seed,
    )
    val_windows = _val_windows(tstore, cfg)
    model, norm, wm_cfg = init_world_model(world_model, scfg, cfg.warmup, tstore, teacher.episodes, cfg.seed)
    data_shape = tuple(tstore.arrays[DEPTH_KEY].shape[1:3])
    depth_shape = model.depth_shape if model is not None else data_shape
    if tuple(depth_shape) != data_shape:
        raise UsageError(f"the world model reads depth {depth_shape}, the teacher dataset holds {data_shape}")
    channels = wm_cfg.channels if wm_cfg is not None else WorldModelConfig().channels
    torch.manual_seed(cfg.seed)
    student = build_student(scfg, model, channels, depth_shape).to(device)
    freeze_transitions(student)
    groups = policy_param_groups(student, cfg)
    params = [p for g in groups for p in g["params"]]
    opt_pi = torch.optim.Adam(groups)
    base_lrs = [g["lr"] for g in groups]
    opt_wm = torch.optim.Adam(model.encoder_parameters(), lr=cfg.wm_lr) if model is not None else None
    critic = mlp(student.representation.feature_dim, 1, scfg.hidden, scfg.layers).to(device) if cfg.lambda_rl > 0 else None
    opt_critic = torch.optim.Adam(critic.parameters(), lr=cfg.lr) if critic is not None else None
    buffer = ReplayBuffer(cfg.buffer_frames, cfg.seq_len, cfg.seed, cfg.gamma)
    plan = CollectPlan(families, split, cfg.seed, difficulty)
    identity = dataset_identity(teacher_dataset, tstore.episodes)
    settings = {
        "finetune": asdict(cfg),
        "student": asdict(scfg),
        "families": list(families),
        "split": split,
        "difficulty": difficulty,
        "env": _env_dict(env_cfg),
        "walking_policy": walking_policy,
        "bar_residual": bar_residual,
        "bar_search": asdict(bar_search) if bar_search is not None else None,
        "world_model": _resolved(world_model),
    }

    start, history, best, code = 0, [], None, []
    if resume:
        ck = _load_resume(ck_path, settings, identity)
        student.load_state_dict(ck["student"])
        opt_pi.load_state_dict(ck["optim_policy"])
        if opt_wm is not None:
            opt_wm.load_state_dict(ck["optim_wm"])
        if critic is not None:
            critic.load_state_dict(ck["critic"])
            opt_critic.load_state_dict(ck["optim_critic"])
        norm = Normalizer.from_dict(ck["normalizer"])
        start, history, best = int(ck["iteration"]), ck["history"], ck["best"]
        code = ck.get("code", [])  # runs before 2026-12-24 did not record it
    val = Batch.from_windows(val_windows, norm, device) if val_windows is not None else None
    writer = EpisodeWriter(
        student_dataset,
        f"local/{student_dataset.name}",
        mode="resume" if resume else "create",
        checkpoint_s=float("inf"),
        depth_shape=tuple(depth_shape),
        log=log,
        teacher_action=True,
    )
    rows = {int(r["plan_index"]): r["episode_index"] for r in episode_table(student_dataset)} if resume else {}
    written = set(rows)
    if resume:  # after the writer rolled a killed dataset back to its last checkpoint
        _refill(buffer, student_dataset, rows, ck["buffer_episodes"], log)
        _set_rng(ck["rng"], teacher, buffer)
        log(f"resuming {out} at iteration {start} ({len(buffer)} episodes back in D_student)")
    out.mkdir(parents=True, exist_ok=True)
    _truncate(out / METRICS, start)
    code = code_starts(code, start, log)  # the code of every (re)start

    def checkpoint(iteration: int, path: Path = ck_path) -> None:
        save_checkpoint(
            path,
            {
                "format": STUDENT_FORMAT,
                "iteration": iteration,
                "settings": settings,
                "student_config": asdict(scfg),
                "world_model_config": wm_cfg.to_dict() if wm_cfg else None,
                "channels": list(channels),
                "depth_shape": list(depth_shape),
                "wire": wire_signature(tuple(depth_shape)),
                "normalizer": norm.to_dict(),
                "teacher_dataset": {"path": str(teacher_dataset), "identity": identity},
                "student_dataset": str(student_dataset),
                "buffer_episodes": [e.meta.plan_index for e in buffer.episodes],
                "student": student.state_dict(),
                "optim_policy": opt_pi.state_dict(),
                "optim_wm": opt_wm.state_dict() if opt_wm is not None else None,
                "critic": critic.state_dict() if critic is not None else None,
                "optim_critic": opt_critic.state_dict() if opt_critic is not None else None,
                "rng": _rng(teacher, buffer),
                "code": code,
                "history": history,
                "best": best,
            },
        )

    summary_eval = best["eval"] if best else None
    interrupted, last = False, start
    with StopRequest(second_interrupts=True) as stop:
        for it in range(start + 1, cfg.iterations + 1):
            t0 = time.perf_counter()
            warm = warm_start(student, teacher, norm, opt_pi, params, cfg, device) if it == 1 else {}  # line 1
            if warm:
                warm["warmup_s"] = time.perf_counter() - t0
            t0, last = time.perf_counter(), it
            beta = cfg.beta * cfg.beta_decay ** (it - 1)
            items = iteration_items(plan, cfg, it)
            episodes = rollout(student, norm, items, env_cfg, cfg, teacher_cfg, beta=beta, explore_std=cfg.explore_std)  # line 3
            t_roll = time.perf_counter() - t0
            store(buffer, writer, episodes, written)  # line 4
            t1 = time.perf_counter()
            wm_terms = update_world_model(model, buffer, norm, opt_wm, cfg, device)  # line 5
            policy_lr = set_policy_lr(opt_pi, base_lrs, cfg, it)
            pi_terms = update_policy(
                student, teacher, buffer, norm, opt_pi, params, cfg, device, None, critic, opt_critic
            )  # line 6
            steps = sum(len(e) for e in episodes)
            row = {
                "iteration": it,
                "env_steps": steps,
                "env_steps_per_s": steps / t_roll,
                "rollout_s": t_roll,
                "update_s": time.perf_counter() - t1,
                "train_success": float(np.mean([e.meta.outcome == "success" for e in episodes])),
                "train_clean_success": float(np.mean([is_clean_success(e.meta.outcome, e.meta.contact_steps) for e in episodes])),
                "buffer_frames": buffer.frames,
                "beta": beta,
                "policy_lr": policy_lr,
                "val_depth_mse": val_depth_mse(model, val),
                **warm,
                **wm_terms,
                **pi_terms,
            }
            if it % cfg.eval_every == 0 or it == cfg.iterations:
                t2 = time.perf_counter()
                res = evaluate_student(student, norm, families, cfg, difficulty, env_cfg, teacher_cfg)
                score, loose = mean_success(res), mean_success(res, "success")
                row.update(eval_clean_success=score, eval_success=loose, eval_s=time.perf_counter() - t2)
                history.append({"iteration": it, "eval": res, "clean_success": score, "success": loose})
                # best: clean success (the paper's metric), ties broken by success with contacts allowed
                if best is None or (score, loose) > (best["clean_success"], best.get("success", 0.0)):
                    best = {"iteration": it, "clean_success": score, "success": loose, "eval": res}
                    checkpoint(it, out / BEST)
                if cfg.keep_evals:
                    checkpoint(it, out / EVALS / f"it{it:04d}.pt")
                summary_eval = res
            with open(out / METRICS, "a") as f:
                f.write(json.dumps(row, sort_keys=True) + "\n")
            checkpoint(it)
            if on_iteration is not None:
                on_iteration(row)
            if stop.requested and it < cfg.iterations:
                interrupted = True
                log(f"interrupted: checkpoint at iteration {it} in {ck_path}; continue with --resume")
                break
    writer.close()
    summary = {
        "out": str(out),
        "representation": scfg.representation,
        "iteration": last,
        "iterations": cfg.iterations,
        "interrupted": interrupted,
        "best": best,
        "last_eval": summary_eval,
        "student_dataset": str(student_dataset),
        "code": code,
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2, sort_keys=True, default=str))
    if interrupted:
        raise KeyboardInterrupt
    return summary


# ---------------------------------------------------------------- plumbing
def _env_dict(env_cfg: EnvConfig) -> dict:
    return json.loads(json.dumps(asdict(env_cfg), default=str))


def _at_defaults(old, default):
    """``old`` with every key it lacks (at any depth) taken from ``default``."""
    if not (isinstance(old, dict) and isinstance(default, dict)):
        return old
    return {**default, **{k: _at_defaults(v, default.get(k)) for k, v in old.items()}}


def _val_windows(store: FrameStore, cfg: FinetuneConfig) -> dict | None:
    """Fixed held-out teacher windows (evenly spaced, deterministic) for Fig. 4's validation loss."""
    try:
        s = WindowSampler(store, seq_len=cfg.seq_len, keys=MODEL_KEYS, part="val", val_fraction=cfg.val_fraction, pad=False)
    except DatasetError:  # no held-out windows of this length
        return None
    ids = np.unique(np.linspace(0, len(s) - 1, min(VAL_WINDOWS, len(s))).round().astype(int))
    return s.windows(ids)


def _rng(teacher: WindowSampler, buffer: ReplayBuffer) -> dict:
    return {"torch": torch.get_rng_state(), "teacher": teacher.rng.bit_generator.state, "buffer": buffer.rng.bit_generator.state}


def _set_rng(st: dict, teacher: WindowSampler, buffer: ReplayBuffer) -> None:
    torch.set_rng_state(st["torch"])
    teacher.rng.bit_generator.state = st["teacher"]
    buffer.rng.bit_generator.state = st["buffer"]


def _resolved(path: Path | str | None) -> str | None:
    """A path setting as an absolute path: `runs/wm` and `/work/runs/wm` are one world model to --resume."""
    return str(Path(path).resolve()) if path else None


def _load_resume(path: Path, settings: dict, identity: str) -> dict:
    from dwmp_models.checkpoint import read_checkpoint

    ck = read_checkpoint(path, STUDENT_FORMAT, "dwmp student checkpoint", "train one with `dwmp finetune-student`")
    # a setting added after the run started is compared at its default (what the run did without it)
    defaults = {"finetune": asdict(FinetuneConfig()), "student": asdict(StudentConfig()), "env": _env_dict(EnvConfig())}
    old = {k: _at_defaults(v, defaults.get(k)) for k, v in ck["settings"].items()}
    old["world_model"] = _resolved(old.get("world_model"))  # runs before 2026-12-23 kept it as typed
    diff = {}
    for k, v in settings.items():
        if k == "finetune":
            diff.update({f: (old[k][f], x) for f, x in v.items() if f not in RESUMABLE and old[k][f] != x})
        elif old.get(k) != v:
            diff[k] = (old.get(k), v)
    if diff:
        raise CheckpointError(f"--resume: settings differ from the checkpoint (checkpoint, now): {diff}")
    if ck["teacher_dataset"]["identity"] != identity:
        raise CheckpointError(f"--resume: the run was trained on another teacher dataset ({ck['teacher_dataset']['path']})")
    return ck


def _refill(buffer: ReplayBuffer, dataset: Path, rows: dict[int, int], plan_indices: list[int], log) -> None:
    """Rebuild D_student from the run's dataset (``rows``: plan index -> episode index): the episodes the
    checkpoint's buffer held, in order."""
    missing = [i for i in plan_indices if i not in rows]
    if missing:
        raise CheckpointError(
            f"--resume: {dataset} lacks {len(missing)} episode(s) of the replay buffer (e.g. plan {missing[0]})"
        )
    for ep in read_dataset_episodes(dataset, [rows[i] for i in plan_indices], log=log):
        buffer.add(ep)


def _truncate(path: Path, iteration: int) -> None:
    """Drop metric rows written after the checkpoint a resumed run starts from (a killed run's tail)."""
    if path.exists():
        keep = [ln for ln in path.read_text().splitlines() if ln and json.loads(ln)["iteration"] <= iteration]
        path.write_text("".join(ln + "\n" for ln in keep))
