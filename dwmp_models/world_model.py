"""The world-model interface shared by DWMP and its baselines, their config, and the factory.

Every model answers the same calls, so training, evaluation, inspection and the student do not
care which one they hold:
    forward(batch) -> (loss, terms)              training loss on windows
    reconstruct(batch) -> {"depth", "prop"}      posterior reconstructions (B, T, ...)
    imagine(batch, context, horizon) -> {...}    open-loop: observe ``context`` steps, then predict
  and, where ``can_imagine`` (dwmp, dreamer), the pieces imagine is made of:
    posterior(batch) -> state (B, T, ...)        the model state after observing each step
    rollout(start, horizon, actions) -> state    prior only from states (B, ...); (B, K, ...) out
    decode(state) -> {"depth", "prop"}           any leading shape
    initial_state(B); encode_step(state, prop, depth, prev_action) -> (features, state)
    feature_dim                                   size of the policy input x_t
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields

from dwmp_data.spec import DEPTH_SHAPE
from dwmp_models.batch import ACTION_DIM, PROP_DIM
from dwmp_models.depth_dreamer import RSSMConfig
from dwmp_models.koopman import KoopmanConfig

MODEL_KINDS = ("dwmp", "dreamer", "vae")


@dataclass(frozen=True)
class WorldModelConfig:
    """All world-model hyperparameters (surfaced as ``dwmp pretrain`` options; stored in checkpoints).

    ``latent_dim`` sizes both the Koopman latent d_k and the stochastic state (the paper's 2/8/16).
    """

    kind: str = "dwmp"
    latent_dim: int = 16
    deter_dim: int = 128
    hidden: int = 128
    channels: tuple[int, ...] = (8, 16, 32, 64)  # conv widths: sized for <= 0.125 ms per control step
    koopman_layers: int = 1  # hidden layers of phi and psi (one keeps the fused step under Dreamer's)
    pred_horizon: int = 8
    w_pred: float = 1.0
    exp_clip: float = 4.0
    beta: float = 1.0
    free_nats: float = 1.0
    kl_balance: float = 0.8
    w_reward: float = 1.0
    alpha_vis: float = 1.0
    koopman_grad_from_vis: bool = False  # let L_rssm shape the Koopman latent through its action input
    depth_shape: tuple[int, int] = DEPTH_SHAPE

    def __post_init__(self):
        if self.kind not in MODEL_KINDS:
            raise ValueError(f"unknown model {self.kind!r}; choose one of {', '.join(MODEL_KINDS)}")
        if self.latent_dim < 1 or self.deter_dim < 1:
            raise ValueError(f"latent and deter sizes must be >= 1 (got {self.latent_dim}, {self.deter_dim})")

    def koopman(self) -> KoopmanConfig:
        return KoopmanConfig(input_dim=PROP_DIM, latent_dim=self.latent_dim, hidden=self.hidden,
                             layers=self.koopman_layers, pred_horizon=self.pred_horizon, w_pred=self.w_pred, exp_clip=self.exp_clip)  # fmt: skip

    def rssm(self) -> RSSMConfig:
        return RSSMConfig(stoch=self.latent_dim, deter=self.deter_dim, hidden=self.hidden, channels=tuple(self.channels),
                          beta=self.beta, free_nats=self.free_nats, kl_balance=self.kl_balance,
                          w_reward=self.w_reward)  # fmt: skip

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "WorldModelConfig":
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"checkpoint model config has unknown fields {unknown} (written by a newer dwmp?)")
        d = dict(d)
        for k in ("channels", "depth_shape"):
            if k in d:
                d[k] = tuple(d[k])
        return cls(**d)


def build_world_model(cfg: WorldModelConfig):
    from dwmp_models.baselines import DreamerRSSM, FrameVAE
    from dwmp_models.dual import DualWorldModel

    return {"dwmp": DualWorldModel, "dreamer": DreamerRSSM, "vae": FrameVAE}[cfg.kind](cfg)


__all__ = ["ACTION_DIM", "MODEL_KINDS", "PROP_DIM", "WorldModelConfig", "build_world_model"]
