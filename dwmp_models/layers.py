"""Small building blocks shared by every world model: MLPs, the depth conv encoder/decoder,
diagonal Gaussians and their KL, one-hot categoricals (DreamerV3's latents) and theirs, symlog,
and the mask of valid depth pixels. One home each, so the models read like their equations."""

from __future__ import annotations

import math

import torch
from torch import nn
from torch.nn import functional as F

from dwmp_data.errors import UsageError
from dwmp_data.spec import DEPTH_SHAPE


def mlp(inp: int, out: int, hidden: int, layers: int = 2) -> nn.Sequential:
    """``layers`` hidden layers of Linear-LayerNorm-SiLU, then a linear head."""
    mods: list[nn.Module] = []
    d = inp
    for _ in range(layers):
        mods += [nn.Linear(d, hidden), nn.LayerNorm(hidden), nn.SiLU()]
        d = hidden
    mods.append(nn.Linear(d, out))
    return nn.Sequential(*mods)


class ConvEncoder(nn.Module):
    """Depth (N, H, W) in [0, 1] -> embedding (N, E): stride-2 4x4 convs, halving to 4x4."""

    def __init__(self, channels: tuple[int, ...], depth_shape: tuple[int, int] = DEPTH_SHAPE):
        super().__init__()
        h, w = depth_shape
        n = len(channels)
        if h % (2**n) or w % (2**n):
            raise UsageError(f"depth {depth_shape} must be divisible by 2^{n} for {n} conv layers")
        mods, c_in = [], 1
        for c in channels:
            mods += [nn.Conv2d(c_in, c, 4, stride=2, padding=1), nn.SiLU()]
            c_in = c
        self.net = nn.Sequential(*mods, nn.Flatten())
        self.depth_shape = tuple(depth_shape)
        self.out_grid = (channels[-1], h // 2**n, w // 2**n)
        self.out_dim = math.prod(self.out_grid)

    def forward(self, depth: torch.Tensor) -> torch.Tensor:
        """Windows (B, T, H, W) encode each run of repeated frames once: the 10 Hz camera's frame is held
        for 5 control steps, so ~80 % of a window's frames repeat the one before (the same embedding,
        its gradient summed over the steps that read it, as encoding every copy would give)."""
        assert depth.shape[-2:] == self.depth_shape, f"depth {tuple(depth.shape)} vs {self.depth_shape}"
        lead = depth.shape[:-2]
        if depth.dim() < 4:
            return self.net(depth.reshape(-1, 1, *self.depth_shape)).reshape(*lead, self.out_dim)
        frames = depth.reshape(-1, depth.shape[-3], *self.depth_shape)  # (B, T, H, W)
        new = torch.ones(frames.shape[:2], dtype=torch.bool, device=depth.device)
        new[:, 1:] = (frames[:, 1:] != frames[:, :-1]).flatten(2).any(-1)
        new = new.flatten()
        x = self.net(frames.flatten(0, 1)[new].unsqueeze(1))
        return x[new.cumsum(0) - 1].reshape(*lead, self.out_dim)


class ConvDecoder(nn.Module):
    """Feature (N, F) -> depth (N, H, W) in [0, 1]: the encoder mirrored with transposed convs.

    Its convs run channels-last: on the CPU the transposed convs' forward and backward take less time
    so, and they are most of a training step's (benchmarks/train_step_speed.py)."""

    def __init__(self, feat_dim: int, encoder: ConvEncoder):
        super().__init__()
        c, gh, gw = encoder.out_grid
        chans = [m.out_channels for m in encoder.net if isinstance(m, nn.Conv2d)]
        self.grid = (c, gh, gw)
        self.fc = nn.Linear(feat_dim, c * gh * gw)
        mods: list[nn.Module] = []
        for c_in, c_out in zip(chans[::-1], [*chans[::-1][1:], 1]):
            mods.append(nn.ConvTranspose2d(c_in, c_out, 4, stride=2, padding=1))
            if c_out != 1:
                mods.append(nn.SiLU())
        self.net = nn.Sequential(*mods).to(memory_format=torch.channels_last)
        self.depth_shape = encoder.depth_shape

    def forward(self, feat: torch.Tensor) -> torch.Tensor:
        lead = feat.shape[:-1]
        x = F.silu(self.fc(feat.reshape(-1, feat.shape[-1]))).reshape(-1, *self.grid)
        x = self.net(x.contiguous(memory_format=torch.channels_last))
        return torch.sigmoid(x).reshape(*lead, *self.depth_shape)


def gaussian_params(x: torch.Tensor, min_std: float = 0.1) -> tuple[torch.Tensor, torch.Tensor]:
    """Split a head's output into mean and a positive std (softplus, floored as in Dreamer)."""
    mean, raw = x.chunk(2, dim=-1)
    return mean, F.softplus(raw) + min_std


def kl_diag(mean_q, std_q, mean_p, std_p) -> torch.Tensor:
    """KL(q || p) of diagonal Gaussians, summed over the last dim."""
    var_q, var_p = std_q.square(), std_p.square()
    kl = torch.log(std_p / std_q) + (var_q + (mean_q - mean_p).square()) / (2 * var_p) - 0.5
    return kl.sum(-1)


def masked_mean(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean of ``x`` (B, T, ...) over valid (B, T) steps; trailing dims are averaged first."""
    assert x.shape[:2] == mask.shape, f"{tuple(x.shape)} vs mask {tuple(mask.shape)}"
    while x.dim() > 2:
        x = x.mean(-1)
    return (x * mask).sum() / mask.sum().clamp_min(1.0)


def valid_depth(truth: torch.Tensor) -> torch.Tensor:
    """1.0 where a depth pixel holds a measurement, 0.0 where the sensor gave none (stored as 0:
    dropout holes). Depth in [0, 1] of the far clip is 0 only there, so ``> 0`` is the test. Use it on
    the *truth*: the encoders still see the zeros as input, the losses and metrics skip them."""
    return (truth > 0).to(truth.dtype)


def depth_error_sums(pred: torch.Tensor, truth: torch.Tensor, dim, weight: torch.Tensor | None = None):
    """(squared error summed over the valid pixels of ``truth``, their number), both summed over
    ``dim``: the one depth error that training losses and metrics share. ``weight`` (broadcastable
    to ``truth``, e.g. the step mask) further restricts the pixels."""
    assert pred.shape == truth.shape, f"{tuple(pred.shape)} vs {tuple(truth.shape)}"
    valid = valid_depth(truth)
    if weight is not None:
        valid = valid * weight
    return ((pred - truth).square() * valid).sum(dim), valid.sum(dim)


def symlog(x: torch.Tensor) -> torch.Tensor:
    """sign(x) ln(1 + |x|) (DreamerV3): identity near 0, logarithmic for large magnitudes."""
    return torch.sign(x) * torch.log1p(x.abs())


def symexp(x: torch.Tensor) -> torch.Tensor:
    """The inverse of :func:`symlog`: sign(x) (exp(|x|) - 1)."""
    return torch.sign(x) * torch.expm1(x.abs())


def unimix_probs(logits: torch.Tensor, unimix: float) -> torch.Tensor:
    """softmax over the last dim mixed with ``unimix`` of the uniform (DreamerV3's 1%): every class keeps
    probability >= unimix / classes, so the KL and its log-probabilities stay finite."""
    probs = torch.softmax(logits, -1)
    return (1.0 - unimix) * probs + unimix / logits.shape[-1] if unimix else probs


def onehot_sample(probs: torch.Tensor) -> torch.Tensor:
    """A one-hot draw from Categorical(probs) over the last dim, with straight-through gradients:
    the value is the one-hot vector, the gradient that of ``probs`` (DreamerV3)."""
    idx = torch.multinomial(probs.reshape(-1, probs.shape[-1]), 1).reshape(probs.shape[:-1])
    onehot = F.one_hot(idx, probs.shape[-1]).to(probs.dtype)
    return onehot + probs - probs.detach()


def kl_categorical(probs_q: torch.Tensor, probs_p: torch.Tensor) -> torch.Tensor:
    """KL(q || p) of independent categoricals (..., groups, classes), summed over groups and classes.
    The probabilities must be positive (:func:`unimix_probs`)."""
    return (probs_q * (probs_q.log() - probs_p.log())).sum((-2, -1))
