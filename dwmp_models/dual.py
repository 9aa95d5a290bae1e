"""The dual world model: Koopman dynamics + DepthDreamer, and the fused policy input.

    L_world = L_koopman + alpha_vis * L_rssm                                   (Eq. world_loss)
    h_t = GRU(h_{t-1}, [s_{t-1}, z^prop_{t-1}])   (the Koopman latent is the RSSM's action signal,
                                                   Eq. vis_rec_conditioned)
    x_t = [z^prop_t, z^vis_t]                                                  (Eq. policy_input)
with z^prop_t = phi(o^prop_t) and z^vis_t = [s_t, h_t] (the posterior's stochastic state, its mean
at control time, and the recurrent state: DreamerV3's model state).

By default the visual loss does not reach the Koopman encoder (its latent is defined by its own
linear-prediction objective); ``koopman_grad_from_vis`` lets it. The two modules' gradients are
clipped separately (:meth:`clip_groups`): under one global norm the pixel-summed depth loss's
spikes shrank the Koopman steps. With the latent detached the two losses have disjoint parameters,
so under Adam (invariant to a loss's scale, per parameter) alpha_vis changes nothing: it weighs the
two objectives only where they share parameters, i.e. with ``koopman_grad_from_vis``.

Open-loop imagination observes ``context`` steps, then advances the Koopman latent with K alone
and rolls the RSSM prior with it: no observation of either modality enters after the context.
"""

from __future__ import annotations

import torch

from dwmp_models.batch import Batch
from dwmp_models.config import WorldModelConfig
from dwmp_models.depth_dreamer import DepthDreamer, shift_actions
from dwmp_models.koopman import KoopmanModel
from dwmp_models.world_model import SequenceWorldModel


class DualWorldModel(SequenceWorldModel):
    kind = "dwmp"

    def __init__(self, cfg: WorldModelConfig):
        super().__init__(cfg)
        self.koopman = KoopmanModel(cfg.koopman())
        self.visual = DepthDreamer(cfg.rssm(), action_dim=self.koopman.latent_dim, depth_shape=cfg.depth_shape)

    @property
    def feature_dim(self) -> int:
        return self.koopman.latent_dim + self.visual.rssm.feature_dim

    def _action_signal(self, z: torch.Tensor) -> torch.Tensor:
        return z if self.cfg.koopman_grad_from_vis else z.detach()

    def forward(self, batch: Batch):
        lk, terms, z = self.koopman.loss(batch.prop, batch.mask, batch.action if self.koopman.controlled else None)
        lv, vterms, _ = self.visual.loss(batch.depth, batch.reward, batch.mask, shift_actions(self._action_signal(z)))
        terms.update(vterms)
        loss = lk + self.cfg.alpha_vis * lv
        terms.update(koopman=lk, rssm=lv, loss=loss)
        return loss, terms

    @torch.no_grad()
    def posterior(self, batch: Batch) -> dict:
        """The model state after observing each step: h, s (posterior mean) and z = phi(o^prop), (B, T, ...)."""
        return self._observe(batch)

    def _observe(self, batch: Batch) -> dict:
        """:meth:`posterior` with gradient: the student's features when its loss trains the encoders."""
        z = self.koopman.encode(batch.prop)
        st = self.visual.rssm.observe(self.visual.encoder(batch.depth), shift_actions(z), sample=False)
        return {"h": st["h"], "s": st["s"], "z": z}

    @torch.no_grad()
    def rollout(self, start: dict, horizon: int, actions: torch.Tensor | None = None) -> dict:
        """Prior only, ``horizon`` steps from the states ``start`` (B, ...) with the Koopman latent
        advanced by K: the step after z_t is driven by z_t, then K z_t, ... Koopman with control is
        fed ``actions`` (B, horizon, A) = a_t .. a_{t+K-1} (z_{t+1} = K z_t + B a_t); else they are unused."""
        if self.koopman.controlled:
            assert actions is not None and actions.shape[1] == horizon, "Koopman with control imagines with the logged actions"
        K = self.koopman.operator()
        zk = [start["z"]]  # z^prop_t: the action signal of the first imagined step
        for i in range(horizon):
            zk.append(self.koopman.step(zk[-1], actions[:, i] if self.koopman.controlled else None, K))
        signal = torch.stack(zk[:-1], 1)
        im = self.visual.rssm.imagine(start["h"], start["s"], signal)
        return {"h": im["h"], "s": im["s"], "z": torch.stack(zk[1:], 1)}  # z^prop_{t+1..t+K}

    @torch.no_grad()
    def decode(self, state: dict) -> dict:
        """Depth from [s, h] and proprioception psi(z), for states of any leading shape."""
        return {"depth": self.visual.decoder(DepthDreamer.features(state)), "prop": self.koopman.decode(state["z"])}

    def window_features(self, batch: Batch) -> torch.Tensor:
        post = self._observe(batch)
        return torch.cat([post["z"], post["s"], post["h"]], -1)  # Eq. (policy_input)

    def initial_state(self, batch: int, device=None) -> dict:
        h, s = self.visual.rssm.initial(batch, device)
        return {"h": h, "s": s, "z_prev": torch.zeros(batch, self.koopman.latent_dim, device=device)}

    def depth_embedding(self, depth: torch.Tensor) -> torch.Tensor:
        return self.visual.encoder(depth)

    def step_embedded(self, state: dict, prop: torch.Tensor, embedding: torch.Tensor, prev_action=None):
        """One control step: (B, P) proprio and the depth's embedding -> x_t (B, feature_dim) and the new state."""
        z = self.koopman.encode(prop)
        h, s, _post, _ = self.visual.rssm.obs_step(state["h"], state["s"], state["z_prev"], embedding, sample=False)
        x = torch.cat([z, s, h], -1)  # Eq. (policy_input): [z_prop, z_vis]
        return x, {"h": h, "s": s, "z_prev": z}

    def transition_modules(self) -> list:
        return [*self.koopman.dynamics_parameters(), self.visual.rssm.inp, self.visual.rssm.gru, self.visual.rssm.prior_net]

    def clip_groups(self) -> dict:
        return {"koopman": list(self.koopman.parameters()), "visual": list(self.visual.parameters())}

    def prop_prediction_error(self, prop, mask, horizons, action=None):
        return self.koopman.predict_error(prop, mask, horizons, action if self.koopman.controlled else None)

    def spectrum(self) -> dict:
        return self.koopman.spectrum()
