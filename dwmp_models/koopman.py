"""The Auto-Koopman dynamics world model (paper §III-B, Eq. koopman_loss).

An encoder phi lifts (normalised) proprioception into a d_k latent in which time evolves
linearly, phi(o_{t+1}) ~= K phi(o_t); a decoder psi maps latents back. The encoder's first layer
is the observation-function transfer layer (OFTL): every input dimension x_i becomes
[cos x_i, sin x_i, exp x_i]. exp is made numerically safe by clamping its argument at
``exp_clip`` (inputs are z-scores clipped to +-10, so exp never sees more than e^exp_clip; the
gradient is zero beyond the clamp, which only the outliers feel).

Loss (per valid step, mean over slots):
    L_koopman = ||o_t - psi(phi(o_t))||^2 + ||phi(o_{t+1}) - K phi(o_t)||^2            (paper)
              + w_pred * sum_{h=1..H} ( ||phi(o_{t+h}) - K^h phi(o_t)||^2
                                        + ||o_{t+h} - psi(K^h phi(o_t))||^2 ) / H   (multi-step, Lusch et al. 2018)
The multi-step state term is what keeps the latent from shrinking to a trivially predictable
scale: K^h must predict the *observations*, not just the latents.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from dwmp_models.layers import masked_mean, mlp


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
    identity: bool = False  # also feed x_i itself through the OFTL (not in the paper, not a WorldModelConfig field)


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
        self.psi = mlp(cfg.latent_dim, cfg.input_dim, cfg.hidden, cfg.layers)
        # K starts at the identity (a stable, slowly varying latent) and learns its spectrum.
        self.K = nn.Parameter(torch.eye(cfg.latent_dim))

    @property
    def latent_dim(self) -> int:
        return self.cfg.latent_dim

    def encode(self, x: torch.Tensor) -> torch.Tensor:
        """phi: (..., n) -> (..., d_k)."""
        assert x.shape[-1] == self.cfg.input_dim, f"Koopman input {tuple(x.shape)}, expected last dim {self.cfg.input_dim}"
        return self.phi(self.oftl(x))

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        return self.psi(z)

    def advance(self, z: torch.Tensor, steps: int = 1) -> torch.Tensor:
        """K^steps z for z (..., d_k)."""
        for _ in range(steps):
            z = z @ self.K.T
        return z

    def loss(self, x: torch.Tensor, mask: torch.Tensor) -> tuple[torch.Tensor, dict[str, torch.Tensor], torch.Tensor]:
        """Eq. (koopman_loss) plus the multi-step term on windows x (B, T, n); returns the loss, its
        terms and the latents (B, T, d_k) for the visual model's action signal."""
        assert x.dim() == 3 and mask.shape == x.shape[:2], f"x {tuple(x.shape)} mask {tuple(mask.shape)}"
        z = self.encode(x)
        rec = masked_mean((x - self.decode(z)).square(), mask)
        pair = mask[:, 1:] * mask[:, :-1]
        lin = masked_mean((z[:, 1:] - self.advance(z[:, :-1])).square(), pair)
        terms = {"koopman_rec": rec, "koopman_lin": lin}
        loss = rec + lin
        T, H = x.shape[1], min(self.cfg.pred_horizon, x.shape[1] - 1)
        if H > 0 and self.cfg.w_pred > 0:
            zk, lat, pred = z[:, : T - H], 0.0, 0.0
            valid = mask[:, : T - H]
            for h in range(1, H + 1):
                zk = self.advance(zk)
                valid = valid * mask[:, h : T - H + h]
                lat = lat + masked_mean((z[:, h : T - H + h] - zk).square(), valid)
                pred = pred + masked_mean((x[:, h : T - H + h] - self.decode(zk)).square(), valid)
            terms["koopman_pred_latent"], terms["koopman_pred_state"] = lat / H, pred / H
            loss = loss + self.cfg.w_pred * (lat + pred) / H
        return loss, terms, z

    @torch.no_grad()
    def predict_error(self, x: torch.Tensor, mask: torch.Tensor, horizons: tuple[int, ...]) -> dict[int, float]:
        """Mean squared error of psi(K^k phi(o_t)) against o_{t+k} (normalised units) per horizon k."""
        z = self.encode(x)
        out, T = {}, x.shape[1]
        for k in horizons:
            if k >= T:
                continue
            valid = mask[:, : T - k] * mask[:, k:]
            out[k] = float(masked_mean((x[:, k:] - self.decode(self.advance(z[:, : T - k], k))).square(), valid))
        return out

    @torch.no_grad()
    def spectrum(self) -> dict:
        """Eigenvalues of K (sorted by modulus) and its spectral radius: |lambda| > 1 is a growing mode."""
        ev = torch.linalg.eigvals(self.K.detach().double().cpu())
        order = torch.argsort(ev.abs(), descending=True)
        ev = ev[order]
        return {"real": ev.real.tolist(), "imag": ev.imag.tolist(), "spectral_radius": float(ev.abs().max())}
