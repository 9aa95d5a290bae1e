"""DepthDreamer: the RSSM visual world model (paper §III-C, Eq. rssm_loss).

RSSM (Hafner et al.): a deterministic recurrent state h_t (the paper's z^vis_t) and a stochastic
state s_t,
    h_t = GRU(h_{t-1}, [s_{t-1}, a_{t-1}])             recurrent   (Eq. rssm_rec)
    p(s_t | h_t)      = N(mu(h_t), sigma(h_t))         prior       (Eq. rssm_prior)
    q(s_t | h_t, o_t) = N(mu(h_t, e_t), sigma(h_t, e_t)) posterior, e_t = VAE-encoder(depth)
    o_hat_t = dec([s_t, h_t]),  r_hat_{t-1} = rew([s_t, h_t])
In DWMP the "action" a_{t-1} is the previous Koopman latent z^prop_{t-1} (Eq.
vis_rec_conditioned); the Dreamer baseline reuses this same core with real actions.

The core has two kinds of stochastic state (``RSSMConfig.classes``): 0, the paper's diagonal
Gaussian of ``stoch`` dimensions (DepthDreamer); >= 2, DreamerV3's ``stoch`` independent
categoricals of ``classes`` classes each, s_t their concatenated one-hot vectors, drawn with
straight-through gradients, both distributions mixed with 1% uniform (the Dreamer baseline); without
sampling, s is the Gaussian's mean or the categoricals' probabilities (``RSSM``).

Reward: a window's ``reward[t]`` is the dataset's ``next.reward`` of step t, the reward for taking
a_t in o_t. The state (h_t, s_t) has not seen a_t; (h_{t+1}, s_{t+1}) has (and o_{t+1}, what the
transition led to), so ``reward[t]`` is predicted from the features of step t + 1, on the pairs of
valid steps (``mask[:, 1:] * mask[:, :-1]``); a window's last reward has no next step and is not
a target (:func:`next_step_reward_error`).

Loss per valid step: the squared depth error summed over the *valid* pixels of the truth (a unit
Gaussian's -ln p up to constants; pixels the sensor left at 0 are no target, :func:`pixel_sq_error`),
the squared reward error, and beta * KL(q || p). ``depth_mse`` reports that sum per valid pixel.
Free nats: the KL is not pushed below ``free_nats`` (DreamerV3, 1 nat) so the posterior keeps
information. KL balancing (DreamerV3): ``kl_balance`` of the gradient trains the prior toward the
posterior, the rest regularises the posterior; 0.5 gives the plain KL's gradient (the logged value
is twice the clamped KL: both balanced terms carry its full value). In DreamerV3's terms the loss
has dynamics weight 2 beta kl_balance and representation weight 2 beta (1 - kl_balance).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from dwmp_data.spec import DEPTH_SHAPE
from dwmp_models.layers import (
    ConvDecoder,
    ConvEncoder,
    depth_error_sums,
    gaussian_params,
    kl_categorical,
    kl_diag,
    masked_mean,
    mlp,
    onehot_sample,
    unimix_probs,
)


@dataclass(frozen=True)
class RSSMConfig:
    """Built by ``WorldModelConfig.rssm()``, whose fields hold the defaults and their meaning."""

    stoch: int  # Gaussian: size of s; categorical: number of categorical groups
    deter: int
    hidden: int
    channels: tuple[int, ...]
    beta: float
    free_nats: float
    kl_balance: float
    w_reward: float
    min_std: float = 0.1  # floor of the prior / posterior std (DreamerV1's 0.1; not a WorldModelConfig field)
    classes: int = 0  # 0: diagonal Gaussian s; >= 2: ``stoch`` one-hot categoricals of this many classes
    unimix: float = 0.01  # categorical: share of the uniform mixed into both distributions (DreamerV3's 1%)

    def __post_init__(self):
        assert self.classes == 0 or self.classes >= 2, f"classes must be 0 (Gaussian) or >= 2, got {self.classes}"

    @property
    def stoch_dim(self) -> int:
        """Size of the stochastic state vector s (the flattened one-hot groups for categoricals)."""
        return self.stoch * self.classes if self.classes else self.stoch


def shift_actions(a: torch.Tensor) -> torch.Tensor:
    """a_t (B, T, A) -> a_{t-1} with zeros at t = 0 (the window's first step has no history)."""
    return torch.cat([torch.zeros_like(a[:, :1]), a[:, :-1]], 1)


class RSSM(nn.Module):
    """The recurrent state-space core: embeddings and actions in, (h, s) and both distributions out.

    A distribution is a tuple of tensors: ``(mean, std)`` (..., stoch) for the Gaussian, ``(probs,)``
    (..., stoch, classes) for the categoricals, unimixed (:attr:`dist_keys` names them).

    Without sampling (``sample=False``: ``posterior``, ``encode_step``, imagination) s is the Gaussian's
    mean, or the categoricals' probabilities, flattened: the expected one-hot vector, E_q[s]. Training
    feeds one-hot samples, so the mode (one-hot of each group's argmax) would match training's inputs
    exactly, but the probabilities measured better at every point of a 1500-step Dreamer run on
    teacher_explore (latent 16 x 16 classes, batch 16 x 16; held-out, valid pixels, mode -> probabilities):
    reconstruction depth MSE 0.00367 -> 0.00340, open-loop (8 steps) 0.00788 -> 0.00645, proprioception
    0.438 -> 0.427: the decoders are near-linear in s, so decoding E_q[s] approximates E_q[dec(s)], the
    squared-error-optimal prediction, where one mode is a single guess. They also keep the posterior's
    confidence in the policy's input, and window and streamed features cannot part on an argmax tie.
    """

    def __init__(self, embed_dim: int, action_dim: int, cfg: RSSMConfig):
        super().__init__()
        self.cfg, self.action_dim, self.embed_dim = cfg, action_dim, embed_dim
        self.categorical = cfg.classes > 0
        self.dist_keys = ("probs",) if self.categorical else ("mean", "std")
        n_out = cfg.stoch * cfg.classes if self.categorical else 2 * cfg.stoch
        self.inp = nn.Sequential(nn.Linear(cfg.stoch_dim + action_dim, cfg.hidden), nn.LayerNorm(cfg.hidden), nn.SiLU())
        self.gru = nn.GRUCell(cfg.hidden, cfg.deter)
        self.prior_net = mlp(cfg.deter, n_out, cfg.hidden, 1)  # the paper's two-layer MLP
        self.post_net = mlp(cfg.deter + embed_dim, n_out, cfg.hidden, 1)

    @property
    def feature_dim(self) -> int:
        return self.cfg.stoch_dim + self.cfg.deter

    def initial(self, batch: int, device=None) -> tuple[torch.Tensor, torch.Tensor]:
        return torch.zeros(batch, self.cfg.deter, device=device), torch.zeros(batch, self.cfg.stoch_dim, device=device)

    def dist(self, x: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """A prior / posterior head's output as the distribution's tensors."""
        if self.categorical:
            return (unimix_probs(x.unflatten(-1, (self.cfg.stoch, self.cfg.classes)), self.cfg.unimix),)
        return gaussian_params(x, self.cfg.min_std)

    def draw(self, dist: tuple[torch.Tensor, ...], sample: bool) -> torch.Tensor:
        """s from a distribution: a sample (reparameterised / straight-through one-hot) or its mean (for
        the categoricals, the probabilities: see the class's notes)."""
        if self.categorical:
            (probs,) = dist
            return (onehot_sample(probs) if sample else probs).flatten(-2)
        mean, std = dist
        return mean + std * torch.randn_like(std) if sample else mean

    def kl(self, q: tuple[torch.Tensor, ...], p: tuple[torch.Tensor, ...]) -> torch.Tensor:
        """KL(q || p) summed over the stochastic state, (...)."""
        return kl_categorical(*q, *p) if self.categorical else kl_diag(*q, *p)

    def img_step(self, h, s, a):
        """One prior step: (h_{t-1}, s_{t-1}, a_{t-1}) -> h_t and p(s_t | h_t)."""
        assert a.shape[-1] == self.action_dim, f"action {tuple(a.shape)}, expected {self.action_dim}"
        h = self.gru(self.inp(torch.cat([s, a], -1)), h)
        return h, self.dist(self.prior_net(h))

    def obs_step(self, h, s, a, e, sample: bool = True):
        """Prior step then the posterior from the embedding e_t; returns h_t, s_t, post, prior."""
        h, prior = self.img_step(h, s, a)
        post = self.dist(self.post_net(torch.cat([h, e], -1)))
        return h, self.draw(post, sample), post, prior

    def observe(self, embed: torch.Tensor, prev_action: torch.Tensor, sample: bool = True, state=None) -> dict:
        """Posterior roll over a window: embed (B, T, E), prev_action (B, T, A) = a_{t-1}. Returns h, s
        and ``post_<k>`` / ``prior_<k>`` for each of :attr:`dist_keys`, all (B, T, ...)."""
        B, T = embed.shape[:2]
        assert embed.shape[-1] == self.embed_dim and prev_action.shape[:2] == (B, T), (
            f"embed {tuple(embed.shape)} prev_action {tuple(prev_action.shape)}"
        )
        h, s = state if state is not None else self.initial(B, embed.device)
        keys = ("h", "s", *(f"post_{k}" for k in self.dist_keys), *(f"prior_{k}" for k in self.dist_keys))
        out = {k: [] for k in keys}
        for t in range(T):
            h, s, post, prior = self.obs_step(h, s, prev_action[:, t], embed[:, t], sample)
            for k, v in zip(keys, (h, s, *post, *prior)):
                out[k].append(v)
        return {k: torch.stack(v, 1) for k, v in out.items()}

    def imagine(self, h, s, actions: torch.Tensor, sample: bool = False) -> dict:
        """Prior-only roll from (h, s) with actions (B, K, A) = a_{t-1} for each imagined step."""
        hs, ss = [], []
        for k in range(actions.shape[1]):
            h, prior = self.img_step(h, s, actions[:, k])
            s = self.draw(prior, sample)
            hs.append(h)
            ss.append(s)
        return {"h": torch.stack(hs, 1), "s": torch.stack(ss, 1)}

    def kl_loss(self, post: dict, mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(balanced, free-nats KL loss, raw mean KL) over valid steps."""
        q = tuple(post[f"post_{k}"] for k in self.dist_keys)
        p = tuple(post[f"prior_{k}"] for k in self.dist_keys)
        raw = self.kl(q, p)
        free = self.cfg.free_nats
        to_prior = self.kl(tuple(x.detach() for x in q), p).clamp_min(free)  # DreamerV3's dynamics loss
        to_post = self.kl(q, tuple(x.detach() for x in p)).clamp_min(free)  # ... and representation loss
        b = self.cfg.kl_balance
        # Both terms have the KL's value: the loss reads 2 max(KL, free) for every b, and its gradient is
        # 2b of the KL's toward the prior and 2(1-b) toward the posterior (exactly the KL's at b = 0.5).
        loss = masked_mean(2 * (b * to_prior + (1 - b) * to_post), mask)
        return loss, masked_mean(raw, mask)


def pixel_sq_error(pred: torch.Tensor, truth: torch.Tensor) -> torch.Tensor:
    """Squared depth error summed over the valid pixels of ``truth`` (:func:`valid_depth`): (B, T, H, W) -> (B, T).
    Pixels the sensor left at 0 are no target, whatever the prediction there."""
    return depth_error_sums(pred, truth, (-2, -1))[0]


def depth_reconstruction(pred: torch.Tensor, truth: torch.Tensor, mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(the loss: :func:`pixel_sq_error` averaged over valid steps, ``depth_mse``: the same squared errors
    per valid pixel of the valid steps). On frames with every pixel valid, mse = loss / (H W)."""
    sq, n_valid = depth_error_sums(pred, truth, (-2, -1))
    mse = (sq * mask).sum() / (n_valid * mask).sum().clamp_min(1.0)
    return masked_mean(sq, mask), mse


def next_step_reward_error(head: nn.Module, feat: torch.Tensor, reward: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean squared error of ``reward[t]`` (the reward for a_t, B, T) predicted by ``head`` from the
    features of step t + 1 (B, T, F), over the pairs of valid steps (t, t + 1)."""
    assert feat.shape[:2] == reward.shape == mask.shape, f"feat {tuple(feat.shape)} reward {tuple(reward.shape)}"
    err = (head(feat[:, 1:]).squeeze(-1) - reward[:, :-1]).square()
    return masked_mean(err, mask[:, 1:] * mask[:, :-1])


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
        """Eq. (rssm_loss) on windows; returns the loss, its terms and the posterior states.

        ``depth`` (B, T, H, W) in [0, 1] (0: invalid pixel, no target), ``reward`` (B, T) with
        ``reward[t]`` the reward for a_t (predicted from step t + 1's features), ``mask`` (B, T) the
        valid steps, ``prev_action`` (B, T, A) = a_{t-1}."""
        assert depth.dim() == 4 and reward.shape == depth.shape[:2] == mask.shape, (
            f"depth {tuple(depth.shape)} reward {tuple(reward.shape)} mask {tuple(mask.shape)}"
        )
        st = self.rssm.observe(self.encoder(depth), prev_action, sample)
        feat = self.features(st)
        rec_loss, mse = depth_reconstruction(self.decoder(feat), depth, mask)
        rew = next_step_reward_error(self.reward_head, feat, reward, mask)
        kl_loss, kl = self.rssm.kl_loss(st, mask)
        loss = rec_loss + self.cfg.w_reward * rew + self.cfg.beta * kl_loss
        terms = {"depth_rec": rec_loss, "depth_mse": mse, "reward": rew, "kl": kl}
        return loss, terms, st
