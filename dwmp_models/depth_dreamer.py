"""DepthDreamer: the RSSM visual world model (paper §III-C, Eq. rssm_loss).

RSSM (Hafner et al.): a deterministic recurrent state h_t (the paper's z^vis_t) and a stochastic
state s_t,
    h_t = GRU(h_{t-1}, [s_{t-1}, a_{t-1}])             recurrent   (Eq. rssm_rec)
    p(s_t | h_t)      = N(mu(h_t), sigma(h_t))         prior       (Eq. rssm_prior)
    q(s_t | h_t, o_t) = N(mu(h_t, e_t), sigma(h_t, e_t)) posterior, e_t = VAE-encoder(depth)
    o_hat_t = dec([s_t, h_t]),  r_hat_t = rew([s_t, h_t])
In DWMP the "action" a_{t-1} is the previous Koopman latent z^prop_{t-1} (Eq.
vis_rec_conditioned); the Dreamer baseline reuses this same core with real actions.

Loss per valid step: sum over pixels of the squared depth error (a unit Gaussian's -ln p up to
constants), squared reward error, and beta * KL(q || p). Free nats: the KL is not pushed below
``free_nats`` (DreamerV3, 1 nat) so the posterior keeps information. KL balancing (DreamerV3):
``kl_balance`` of the gradient trains the prior toward the posterior, the rest regularises the
posterior; 0.5 gives the plain KL's gradient (the logged value is twice the clamped KL: both
balanced terms carry its full value).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from dwmp_data.spec import DEPTH_SHAPE
from dwmp_models.layers import ConvDecoder, ConvEncoder, gaussian_params, kl_diag, masked_mean, mlp


@dataclass(frozen=True)
class RSSMConfig:
    """Built by ``WorldModelConfig.rssm()``, whose fields hold the defaults and their meaning."""

    stoch: int
    deter: int
    hidden: int
    channels: tuple[int, ...]
    beta: float
    free_nats: float
    kl_balance: float
    w_reward: float
    min_std: float = 0.1  # floor of the prior / posterior std (DreamerV1's 0.1; not a WorldModelConfig field)


def shift_actions(a: torch.Tensor) -> torch.Tensor:
    """a_t (B, T, A) -> a_{t-1} with zeros at t = 0 (the window's first step has no history)."""
    return torch.cat([torch.zeros_like(a[:, :1]), a[:, :-1]], 1)


class RSSM(nn.Module):
    """The recurrent state-space core: embeddings and actions in, (h, s) and both distributions out."""

    def __init__(self, embed_dim: int, action_dim: int, cfg: RSSMConfig):
        super().__init__()
        self.cfg, self.action_dim, self.embed_dim = cfg, action_dim, embed_dim
        self.inp = nn.Sequential(nn.Linear(cfg.stoch + action_dim, cfg.hidden), nn.LayerNorm(cfg.hidden), nn.SiLU())
        self.gru = nn.GRUCell(cfg.hidden, cfg.deter)
        self.prior_net = mlp(cfg.deter, 2 * cfg.stoch, cfg.hidden, 1)  # the paper's two-layer MLP
        self.post_net = mlp(cfg.deter + embed_dim, 2 * cfg.stoch, cfg.hidden, 1)

    @property
    def feature_dim(self) -> int:
        return self.cfg.stoch + self.cfg.deter

    def initial(self, batch: int, device=None) -> tuple[torch.Tensor, torch.Tensor]:
        return torch.zeros(batch, self.cfg.deter, device=device), torch.zeros(batch, self.cfg.stoch, device=device)

    def img_step(self, h, s, a):
        """One prior step: (h_{t-1}, s_{t-1}, a_{t-1}) -> h_t and p(s_t | h_t)."""
        assert a.shape[-1] == self.action_dim, f"action {tuple(a.shape)}, expected {self.action_dim}"
        h = self.gru(self.inp(torch.cat([s, a], -1)), h)
        return h, gaussian_params(self.prior_net(h), self.cfg.min_std)

    def obs_step(self, h, s, a, e, sample: bool = True):
        """Prior step then the posterior from the embedding e_t; returns h_t, s_t, post, prior."""
        h, prior = self.img_step(h, s, a)
        post = gaussian_params(self.post_net(torch.cat([h, e], -1)), self.cfg.min_std)
        s = post[0] + post[1] * torch.randn_like(post[1]) if sample else post[0]
        return h, s, post, prior

    def observe(self, embed: torch.Tensor, prev_action: torch.Tensor, sample: bool = True, state=None) -> dict:
        """Posterior roll over a window: embed (B, T, E), prev_action (B, T, A) = a_{t-1}."""
        B, T = embed.shape[:2]
        assert embed.shape[-1] == self.embed_dim and prev_action.shape[:2] == (B, T), (
            f"embed {tuple(embed.shape)} prev_action {tuple(prev_action.shape)}"
        )
        h, s = state if state is not None else self.initial(B, embed.device)
        out = {k: [] for k in ("h", "s", "post_mean", "post_std", "prior_mean", "prior_std")}
        for t in range(T):
            h, s, post, prior = self.obs_step(h, s, prev_action[:, t], embed[:, t], sample)
            for k, v in zip(out, (h, s, *post, *prior)):
                out[k].append(v)
        return {k: torch.stack(v, 1) for k, v in out.items()}

    def imagine(self, h, s, actions: torch.Tensor, sample: bool = False) -> dict:
        """Prior-only roll from (h, s) with actions (B, K, A) = a_{t-1} for each imagined step."""
        hs, ss = [], []
        for k in range(actions.shape[1]):
            h, (mean, std) = self.img_step(h, s, actions[:, k])
            s = mean + std * torch.randn_like(std) if sample else mean
            hs.append(h)
            ss.append(s)
        return {"h": torch.stack(hs, 1), "s": torch.stack(ss, 1)}

    def kl_loss(self, post: dict, mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(balanced, free-nats KL loss, raw mean KL) over valid steps."""
        qm, qs, pm, ps = post["post_mean"], post["post_std"], post["prior_mean"], post["prior_std"]
        raw = kl_diag(qm, qs, pm, ps)
        free = self.cfg.free_nats
        to_prior = kl_diag(qm.detach(), qs.detach(), pm, ps).clamp_min(free)
        to_post = kl_diag(qm, qs, pm.detach(), ps.detach()).clamp_min(free)
        b = self.cfg.kl_balance
        # Both terms have the KL's value: the loss reads 2 max(KL, free) for every b, and its gradient is
        # 2b of the KL's toward the prior and 2(1-b) toward the posterior (exactly the KL's at b = 0.5).
        loss = masked_mean(2 * (b * to_prior + (1 - b) * to_post), mask)
        return loss, masked_mean(raw, mask)


def pixel_sq_error(pred: torch.Tensor, truth: torch.Tensor) -> torch.Tensor:
    """Squared depth error summed over pixels: (B, T, H, W) -> (B, T)."""
    assert pred.shape == truth.shape, f"{tuple(pred.shape)} vs {tuple(truth.shape)}"
    return (pred - truth).square().sum((-2, -1))


class DepthDreamer(nn.Module):
    """Conv VAE encoder + RSSM + transposed-conv decoder + reward head, on depth alone."""

    def __init__(self, cfg: RSSMConfig, action_dim: int, depth_shape: tuple[int, int] = DEPTH_SHAPE):
        super().__init__()
        self.cfg = cfg
        self.encoder = ConvEncoder(cfg.channels, depth_shape)
        self.rssm = RSSM(self.encoder.out_dim, action_dim, cfg)
        self.decoder = ConvDecoder(self.rssm.feature_dim, self.encoder)
        self.reward_head = mlp(self.rssm.feature_dim, 1, cfg.hidden, 1)

    @staticmethod
    def features(st: dict) -> torch.Tensor:
        return torch.cat([st["s"], st["h"]], -1)

    def loss(self, depth, reward, mask, prev_action, sample: bool = True):
        """Eq. (rssm_loss) on windows; returns the loss, its terms and the posterior states."""
        assert depth.dim() == 4 and reward.shape == depth.shape[:2] == mask.shape, (
            f"depth {tuple(depth.shape)} reward {tuple(reward.shape)} mask {tuple(mask.shape)}"
        )
        st = self.rssm.observe(self.encoder(depth), prev_action, sample)
        feat = self.features(st)
        rec = self.decoder(feat)
        sq = pixel_sq_error(rec, depth)
        rew = (self.reward_head(feat).squeeze(-1) - reward).square()
        kl_loss, kl = self.rssm.kl_loss(st, mask)
        rec_loss = masked_mean(sq, mask)
        loss = rec_loss + self.cfg.w_reward * masked_mean(rew, mask) + self.cfg.beta * kl_loss
        n_pix = depth.shape[-1] * depth.shape[-2]
        terms = {"depth_rec": rec_loss, "depth_mse": rec_loss / n_pix, "reward": masked_mean(rew, mask), "kl": kl}
        return loss, terms, st
