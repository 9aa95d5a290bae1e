"""The world-model interface: what training, evaluation, inspection, export and the student use.

Every model (DWMP and its baselines) derives from :class:`WorldModel`; those with a temporal
prior (dwmp, dreamer) derive from :class:`SequenceWorldModel` and can imagine open-loop. Nothing
outside a model's own module probes it with ``hasattr``: what differs between models is a method
here, with a default where a model may have nothing to say.

Shapes: ``prop`` is normalised proprioception (..., PROP_DIM), ``depth`` depth in [0, 1] of the
far clip (..., H, W), ``action`` normalised joint targets (..., ACTION_DIM); windows are (B, T, ...)
(:class:`dwmp_models.batch.Batch`), control steps (B, ...).

The student (the paper's Phase 2, Fig. 1) keeps adapting the encoders on its own data while the
transition layers stay as pretrained: :meth:`WorldModel.transition_parameters` names the latter,
:meth:`WorldModel.encoder_parameters` is everything else, and the two partition the parameters.
"""

from __future__ import annotations

import abc

import torch
from torch import nn

from dwmp_models.batch import Batch
from dwmp_models.config import WorldModelConfig
from dwmp_models.depth_dreamer import shift_actions

State = dict[str, torch.Tensor]


class WorldModel(nn.Module, abc.ABC):
    """A world model of proprioception and depth, trainable on windows and steppable online."""

    kind: str  # the WorldModelConfig.kind that builds it

    def __init__(self, cfg: WorldModelConfig):
        super().__init__()
        assert cfg.kind == self.kind, f"{type(self).__name__} built from a {cfg.kind!r} config"
        self.cfg = cfg

    @property
    def depth_shape(self) -> tuple[int, int]:
        return tuple(self.cfg.depth_shape)

    @property
    def can_imagine(self) -> bool:
        return isinstance(self, SequenceWorldModel)

    # ------------------------------------------------------------ training and offline use
    @abc.abstractmethod
    def forward(self, batch: Batch) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """Training loss on windows and its named terms (scalars)."""

    @abc.abstractmethod
    def reconstruct(self, batch: Batch) -> dict[str, torch.Tensor | None]:
        """Posterior reconstructions ``{"depth": (B, T, H, W), "prop": (B, T, P) or None}``."""

    # ------------------------------------------------------------ online: the policy input
    @property
    @abc.abstractmethod
    def feature_dim(self) -> int:
        """Size of the policy input x_t that :meth:`encode_step` returns."""

    @abc.abstractmethod
    def initial_state(self, batch: int, device=None) -> State:
        """The carried state before the first step of an episode (tensors (batch, ...))."""

    @abc.abstractmethod
    def window_features(self, batch: Batch) -> torch.Tensor:
        """x_t at every step of windows (B, T, feature_dim), each window started from :meth:`initial_state`:
        the same features :meth:`encode_step` streams (what the student is trained on offline)."""

    def window_features_after(self, batch: Batch, burn_in: int) -> torch.Tensor:
        """:meth:`window_features` with the first ``burn_in`` steps streamed without gradient (the
        burn-in of R2D2, Kapturowski et al. 2019): a loss on the later steps trains the encoders
        through those steps alone, at a fraction of a whole window's backward pass."""
        B, T = batch.shape
        assert 0 < burn_in < T, f"burn-in {burn_in} of a {T}-step window"
        prev = shift_actions(batch.action)
        state, xs = self.initial_state(B, batch.prop.device), []
        for grad, (a, b) in ((False, (0, burn_in)), (True, (burn_in, T))):
            with torch.set_grad_enabled(grad and torch.is_grad_enabled()):
                emb = self.depth_embedding(batch.depth[:, a:b])
                for t in range(a, b):
                    x, state = self.step_embedded(state, batch.prop[:, t], emb[:, t - a], prev[:, t])
                    xs.append(x)
        return torch.stack(xs, 1)

    def encode_step(
        self, state: State, prop: torch.Tensor, depth: torch.Tensor, prev_action: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, State]:
        """One control step: (B, P) proprio, (B, H, W) depth, (B, A) a_{t-1} -> x_t (B, feature_dim), new state."""
        return self.step_embedded(state, prop, self.depth_embedding(depth), prev_action)

    @abc.abstractmethod
    def depth_embedding(self, depth: torch.Tensor) -> torch.Tensor:
        """(B, H, W) depth -> (B, E): the part of a step that reads the image alone. The camera
        delivers a frame every few control steps, so lockstep rollouts compute it once per frame."""

    @abc.abstractmethod
    def step_embedded(
        self, state: State, prop: torch.Tensor, embedding: torch.Tensor, prev_action: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, State]:
        """:meth:`encode_step` from :meth:`depth_embedding`'s output instead of the image."""

    # ------------------------------------------------------------ what the student freezes
    @abc.abstractmethod
    def transition_modules(self) -> list[nn.Module | nn.Parameter]:
        """The transition layers (K, the GRU and the prior): frozen while the student adapts the encoders."""

    def transition_parameters(self) -> list[nn.Parameter]:
        out: list[nn.Parameter] = []
        for m in self.transition_modules():
            out.extend([m] if isinstance(m, nn.Parameter) else m.parameters())
        return out

    def encoder_parameters(self) -> list[nn.Parameter]:
        frozen = {id(p) for p in self.transition_parameters()}
        return [p for p in self.parameters() if id(p) not in frozen]

    # ------------------------------------------------------------ optimisation
    def clip_groups(self) -> dict[str, list[nn.Parameter]]:
        """Parameters whose gradient norms are clipped separately. A model of several modules with
        separate losses names each: under one global norm the pixel-summed depth loss's spikes
        would shrink every other module's steps too."""
        return {"model": list(self.parameters())}

    def clip_grad_norms(self, max_norm: float, only: list[nn.Parameter] | None = None) -> dict[str, float]:
        """Clip each of :meth:`clip_groups` (restricted to ``only``) at ``max_norm``; the norms before clipping."""
        keep = None if only is None else {id(p) for p in only}
        out = {}
        for name, params in self.clip_groups().items():
            params = [p for p in params if p.grad is not None and (keep is None or id(p) in keep)]
            if params:
                out[name] = float(torch.nn.utils.clip_grad_norm_(params, max_norm))
        return out

    # ------------------------------------------------------------ model-specific diagnostics
    def prop_prediction_error(
        self, prop: torch.Tensor, mask: torch.Tensor, horizons: tuple[int, ...], action: torch.Tensor | None = None
    ) -> dict[int, float]:
        """MSE of the model's own k-step proprioception predictor per horizon k ({} if it has none);
        ``action`` (B, T, A) = the logged a_t, for predictors driven by actions."""
        return {}

    def spectrum(self) -> dict | None:
        """Eigenvalues of a linear latent dynamics (None if the model has none)."""
        return None


class SequenceWorldModel(WorldModel):
    """A world model with a temporal prior: it can roll forward without observations (imagine)."""

    @abc.abstractmethod
    def posterior(self, batch: Batch) -> State:
        """The model state after observing each step of the windows, (B, T, ...)."""

    @abc.abstractmethod
    def rollout(self, start: State, horizon: int, actions: torch.Tensor | None = None) -> State:
        """Prior only, ``horizon`` steps from states (B, ...); ``actions`` (B, horizon, A) = a_t .. a_{t+K-1}
        for models driven by actions. Returns states (B, horizon, ...)."""

    @abc.abstractmethod
    def decode(self, state: State) -> dict[str, torch.Tensor]:
        """Depth and proprioception from states of any leading shape."""

    @torch.no_grad()
    def reconstruct(self, batch: Batch) -> dict[str, torch.Tensor]:
        return self.decode(self.posterior(batch))

    @torch.no_grad()
    def imagine(self, batch: Batch, context: int, horizon: int) -> dict[str, torch.Tensor]:
        """Observe steps [0, context), then ``horizon`` prior steps (B, horizon, ...): no observation
        enters after the context; action-driven models are fed the logged a_{c-1} .. a_{c+K-2}."""
        T = batch.shape[1]
        assert 1 <= context <= T, f"context {context} vs window of {T}"
        post = self.posterior(batch.slice(0, context))
        acts = batch.action[:, context - 1 : context - 1 + horizon]
        start = {k: v[:, -1] for k, v in post.items()}
        return self.decode(self.rollout(start, horizon, acts if acts.shape[1] == horizon else None))
