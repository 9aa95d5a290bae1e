"""Phase-1 configs: world-model hyperparameters, training and evaluation settings.

Each setting's default, help text and range are written once, here, with :func:`setting`:
``cli/options.py`` turns the fields into ``dwmp pretrain`` / ``dwmp eval-wm`` options and
``__post_init__`` checks the same ranges for library callers. The module imports no torch (the
model configs it derives are imported on use), so the CLI builds its options without paying for it.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields
from typing import TYPE_CHECKING

from dwmp_data.errors import UsageError
from dwmp_data.settings import check_choice, check_settings, setting
from dwmp_data.spec import DEPTH_SHAPE

if TYPE_CHECKING:
    from dwmp_models.depth_dreamer import RSSMConfig
    from dwmp_models.koopman import KoopmanConfig

MODEL_KINDS = ("dwmp", "dreamer", "vae")
EVAL_PARTS = ("val", "train", "all")  # the episode parts of dwmp_data.sampler.WindowSampler
DEVICES = ("cpu", "cuda")


@dataclass(frozen=True)
class WorldModelConfig:
    """All world-model hyperparameters; stored in every checkpoint.

    ``latent_dim`` sizes the stochastic state (the paper's 2/8/16), ``koopman_dim`` the Koopman
    latent d_k. The Koopman and RSSM configs are derived from these fields (:meth:`koopman`,
    :meth:`rssm`) and have no defaults of their own. :meth:`from_dict` reads checkpoints written
    before a field existed as what they were (see ``LEGACY``).
    """

    kind: str = setting("dwmp", "dwmp (Koopman + DepthDreamer) | dreamer (one RSSM on proprio+depth) | vae (per-frame).")
    latent_dim: int = setting(16, "Stochastic state size of the RSSM (the paper uses 2, 8, 16).", min=1)
    koopman_dim: int = setting(
        64, "Koopman latent d_k: phi lifts the 103-d proprioception into it (default chosen by measurement, RESULTS.md).", min=1
    )
    koopman_stable: bool = setting(
        True, "K = S^-1 C S with ||C||_2 <= 1: rho(K) <= 1 by construction (--no-koopman-stable: the paper's free K)."
    )
    koopman_control: bool = setting(
        True, "Koopman with control, z_{t+1} = K z_t + B a_t (--no-koopman-control: the paper's autonomous z_{t+1} = K z_t)."
    )
    koopman_state_inclusive: bool = setting(
        True,
        "Lift to the concatenation (o, phi(o)) with psi the projection onto o (EDMD's dictionary holds the state); off: phi compresses o.",
    )
    koopman_scale_invariant: bool = setting(
        True, "Latent-linearity errors in units of each learned coordinate's variance, so z cannot lower them by shrinking."
    )
    deter_dim: int = setting(128, "GRU recurrent state size.", min=1)
    hidden: int = setting(128, "Width of every MLP.", min=8)
    channels: tuple[int, ...] = setting(
        (8, 16, 32, 64), "Conv encoder widths, comma-separated, one stride-2 layer each (sized for <= 0.125 ms per control step)."
    )
    koopman_layers: int = setting(
        1, "Hidden layers of the Koopman encoder phi and decoder psi (one keeps the fused step under Dreamer's).", min=1
    )
    pred_horizon: int = setting(8, "H of the multi-step Koopman term K^h (0: the paper's one-step loss only).", min=0)
    w_pred: float = setting(1.0, "Weight of the multi-step Koopman term (0: off).", min=0.0)
    exp_clip: float = setting(
        4.0, "The OFTL's exp(x) is clamped at exp(exp_clip) (inputs are z-scores clipped to +-10).", min=0.0
    )
    beta: float = setting(1.0, "KL weight beta (dwmp, vae; the dreamer uses --dreamer-dyn-scale / --dreamer-rep-scale).", min=0.0)
    free_nats: float = setting(1.0, "KL free nats (0: none).", min=0.0)
    kl_balance: float = setting(
        0.8,
        "Share of the KL gradient training the prior (0.5: plain KL; dwmp only, the dreamer derives its own).",
        min=0.0,
        max=1.0,
    )
    w_reward: float = setting(1.0, "Weight of the reward-prediction error in L_rssm (dwmp, dreamer).", min=0.0)
    dreamer_classes: int = setting(
        16,
        "dreamer: classes per categorical latent; its stochastic state is --latent-dim one-hot groups of this many "
        "(DreamerV3: 32 x 32).",
        min=2,
    )
    dreamer_dyn_scale: float = setting(
        0.5, "dreamer: weight of the dynamics KL(sg(q) || p) that trains the prior (DreamerV3's 0.5; replaces --beta).", min=0.0
    )
    dreamer_rep_scale: float = setting(
        0.1,
        "dreamer: weight of the representation KL(q || sg(p)) that regularises the posterior (DreamerV3's 0.1; "
        "replaces --kl-balance).",
        min=0.0,
    )
    alpha_vis: float = setting(1.0, "alpha_vis in L_world = L_koopman + alpha_vis * L_rssm.", min=0.0)
    koopman_grad_from_vis: bool = setting(
        False, "Let L_rssm shape the Koopman latent through its action input (off: the paper's detached latent)."
    )
    depth_shape: tuple[int, int] = setting(
        DEPTH_SHAPE, "Depth image (H, W); data, not a hyperparameter: dwmp pretrain takes it from the dataset."
    )

    def __post_init__(self):
        check_choice(self.kind, MODEL_KINDS, "model")
        check_settings(self)
        if not self.channels or min(self.channels) < 1:
            raise UsageError(f"channels must be one or more widths >= 1, got {self.channels}")
        if len(self.depth_shape) != 2:
            raise UsageError(f"depth_shape must be (H, W), got {self.depth_shape}")

    def koopman(self) -> KoopmanConfig:
        from dwmp_models.batch import ACTION_DIM, PROP_DIM
        from dwmp_models.koopman import KoopmanConfig

        return KoopmanConfig(
            input_dim=PROP_DIM,
            latent_dim=self.koopman_dim,
            hidden=self.hidden,
            layers=self.koopman_layers,
            pred_horizon=self.pred_horizon,
            w_pred=self.w_pred,
            exp_clip=self.exp_clip,
            stable=self.koopman_stable,
            scale_invariant=self.koopman_scale_invariant,
            control_dim=ACTION_DIM if self.koopman_control else 0,
            state_inclusive=self.koopman_state_inclusive,
        )

    def rssm(self) -> RSSMConfig:
        """The RSSM core's config. dwmp and vae: a diagonal Gaussian s of ``latent_dim`` and the KL weighed by
        ``beta`` / ``kl_balance``. dreamer: ``latent_dim`` categoricals of ``dreamer_classes`` classes, and
        beta / kl_balance derived from DreamerV3's two scales (the core's loss is beta * 2 (b dyn + (1 - b) rep),
        so dyn_scale = 2 beta b and rep_scale = 2 beta (1 - b))."""
        from dwmp_models.depth_dreamer import RSSMConfig

        dreamer = self.kind == "dreamer"
        dyn, rep = self.dreamer_dyn_scale, self.dreamer_rep_scale
        return RSSMConfig(
            stoch=self.latent_dim,
            deter=self.deter_dim,
            hidden=self.hidden,
            channels=tuple(self.channels),
            beta=(dyn + rep) / 2 if dreamer else self.beta,
            free_nats=self.free_nats,
            kl_balance=(dyn / (dyn + rep) if dyn + rep > 0 else 0.5) if dreamer else self.kl_balance,
            w_reward=self.w_reward,
            classes=self.dreamer_classes if dreamer else 0,
        )

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> WorldModelConfig:
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise UsageError(f"checkpoint model config has unknown fields {unknown} (written by a newer dwmp?)")
        d = {**{k: f(d) for k, f in LEGACY.items() if k not in d}, **d}
        for k in ("channels", "depth_shape"):
            if k in d:
                d[k] = tuple(d[k])
        return cls(**d)


#: Fields added after checkpoints were written, and the value an older checkpoint meant by their absence.
LEGACY = {
    "koopman_dim": lambda d: d.get("latent_dim", 16),  # d_k was tied to the stochastic size
    "koopman_stable": lambda d: False,
    "koopman_control": lambda d: False,
    "koopman_scale_invariant": lambda d: False,
    "koopman_state_inclusive": lambda d: False,
}


@dataclass(frozen=True)
class PretrainConfig:
    """How :func:`dwmp_models.pretrain.pretrain` trains; stored in the checkpoint (``--resume`` checks it)."""

    steps: int = setting(20000, "Optimiser steps in total (with --resume: continue up to this).", min=1)
    batch: int = setting(32, "Windows per step (per process under torchrun).", min=1)
    seq_len: int = setting(32, "Window length T in steps.", min=2)
    lr: float = setting(3e-4, "Adam learning rate.", min=0.0)
    grad_clip: float = setting(
        100.0, "Clip each module's gradient norm at this before every step (dwmp: Koopman and visual model separately).", min=0.0
    )
    seed: int = setting(0, "Seed for weights and window sampling (same seed, same run).", min=0)
    val_every: int = setting(500, "Validate on held-out episodes every N steps.", min=1)
    ckpt_every: int = setting(500, "Write the checkpoint every N steps (and on Ctrl-C).", min=1)
    log_every: int = setting(25, "Log training scalars every N steps.", min=1)
    val_fraction: float = setting(
        0.1, "Share of the episodes held out for validation (chosen by episode, deterministically).", min=0.0, max=1.0
    )
    families: tuple[str, ...] | None = setting(None, "Train only on these obstacle families, comma-separated (default: all).")
    splits: tuple[str, ...] | None = setting(None, "Train only on these scene splits, e.g. 'seen' (default: all).")
    device: str = setting("cpu", "cpu | cuda.")

    def __post_init__(self):
        check_settings(self)
        check_choice(self.device, DEVICES, "device")


@dataclass(frozen=True)
class EvalConfig:
    """Which windows :func:`dwmp_models.evaluate.evaluate` scores, and how many steps it imagines."""

    context: int = setting(8, "Observed steps before open-loop imagination.", min=1)
    horizon: int = setting(16, "Open-loop steps predicted after the context.", min=1)
    windows: int = setting(64, "Windows per group (evenly spaced, deterministic).", min=1)
    batch: int = setting(32, "Windows per forward pass (memory, not results).", min=1)
    part: str = setting("val", "Episodes: val (the held-out part) | train | all.")
    val_fraction: float = setting(
        PretrainConfig.val_fraction,
        "Share of the episodes held out from training; must be the training run's (eval-wm reads it from the checkpoint).",
        min=0.0,
        max=1.0,
    )
    by_family: bool = setting(False, "Also report each obstacle family separately.")

    def __post_init__(self):
        check_settings(self)
        check_choice(self.part, EVAL_PARTS, "part")

    @property
    def seq_len(self) -> int:
        return self.context + self.horizon


# ---------------------------------------------------------------- Phase 2: the student
REPRESENTATIONS = ("dwmp", "dwmp-nokoopman", "dreamer", "dreamer-prop", "vae", "raw")
#: What runs the student's step in lockstep rollouts (training and evaluation): its exported ONNX
#: graph in onnxruntime (the deployed artifact; ~2.3x faster at 16 envs) or torch itself.
ENGINES = ("onnx", "torch")
#: What beta-NLL's std weight is taken over (Student.step_nll): each joint's own, or a step's mean.
NLL_BETA_PER = ("joint", "step")
#: What the student clones on a D_teacher that stores the teacher's labels (``dwmp collect --label``).
CLONE = ("label", "executed")
#: The world-model kind each representation reads its features from (raw: none, trained end to end).
REPRESENTATION_MODEL = {
    "dwmp": "dwmp",
    "dwmp-nokoopman": "dwmp",
    "dreamer": "dreamer",
    "dreamer-prop": "dreamer",
    "vae": "vae",
    "raw": None,
}
#: The representations that put the normalised proprioception itself beside a world model's visual
#: features (vae's own features already hold it): the ablation without z^prop, and the Dreamer
#: baseline read as a perception model, as vae and raw are.
PROP_BESIDE = frozenset({"dwmp-nokoopman", "dreamer-prop"})


@dataclass(frozen=True)
class StudentConfig:
    """The student network: a representation x_t of non-privileged observations and a Gaussian MLP head."""

    representation: str = setting(
        "dwmp",
        "Policy input: dwmp ([z_prop, z_vis], Eq. policy_input) | dwmp-nokoopman (raw proprioception + z_vis) | "
        "dreamer (the Dreamer baseline's [z, h]) | dreamer-prop (raw proprioception + [z, h]) | vae (raw proprioception + "
        "the frame VAE's latent) | raw (proprioception + a conv depth encoder trained end to end).",
    )
    hidden: int = setting(256, "Width of the policy MLP.", min=8)
    layers: int = setting(2, "Hidden layers of the policy MLP.", min=1)
    min_std: float = setting(0.05, "Floor of the policy's std (normalised action units).", min=1e-4)
    raw_embed: int = setting(64, "raw: size of the depth embedding beside proprioception.", min=1)
    policy_trains_encoders: bool = setting(
        False,
        "World-model rows: L_student's gradient also trains the world model's encoders (at --wm-lr, beside their "
        "own loss on D_student; K, the GRU and the prior stay frozen), as raw's encoder is trained. Off: the "
        "features are detached from the policy loss and shaped by the world model's loss alone.",
    )

    def __post_init__(self):
        check_settings(self)
        check_choice(self.representation, REPRESENTATIONS, "representation")
        if self.policy_trains_encoders and self.model_kind is None:
            raise UsageError(
                f"--policy-trains-encoders is for a world model's encoders; --representation {self.representation} "
                "has none (its own encoder is trained by the policy loss already)"
            )

    @property
    def model_kind(self) -> str | None:
        return REPRESENTATION_MODEL[self.representation]


@dataclass(frozen=True)
class FinetuneConfig:
    """Algorithm 1's loop: rollouts, world-model adaptation and policy updates per iteration."""

    iterations: int = setting(200, "Iterations of Algorithm 1 (with --resume: continue up to this).", min=1)
    episodes_per_iter: int = setting(16, "Student episodes rolled out per iteration (line 3).", min=1)
    envs: int = setting(16, "Environments stepping in lockstep (one batched network call per control step).", min=1)
    threads: int = setting(2, "Threads stepping the environments (mj_step releases the GIL).", min=1)
    warmup: bool = setting(True, "Start from the pretrained world model (--no-warmup: random weights, Fig. 4's ablation).")
    beta: float = setting(
        0.0,
        "DAgger mixture at iteration 1: the probability that a rollout step executes the teacher's label instead of "
        "the student's action (Ross et al. 2011); it decays by --beta-decay per iteration, evaluation never mixes.",
        min=0.0,
        max=1.0,
    )
    beta_decay: float = setting(0.9, "Factor on --beta per iteration (beta_i = beta * beta_decay^(i-1)).", min=0.0, max=1.0)
    wm_steps: int = setting(20, "World-model (encoder) updates on D_student per iteration (line 5).", min=0)
    policy_steps: int = setting(500, "Policy updates per iteration (line 6).", min=1)
    bc_warmup_steps: int = setting(
        3000,
        "Behaviour-cloning updates on D_teacher alone before the first rollout (line 1: pi_theta starts as an "
        "imitation of the teacher rather than at random, so the first DAgger states are near the teacher's).",
        min=0,
    )
    policy_windows: int = setting(
        512, "Windows encoded once per iteration for the policy updates (a world model's features change only in line 5).", min=1
    )
    batch: int = setting(32, "Windows per update.", min=1)
    seq_len: int = setting(32, "Window length T; the first --burn-in steps only warm the recurrent state.", min=2)
    val_fraction: float = setting(
        PretrainConfig.val_fraction,
        "Share of D_teacher's episodes held out of behaviour cloning for Fig. 4's validation loss (by episode, "
        "deterministically; dwmp pretrain's default holds out the same ones).",
        min=0.0,
        max=1.0,
    )
    burn_in: int = setting(
        24,
        "Steps of each window that carry the recurrent state but take no loss: after 24, windowed features are within "
        "~2 % (median) of the streamed ones the deployed policy sees (eval-wm's drift line; RESULTS.md).",
        min=0,
    )
    teacher_share: float = setting(
        0.5, "Share of each policy batch drawn from D_teacher (the rest: relabelled D_student).", min=0.0, max=1.0
    )
    clone: str = setting(
        "label",
        "What the BC term imitates on a D_teacher collected with `dwmp collect --label`: label (the exploration-free "
        "teacher's action at each state) | executed (the action taken there, exploration noise and all). A D_teacher "
        "without labels is cloned on its executed actions either way.",
    )
    lambda_bc: float = setting(
        1.0, "lambda_bc: weight of the teacher-action negative log-likelihood (Eq. student_loss).", min=0.0
    )
    nll_beta: float = setting(
        0.0,
        "beta-NLL for the BC term: weight the negative log-likelihood by std^(2 beta), held constant, so that the "
        "states the policy is unsure of keep their pull on its mean (0: the paper's plain NLL).",
        min=0.0,
        max=1.0,
    )
    nll_beta_per: str = setting(
        "joint",
        "What --nll-beta's std is: joint (each joint's own; beta 1 = least squares on every mean) | step (the "
        "geometric mean over a step's joints: steps weigh alike, joints keep plain NLL's weighting within a step).",
    )
    lambda_rl: float = setting(
        0.0,
        "Weight of Eq. (student_loss)'s reward term: the advantage-weighted log-likelihood of the executed actions on "
        "D_student (AWR, Peng et al. 2019), advantages from a critic on the env's discounted return; needs --explore-std.",
        min=0.0,
    )
    explore_std: float = setting(
        0.0,
        "Std of Gaussian noise (normalised action units) on the student's mean in training rollouts: the "
        "alternatives the reward term weighs (evaluation never adds it).",
        min=0.0,
    )
    gamma: float = setting(0.99, "Discount of the env's reward in the returns the critic fits.", min=0.0, max=1.0)
    awr_temperature: float = setting(
        1.0, "AWR temperature: weights exp(A / temperature), A normalised by its batch std.", min=1e-3
    )
    awr_max_weight: float = setting(20.0, "Clip of the AWR weights.", min=1.0)
    lr: float = setting(3e-4, "Adam learning rate of the policy (and of the raw representation's encoder).", min=0.0)
    wm_lr: float = setting(1e-4, "Adam learning rate of the world model's encoders on D_student.", min=0.0)
    lr_final: float = setting(
        1.0,
        "L_student's learning rates (--lr, and --wm-lr for encoders the policy loss trains) at the last iteration, as "
        "a share of their start: a cosine from 1 at iteration 1 (the warm start at full rate) to this at --iterations "
        "(1: constant, the paper's silence). Evaluated iterations swing from 1.00 to 0.00 in a cell five iterations "
        "apart; a falling rate is the field's cure for a late policy that will not settle (at 0.1, two seeds of "
        "dwmp with --policy-trains-encoders: neither higher nor steadier, RESULTS.md). The schedule is over "
        "--iterations: a --resume with more iterations changes the rates still to come.",
        min=0.0,
        max=1.0,
    )
    grad_clip: float = setting(100.0, "Clip gradient norms at this.", min=0.0)
    buffer_frames: int = setting(
        200_000, "Capacity of the replay buffer D_student in frames (oldest episodes leave first).", min=1
    )
    max_episode_s: float = setting(30.0, "Episode time limit in seconds (training and evaluation).", min=0.1)
    eval_every: int = setting(10, "Evaluate on every family, seen and unseen, every N iterations (and at the end).", min=1)
    eval_episodes: int = setting(
        12,
        "Evaluation episodes per family and split (best.pt is chosen on them). 12: evaluated iterations differ by "
        "0.05-0.1 in clean success, which 4 a cell (the earlier default) cannot rank (RESULTS.md, 'Which checkpoint').",
        min=1,
    )
    keep_evals: bool = setting(
        True,
        "Keep every evaluated iteration's checkpoint as OUT/evals/itNNNN.pt (~8 MB each), so that a longer "
        "evaluation can choose among them afterwards (benchmarks/student_select.py).",
    )
    seed: int = setting(0, "Seed for weights, batches and the scene plan (same seed, same run).", min=0)
    device: str = setting("cpu", "cpu | cuda (the networks; the simulation runs on the CPU).")
    engine: str = setting(
        "onnx",
        "What runs the student during rollouts and evaluations: onnx (its step exported afresh each "
        "iteration, onnxruntime on one CPU thread, whatever --device trains) | torch. The same actions within 1e-5.",
    )

    def __post_init__(self):
        check_settings(self)
        check_choice(self.engine, ENGINES, "engine")
        check_choice(self.nll_beta_per, NLL_BETA_PER, "nll_beta_per")
        check_choice(self.clone, CLONE, "clone")
        check_choice(self.device, DEVICES, "device")
        if self.lambda_rl > 0 and self.explore_std == 0:
            raise UsageError("--lambda-rl weighs executed actions against the policy's mean: give the rollouts --explore-std > 0")
        if self.burn_in >= self.seq_len:
            raise UsageError(f"--burn-in {self.burn_in} must be shorter than --seq-len {self.seq_len}")
