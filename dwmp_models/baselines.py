"""The paper's baselines behind the world-model interface (Fig. 5, Table I).

- ``DreamerRSSM``: the paper's Dreamer-v3 row, one RSSM latent for both modalities: the posterior
  sees a depth conv embedding and a proprioception embedding, the GRU is driven by the real
  actions a_{t-1}, and decoders reconstruct depth, proprioception and reward. Open-loop
  imagination is fed the logged actions (they are inputs, not observations), as DreamerV3's
  open-loop videos are.
- ``FrameVAE``: a per-frame conv VAE on depth with no temporal model (it cannot imagine); its
  policy input is [normalised proprioception, posterior mean].
Both share the RSSM core, the conv encoder/decoder and the loss conventions of DepthDreamer
(the squared depth error summed over the valid pixels of the truth).

What of DreamerV3's world model (Hafner et al. 2023, "Mastering Diverse Domains through World
Models") ``DreamerRSSM`` follows:
- discrete latents: ``latent_dim`` one-hot categoricals of ``dreamer_classes`` classes (V3: 32 x 32),
  sampled with straight-through gradients in training, 1% uniform mixed into the prior's and the
  posterior's probabilities; at control time, in ``posterior`` and in imagination s is the
  probabilities (E[s], measured better than the one-hot mode: see ``RSSM``), V3 samples there;
- symlog: the proprioception input is symlog-squashed before its encoder, and the proprioception
  and reward heads regress symlog targets with squared error (``decode`` returns symexp of them);
- the KL as V3 writes it: free bits of 1 nat (``free_nats``) on each of the dynamics loss
  KL(sg(q) || p), weight ``dreamer_dyn_scale`` = 0.5, and the representation loss KL(q || sg(p)),
  weight ``dreamer_rep_scale`` = 0.1, beside reconstruction losses of weight 1 (pixel sums);
- the reward for a_t is predicted from the state after it (V3's r_t comes with o_t).
What it does not: the reward is regressed (symlog MSE), not V3's two-hot discrete regression;
there is no continue head; the GRU is a plain GRUCell, not V3's block-diagonal GRU with LayerNorm,
the conv encoder has no LayerNorm, and the initial state is zeros, not learned; the actor-critic's
parts (percentile return normalisation, the critic's EMA regulariser, imagination training) are
not here, since dwmp trains no actor-critic: the baseline's features feed the same distilled
student as DWMP's. Sizes (``deter_dim``, ``hidden``) and the optimiser are dwmp's, shared by all.
"""

from __future__ import annotations

import torch

from dwmp_models.batch import ACTION_DIM, PROP_DIM, Batch
from dwmp_models.config import WorldModelConfig
from dwmp_models.depth_dreamer import RSSM, DepthDreamer, depth_reconstruction, next_step_reward_error, shift_actions
from dwmp_models.layers import ConvDecoder, ConvEncoder, gaussian_params, kl_diag, masked_mean, mlp, symexp, symlog
from dwmp_models.world_model import SequenceWorldModel, WorldModel


class DreamerRSSM(SequenceWorldModel):
    """DreamerV3-style RSSM on [proprioception, depth] with the real actions (see the module's notes).

    Reward convention: ``batch.reward[t]`` is the reward for a_t, predicted from the features of
    step t + 1 (which have seen a_t and o_{t+1}), on pairs of valid steps."""

    kind = "dreamer"

    def __init__(self, cfg: WorldModelConfig):
        super().__init__(cfg)
        self.rc = rc = cfg.rssm()
        assert rc.classes >= 2, "the Dreamer baseline has categorical latents"
        self.depth_enc = ConvEncoder(rc.channels, cfg.depth_shape)
        self.prop_enc = mlp(PROP_DIM, rc.hidden, rc.hidden, 1)
        self.rssm = RSSM(self.depth_enc.out_dim + rc.hidden, ACTION_DIM, rc)
        self.depth_dec = ConvDecoder(self.rssm.feature_dim, self.depth_enc)
        self.prop_dec = mlp(self.rssm.feature_dim, PROP_DIM, rc.hidden, 2)
        self.reward_head = mlp(self.rssm.feature_dim, 1, rc.hidden, 1)

    @property
    def feature_dim(self) -> int:
        return self.rssm.feature_dim  # latent_dim * dreamer_classes + deter_dim

    def _embed(self, prop, depth):
        return self._with_prop(self.depth_enc(depth), prop)

    def _with_prop(self, embedding, prop):
        assert prop.shape[-1] == PROP_DIM, f"proprioception {tuple(prop.shape)}, expected last dim {PROP_DIM}"
        return torch.cat([embedding, self.prop_enc(symlog(prop))], -1)

    def forward(self, batch: Batch):
        st = self.rssm.observe(self._embed(batch.prop, batch.depth), shift_actions(batch.action))
        feat = DepthDreamer.features(st)
        m = batch.mask
        depth_rec, depth_mse = depth_reconstruction(self.depth_dec(feat), batch.depth, m)
        prop_rec = masked_mean((self.prop_dec(feat) - symlog(batch.prop)).square().sum(-1), m)
        rew = next_step_reward_error(self.reward_head, feat, symlog(batch.reward), m)
        kl_loss, kl = self.rssm.kl_loss(st, m)
        # beta * kl_loss = dyn_scale * max(dyn, 1 nat) + rep_scale * max(rep, 1 nat) (WorldModelConfig.rssm)
        loss = depth_rec + prop_rec + self.rc.w_reward * rew + self.rc.beta * kl_loss
        return loss, {
            "depth_rec": depth_rec,
            "depth_mse": depth_mse,
            "prop_rec": prop_rec,
            "reward": rew,
            "kl": kl,
            "loss": loss,
        }

    @torch.no_grad()
    def posterior(self, batch: Batch) -> dict:
        """The model state after observing each step: h, s (the posterior's probabilities, flattened), (B, T, ...)."""
        return self._observe(batch)

    def _observe(self, batch: Batch) -> dict:
        """:meth:`posterior` with gradient: the student's features when its loss trains the encoders."""
        st = self.rssm.observe(self._embed(batch.prop, batch.depth), shift_actions(batch.action), sample=False)
        return {"h": st["h"], "s": st["s"]}

    @torch.no_grad()
    def rollout(self, start: dict, horizon: int, actions: torch.Tensor | None = None) -> dict:
        """Prior only from ``start`` (B, ...), fed the logged actions (B, horizon, A) = a_t .. a_{t+K-1}."""
        assert actions is not None and actions.shape[1:] == (horizon, ACTION_DIM), (
            "the Dreamer baseline imagines with the logged actions"
        )
        im = self.rssm.imagine(start["h"], start["s"], actions)
        return {"h": im["h"], "s": im["s"]}

    @torch.no_grad()
    def decode(self, state: dict) -> dict:
        feat = DepthDreamer.features(state)
        return {"depth": self.depth_dec(feat), "prop": symexp(self.prop_dec(feat))}

    def window_features(self, batch: Batch) -> torch.Tensor:
        return DepthDreamer.features(self._observe(batch))

    def initial_state(self, batch: int, device=None) -> dict:
        h, s = self.rssm.initial(batch, device)
        return {"h": h, "s": s}

    def depth_embedding(self, depth):
        return self.depth_enc(depth)

    def step_embedded(self, state: dict, prop, embedding, prev_action=None):
        assert prev_action is not None and prev_action.shape[-1] == ACTION_DIM, "the Dreamer baseline needs a_{t-1}"
        h, s, _, _ = self.rssm.obs_step(state["h"], state["s"], prev_action, self._with_prop(embedding, prop), sample=False)
        return torch.cat([s, h], -1), {"h": h, "s": s}

    def transition_modules(self) -> list:
        return [self.rssm.inp, self.rssm.gru, self.rssm.prior_net]


class FrameVAE(WorldModel):
    kind = "vae"

    def __init__(self, cfg: WorldModelConfig):
        super().__init__(cfg)
        self.rc = rc = cfg.rssm()
        self.encoder = ConvEncoder(rc.channels, cfg.depth_shape)
        self.head = mlp(self.encoder.out_dim, 2 * rc.stoch, rc.hidden, 1)
        self.decoder = ConvDecoder(rc.stoch, self.encoder)

    @property
    def feature_dim(self) -> int:
        return PROP_DIM + self.rc.stoch

    def _posterior(self, depth):
        return gaussian_params(self.head(self.encoder(depth)), self.rc.min_std)

    def depth_embedding(self, depth):
        return self.encoder(depth)

    def forward(self, batch: Batch):
        mean, std = self._posterior(batch.depth)
        s = mean + std * torch.randn_like(std)
        rec, mse = depth_reconstruction(self.decoder(s), batch.depth, batch.mask)
        raw = kl_diag(mean, std, torch.zeros_like(mean), torch.ones_like(std))
        kl = masked_mean(raw, batch.mask)
        loss = rec + self.rc.beta * masked_mean(raw.clamp_min(self.rc.free_nats), batch.mask)
        return loss, {"depth_rec": rec, "depth_mse": mse, "kl": kl, "loss": loss}

    @torch.no_grad()
    def reconstruct(self, batch: Batch) -> dict:
        return {"depth": self.decoder(self._posterior(batch.depth)[0]), "prop": None}

    @torch.no_grad()
    def window_features(self, batch: Batch) -> torch.Tensor:
        return torch.cat([batch.prop, self._posterior(batch.depth)[0]], -1)

    def initial_state(self, batch: int, device=None) -> dict:
        return {}

    def step_embedded(self, state: dict, prop, embedding, prev_action=None):
        assert prop.shape[-1] == PROP_DIM, f"proprioception {tuple(prop.shape)}, expected last dim {PROP_DIM}"
        return torch.cat([prop, gaussian_params(self.head(embedding), self.rc.min_std)[0]], -1), state

    def transition_modules(self) -> list:
        return []  # no temporal model
