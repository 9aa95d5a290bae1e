"""The Auto-Koopman dynamics world model (paper §III-B, Eq. koopman_loss).

An encoder phi lifts (normalised) proprioception into a d_k latent in which time evolves
linearly, phi(o_{t+1}) ~= K phi(o_t); a decoder psi maps latents back. The encoder's first layer
is the observation-function transfer layer (OFTL): every input dimension x_i becomes
[cos x_i, sin x_i, exp x_i]. exp is made numerically safe by clamping its argument at
``exp_clip`` (inputs are z-scores clipped to +-10, so exp never sees more than e^exp_clip; the
gradient is zero beyond the clamp, which only the outliers feel).

Loss (per valid step, mean over slots):
    L_koopman = ||o_t - psi(phi(o_t))||^2 + ||phi(o_{t+1}) - K phi(o_t)||^2 / s            (paper)
              + w_pred * sum_{h=1..H} ( ||phi(o_{t+h}) - K^h phi(o_t)||^2 / s
                                        + ||o_{t+h} - psi(K^h phi(o_t))||^2 ) / H   (multi-step, Lusch et al. 2018)
              + SCALE_PIN * mean_d log(s_d)^2
The multi-step state term is what makes K^h predict the *observations*, not just the latents.

Four departures from the paper's plain form, each a switch (issue 11 measured why):
- ``stable``: K = S^-1 C S with C = W / max(1, ||W||_2) and S learned: K is similar to a
  contraction, so rho(K) = rho(C) <= 1 by construction and imagined latents cannot grow without
  bound. Nothing is lost for dynamics that do not grow: every matrix with rho < 1 is similar to a
  contraction (S = P^1/2 of a Lyapunov P), and the data's best linear fit is far from normal
  (DMD's A on teacher data has ||A||_2 ~ 27 at rho ~ 1.0003), so a clamp on K itself would not do.
- ``state_inclusive``: the lifted latent is [o, phi(o)] and psi the projection back onto o, as in
  EDMD, whose dictionary holds the state (Williams et al. 2015): K then contains DMD as a special
  case, and phi only has to add what a linear model of o misses. Off: phi compresses o into d_k
  and a learned psi decodes it (the paper's figure).
- ``scale_invariant``: each learned coordinate's latent errors are divided by s_d, its variance over
  the batch (differentiable, centred: an offset cannot inflate it), so shrinking z no longer lowers
  them (psi starts with Linear -> LayerNorm and is nearly blind to z's scale); the small log(s_d)^2
  pin keeps each s_d near 1 instead of letting it drift.
- ``control_dim`` > 0: Koopman with control, z_{t+1} = K z_t + B a_t (Proctor et al. 2016; Korda &
  Mezic 2018): the state holds the previous action, which an autonomous K would have to predict
  from privileged information it never sees. 0 keeps the paper's autonomous K.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from dwmp_models.layers import masked_mean, mlp

#: Weight of mean log(s_d)^2, s_d = a learned coordinate's variance: enough to hold the latent's scale
#: near 1, too small to matter next to the prediction terms (scale_invariant only).
SCALE_PIN = 1e-2
#: Variances are floored here before dividing (a coordinate that stopped moving must not blow up).
VAR_FLOOR = 1e-6


@dataclass(frozen=True)
class KoopmanConfig:
    """Built by ``WorldModelConfig.koopman()``, whose fields hold the defaults and their meaning."""

    input_dim: int
    latent_dim: int
    hidden: int
    layers: int
    pred_horizon: int  # H of the multi-step term; 0 = the paper's one-step loss only
    w_pred: float
    exp_clip: float
    stable: bool = False
    scale_invariant: bool = False
    control_dim: int = 0  # 0: autonomous K (the paper); A: z_{t+1} = K z_t + B a_t with a_t of size A
    state_inclusive: bool = False  # z = [o, phi(o)] and psi = the projection onto o (EDMD's dictionary holds the state)
    identity: bool = False  # also feed x_i itself through the OFTL (not in the paper, not a WorldModelConfig field)


def latent_variance(z: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Each dim's variance over the valid steps of windows (B, T, d) -> (d,): the latent's scale.
    Centred, so a constant offset (trivially predicted by an eigenvalue-1 mode) cannot inflate it."""
    w = mask.unsqueeze(-1)
    n = w.sum().clamp_min(1.0)
    mu = (z * w).sum((0, 1)) / n
    return ((z - mu).square() * w).sum((0, 1)) / n


class ObservationFunctionLayer(nn.Module):
    """OFTL: x (..., n) -> [cos x, sin x, exp(min(x, clip))] (..., 3n) (or 4n with identity)."""

    def __init__(self, exp_clip: float, identity: bool = False):
        super().__init__()
        self.exp_clip, self.identity = exp_clip, identity

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        parts = [torch.cos(x), torch.sin(x), torch.exp(x.clamp(max=self.exp_clip))]
        if self.identity:
            parts.insert(0, x)
        return torch.cat(parts, -1)


class KoopmanModel(nn.Module):
    def __init__(self, cfg: KoopmanConfig):
        super().__init__()
        self.cfg = cfg
        n_funcs = 4 if cfg.identity else 3
        self.oftl = ObservationFunctionLayer(cfg.exp_clip, cfg.identity)
        self.phi = mlp(n_funcs * cfg.input_dim, cfg.latent_dim, cfg.hidden, cfg.layers)
        d = self.latent_dim
        self.psi = None if cfg.state_inclusive else mlp(d, cfg.input_dim, cfg.hidden, cfg.layers)
        # K starts at the identity (a stable, slowly varying latent) and learns its spectrum. With
        # ``stable`` this is the raw weight W of K = S^-1 (W / max(1, ||W||_2)) S (see operator()).
        self.K = nn.Parameter(torch.eye(d))
        self.S = nn.Parameter(torch.eye(d)) if cfg.stable else None
        # B starts at zero: the control model begins as the autonomous one.
        self.B = nn.Parameter(torch.zeros(d, cfg.control_dim)) if cfg.control_dim else None

    @property
    def latent_dim(self) -> int:
        """d_k, plus the input's size when the state is part of the lifted latent."""
        return self.cfg.latent_dim + (self.cfg.input_dim if self.cfg.state_inclusive else 0)

    @property
    def controlled(self) -> bool:
        return self.B is not None

    def dynamics_parameters(self) -> list[nn.Parameter]:
        """What defines the linear dynamics (K's weights, S, B): the student keeps these frozen."""
        return [p for p in (self.K, self.S, self.B) if p is not None]

    def operator(self) -> torch.Tensor:
        """The K that advances latents (differentiable): the raw weight, or with ``stable``
        S^-1 C S with C = W / max(1, ||W||_2): similar to a contraction, so rho(K) = rho(C) <= 1."""
        if not self.cfg.stable:
            return self.K
        C = self.K / torch.linalg.matrix_norm(self.K, ord=2).clamp_min(1.0)
        return torch.linalg.solve(self.S, C @ self.S)

    def encode(self, x: torch.Tensor) -> torch.Tensor:
        """phi: (..., n) -> (..., d_k)."""
        assert x.shape[-1] == self.cfg.input_dim, f"Koopman input {tuple(x.shape)}, expected last dim {self.cfg.input_dim}"
        z = self.phi(self.oftl(x))
        return torch.cat([x, z], -1) if self.cfg.state_inclusive else z

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        return z[..., : self.cfg.input_dim] if self.psi is None else self.psi(z)

    def step(self, z: torch.Tensor, action: torch.Tensor | None = None, K: torch.Tensor | None = None) -> torch.Tensor:
        """z_{t+1} = K z_t (+ B a_t) for z (..., d_k) and a_t (..., A); ``K`` from :meth:`operator` if given."""
        K = self.operator() if K is None else K
        nxt = z @ K.T
        if self.controlled:
            assert action is not None and action.shape[:-1] == z.shape[:-1] and action.shape[-1] == self.cfg.control_dim, (
                f"Koopman with control needs a_t {tuple(z.shape[:-1])} x {self.cfg.control_dim}, "
                f"got {None if action is None else tuple(action.shape)}"
            )
            nxt = nxt + action @ self.B.T
        return nxt

    def advance(self, z: torch.Tensor, steps: int = 1, actions: torch.Tensor | None = None) -> torch.Tensor:
        """``steps`` steps from z (..., d_k); ``actions`` (..., steps, A) = a_t .. a_{t+steps-1} with control."""
        K = self.operator()
        for i in range(steps):
            z = self.step(z, None if actions is None else actions[..., i, :], K)
        return z

    def loss(
        self, x: torch.Tensor, mask: torch.Tensor, action: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor], torch.Tensor]:
        """Eq. (koopman_loss) plus the multi-step term on windows x (B, T, n) (``action`` (B, T, A) = a_t,
        with control); returns the loss, its terms and the latents (B, T, d_k) for the visual model."""
        assert x.dim() == 3 and mask.shape == x.shape[:2], f"x {tuple(x.shape)} mask {tuple(mask.shape)}"
        assert action is None or action.shape[:2] == x.shape[:2], f"action {tuple(action.shape)} vs x {tuple(x.shape)}"
        K = self.operator()
        z = self.encode(x)
        n_in = self.cfg.input_dim if self.cfg.state_inclusive else 0
        var = latent_variance(z[..., n_in:], mask)  # of the learned coordinates phi(o)
        # Each learned coordinate's errors in units of its own variance; the state's own coordinates
        # (state_inclusive) are z-scores already and have no scale to lose.
        scale = torch.cat([var.new_ones(n_in), var.clamp_min(VAR_FLOOR)]) if self.cfg.scale_invariant else var.new_ones(())

        def act(lo: int, hi: int):
            return None if not self.controlled else action[:, lo:hi]

        rec = masked_mean((x - self.decode(z)).square(), mask)
        pair = mask[:, 1:] * mask[:, :-1]
        T = x.shape[1]
        lin = masked_mean((z[:, 1:] - self.step(z[:, :-1], act(0, T - 1), K)).square() / scale, pair)
        terms = {"koopman_rec": rec, "koopman_lin": lin, "koopman_z_std": var.detach().mean().sqrt()}
        loss = rec + lin
        if self.cfg.scale_invariant:
            loss = loss + SCALE_PIN * torch.log(var.clamp_min(VAR_FLOOR)).square().mean()
        H = min(self.cfg.pred_horizon, T - 1)
        if H > 0 and self.cfg.w_pred > 0:
            zk, lat, pred = z[:, : T - H], 0.0, 0.0
            valid = mask[:, : T - H]
            for h in range(1, H + 1):
                zk = self.step(zk, act(h - 1, T - H + h - 1), K)
                valid = valid * mask[:, h : T - H + h]
                lat = lat + masked_mean((z[:, h : T - H + h] - zk).square() / scale, valid)
                pred = pred + masked_mean((x[:, h : T - H + h] - self.decode(zk)).square(), valid)
            terms["koopman_pred_latent"], terms["koopman_pred_state"] = lat / H, pred / H
            loss = loss + self.cfg.w_pred * (lat + pred) / H
        return loss, terms, z

    @torch.no_grad()
    def predict_error(
        self, x: torch.Tensor, mask: torch.Tensor, horizons: tuple[int, ...], action: torch.Tensor | None = None
    ) -> dict[int, float]:
        """Mean squared error of psi(K^k phi(o_t)) (with control: fed the logged a_t .. a_{t+k-1})
        against o_{t+k} (normalised units) per horizon k, over every anchor t of the windows."""
        z = self.encode(x)
        out, T = {}, x.shape[1]
        K = self.operator()
        zk = z
        for k in range(1, max(horizons, default=0) + 1):
            if k >= T:
                break
            zk = self.step(zk[:, : T - k], None if not self.controlled else action[:, k - 1 : T - 1], K)
            if k in horizons:
                valid = mask[:, : T - k] * mask[:, k:]
                out[k] = float(masked_mean((x[:, k:] - self.decode(zk)).square(), valid))
        return out

    @torch.no_grad()
    def spectrum(self) -> dict:
        """Eigenvalues of the operator K (sorted by modulus) and its spectral radius: |lambda| > 1 is a growing mode."""
        ev = torch.linalg.eigvals(self.operator().detach().double().cpu())
        order = torch.argsort(ev.abs(), descending=True)
        ev = ev[order]
        return {"real": ev.real.tolist(), "imag": ev.imag.tolist(), "spectral_radius": float(ev.abs().max())}
