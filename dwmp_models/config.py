"""Phase-1 configs: world-model hyperparameters, training and evaluation settings.

Each setting's default, help text and range are written once, here, with :func:`setting`:
``cli/options.py`` turns the fields into ``dwmp pretrain`` / ``dwmp eval-wm`` options and
``__post_init__`` checks the same ranges for library callers. The module imports no torch (the
model configs it derives are imported on use), so the CLI builds its options without paying for it.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields
from typing import TYPE_CHECKING, Any

from dwmp_data.errors import UsageError
from dwmp_data.spec import DEPTH_SHAPE

if TYPE_CHECKING:
    from dwmp_models.depth_dreamer import RSSMConfig
    from dwmp_models.koopman import KoopmanConfig

MODEL_KINDS = ("dwmp", "dreamer", "vae")
EVAL_PARTS = ("val", "train", "all")  # the episode parts of dwmp_data.sampler.WindowSampler
DEVICES = ("cpu", "cuda")


def setting(default: Any, help: str, *, min: float | None = None, max: float | None = None) -> Any:
    """A config field with its ``--help`` text and optional inclusive range (read by cli/options.py)."""
    return field(default=default, metadata={"help": help, "min": min, "max": max})


def check_settings(cfg) -> None:
    """Raise UsageError naming the first field of ``cfg`` outside its :func:`setting` range."""
    for f in fields(cfg):
        lo, hi, v = f.metadata.get("min"), f.metadata.get("max"), getattr(cfg, f.name)
        if (lo is not None and v < lo) or (hi is not None and v > hi):
            rng = f"in [{lo}, {hi}]" if lo is not None and hi is not None else f">= {lo}" if lo is not None else f"<= {hi}"
            raise UsageError(f"{f.name} must be {rng}, got {v}")


def check_choice(value: str, choices: tuple[str, ...], what: str) -> None:
    if value not in choices:
        raise UsageError(f"unknown {what} {value!r}; choose one of {', '.join(choices)}")


@dataclass(frozen=True)
class WorldModelConfig:
    """All world-model hyperparameters; stored in every checkpoint.

    ``latent_dim`` sizes both the Koopman latent d_k and the stochastic state (the paper's 2/8/16).
    The Koopman and RSSM configs are derived from it (:meth:`koopman`, :meth:`rssm`) and have no
    defaults of their own.
    """

    kind: str = setting("dwmp", "dwmp (Koopman + DepthDreamer) | dreamer (one RSSM on proprio+depth) | vae (per-frame).")
    latent_dim: int = setting(16, "Koopman latent d_k and stochastic state size (the paper uses 2, 8, 16).", min=1)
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
    beta: float = setting(1.0, "KL weight beta.", min=0.0)
    free_nats: float = setting(1.0, "KL free nats (0: none).", min=0.0)
    kl_balance: float = setting(0.8, "Share of the KL gradient training the prior (0.5: plain KL).", min=0.0, max=1.0)
    w_reward: float = setting(1.0, "Weight of the reward-prediction error in L_rssm (dwmp, dreamer).", min=0.0)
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
        from dwmp_models.batch import PROP_DIM
        from dwmp_models.koopman import KoopmanConfig

        return KoopmanConfig(
            input_dim=PROP_DIM,
            latent_dim=self.latent_dim,
            hidden=self.hidden,
            layers=self.koopman_layers,
            pred_horizon=self.pred_horizon,
            w_pred=self.w_pred,
            exp_clip=self.exp_clip,
        )

    def rssm(self) -> RSSMConfig:
        from dwmp_models.depth_dreamer import RSSMConfig

        return RSSMConfig(
            stoch=self.latent_dim,
            deter=self.deter_dim,
            hidden=self.hidden,
            channels=tuple(self.channels),
            beta=self.beta,
            free_nats=self.free_nats,
            kl_balance=self.kl_balance,
            w_reward=self.w_reward,
        )

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> WorldModelConfig:
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise UsageError(f"checkpoint model config has unknown fields {unknown} (written by a newer dwmp?)")
        d = dict(d)
        for k in ("channels", "depth_shape"):
            if k in d:
                d[k] = tuple(d[k])
        return cls(**d)


@dataclass(frozen=True)
class PretrainConfig:
    """How :func:`dwmp_models.pretrain.pretrain` trains; stored in the checkpoint (``--resume`` checks it)."""

    steps: int = setting(20000, "Optimiser steps in total (with --resume: continue up to this).", min=1)
    batch: int = setting(32, "Windows per step (per process under torchrun).", min=1)
    seq_len: int = setting(32, "Window length T in steps.", min=2)
    lr: float = setting(3e-4, "Adam learning rate.", min=0.0)
    grad_clip: float = setting(100.0, "Clip the gradient norm at this before every step.", min=0.0)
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
