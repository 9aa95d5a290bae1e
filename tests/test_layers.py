"""The shared building blocks against independent computations, and the synthetic-input factories
the other unit tests rely on (a wrong factory would make every test built on it meaningless)."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch
from factories import make_batch, make_episode, make_normalizer, make_windows
from torch import nn
from torch.distributions import Normal, kl_divergence
from torch.nn import functional as F

from dwmp_data.spec import ACTION, DEPTH_FAR, DEPTH_SHAPE, PRIVILEGED, STATE, TARGET
from dwmp_models.batch import PROP_DIM, Batch
from dwmp_models.layers import ConvDecoder, ConvEncoder, gaussian_params, kl_diag, masked_mean, mlp


# ------------------------------------------------------------------ mlp
@pytest.mark.parametrize("layers", [0, 1, 3])
def test_mlp_is_linear_layernorm_silu_blocks_then_a_linear_head(layers):
    net = mlp(5, 3, 7, layers)
    kinds = [type(m) for m in net]
    assert kinds == [nn.Linear, nn.LayerNorm, nn.SiLU] * layers + [nn.Linear]
    linears = [m for m in net if isinstance(m, nn.Linear)]
    dims = [5] + [7] * layers + [3]
    assert [(m.in_features, m.out_features) for m in linears] == list(itertools.pairwise(dims))
    x = torch.randn(2, 4, 5)
    assert net(x).shape == (2, 4, 3)


def test_mlp_computes_its_equation():
    torch.manual_seed(0)
    net = mlp(4, 2, 6, 1)
    x = torch.randn(3, 4)
    lin1, ln, _, lin2 = net
    h = x @ lin1.weight.T + lin1.bias
    h = (h - h.mean(-1, keepdim=True)) / torch.sqrt(h.var(-1, unbiased=False, keepdim=True) + ln.eps) * ln.weight + ln.bias
    h = h * torch.sigmoid(h)
    torch.testing.assert_close(net(x), h @ lin2.weight.T + lin2.bias)


# ------------------------------------------------------------------ conv encoder / decoder
@pytest.mark.parametrize(
    "depth_shape, channels", [((16, 16), (4, 8)), ((32, 16), (2, 4, 8)), ((64, 64), (2, 2, 2, 4)), ((8, 24), (3,))]
)
def test_conv_encoder_decoder_shapes(depth_shape, channels):
    torch.manual_seed(0)
    enc = ConvEncoder(channels, depth_shape)
    n = len(channels)
    grid = (channels[-1], depth_shape[0] // 2**n, depth_shape[1] // 2**n)
    assert enc.out_grid == grid and enc.out_dim == grid[0] * grid[1] * grid[2]
    depth = torch.rand(3, *depth_shape)
    e = enc(depth)
    assert e.shape == (3, enc.out_dim)
    dec = ConvDecoder(10, enc)
    out = dec(torch.randn(3, 10) * 20)  # large features: the sigmoid must still bound the output
    assert out.shape == (3, *depth_shape)
    assert (out >= 0).all() and (out <= 1).all()


def test_conv_encoder_refuses_indivisible_depth():
    with pytest.raises(ValueError, match="divisible by 2\\^3"):
        ConvEncoder((4, 4, 4), (20, 16))
    with pytest.raises(ValueError, match="divisible"):
        ConvEncoder((4, 4), (16, 18))
    ConvEncoder((4, 4), (20, 16))  # 20 = 4 * 5 is fine for two layers


def test_conv_encoder_and_decoder_keep_leading_dims_and_treat_samples_independently():
    torch.manual_seed(0)
    enc = ConvEncoder((4, 8), (16, 16))
    dec = ConvDecoder(6, enc)
    depth = torch.rand(2, 5, 16, 16)
    e = enc(depth)
    assert e.shape == (2, 5, enc.out_dim)
    torch.testing.assert_close(e[1, 3], enc(depth[1, 3][None])[0])
    assert enc(depth[0, 0]).shape == (enc.out_dim,)  # no leading dims at all
    feat = torch.randn(2, 5, 6)
    rec = dec(feat)
    assert rec.shape == (2, 5, 16, 16)
    torch.testing.assert_close(rec[0, 4], dec(feat[0, 4][None])[0])
    with pytest.raises(AssertionError):
        enc(torch.rand(2, 16, 8))


def test_conv_encoder_encodes_a_held_camera_frame_once_with_every_copys_gradient():
    """A window's repeated frames (the 10 Hz camera held for 5 control steps) go through the convs once;
    embeddings and parameter gradients are those of encoding every copy (float64: to rounding)."""
    torch.manual_seed(0)
    enc = ConvEncoder((4, 8), (16, 16)).double()
    depth = torch.rand(3, 10, 16, 16, dtype=torch.float64)
    depth[:, 1:5] = depth[:, :1]  # held frames; a frame equal to an earlier, not the previous, one is new
    depth[:, 6:9] = depth[:, 5:6]
    depth[:, 9] = depth[:, 0]
    depth[2] = 0.0  # a padded window: one run
    seen = []
    hook = enc.net.register_forward_hook(lambda m, i, o: seen.append(i[0].shape[0]))
    w = torch.randn(3, 10, enc.out_dim, dtype=torch.float64)
    e = enc(depth)
    (e * w).sum().backward()
    grads = [p.grad.clone() for p in enc.parameters()]
    hook.remove()
    assert seen == [3 + 3 + 1]  # runs per window: 0-4, 5-8, 9 | 0-4, 5-8, 9 | all
    enc.zero_grad()
    every = enc.net(depth.reshape(-1, 1, 16, 16)).reshape(3, 10, enc.out_dim)
    (every * w).sum().backward()
    torch.testing.assert_close(e, every, rtol=0, atol=1e-12)
    for g, p in zip(grads, enc.parameters()):
        torch.testing.assert_close(g, p.grad, rtol=1e-10, atol=1e-12)


# ------------------------------------------------------------------ Gaussians
def test_gaussian_params_softplus_std_floored_at_min_std():
    x = torch.tensor([[0.5, -2.0, -100.0, 0.0, 3.0, -40.0]])
    mean, std = gaussian_params(x, min_std=0.1)
    torch.testing.assert_close(mean, x[:, :3])
    expected = torch.log1p(torch.exp(torch.tensor([[0.0, 3.0, -40.0]]))) + 0.1
    torch.testing.assert_close(std, expected)
    big = torch.randn(100, 8) * 30
    _, s = gaussian_params(big, min_std=0.25)
    assert (s >= 0.25).all()
    torch.testing.assert_close(s, F.softplus(big[:, 4:]) + 0.25)


def test_kl_diag_equals_torch_distributions_summed():
    g = torch.Generator().manual_seed(0)
    r = lambda: torch.randn(4, 3, 5, generator=g, dtype=torch.float64)
    mq, mp = r(), r()
    sq, sp = r().exp(), r().exp()
    expected = kl_divergence(Normal(mq, sq), Normal(mp, sp)).sum(-1)
    got = kl_diag(mq, sq, mp, sp)
    assert got.shape == (4, 3)
    torch.testing.assert_close(got, expected)
    assert (got > 0).all()
    torch.testing.assert_close(kl_diag(mq, sq, mq, sq), torch.zeros(4, 3, dtype=torch.float64))


def test_kl_diag_of_a_known_pair():
    # KL(N(1, 2) || N(0, 1)) = ln(1/2) + (4 + 1)/2 - 1/2 = 2 - ln 2, per dim
    one = torch.ones(1, 3)
    torch.testing.assert_close(kl_diag(one, 2 * one, 0 * one, one), torch.tensor([3 * (2 - np.log(2))], dtype=torch.float32))


# ------------------------------------------------------------------ masked mean
def test_masked_mean_ignores_padded_steps():
    g = torch.Generator().manual_seed(1)
    x = torch.randn(3, 4, 2, 5, generator=g)
    mask = torch.tensor([[1, 1, 1, 1], [1, 1, 0, 0], [1, 0, 0, 0]], dtype=torch.float32)
    x_pad = x.clone()
    x_pad[mask == 0] = 1e6
    valid = x.mean((-1, -2))[mask.bool()]
    torch.testing.assert_close(masked_mean(x_pad, mask), valid.mean(), rtol=1e-6, atol=1e-6)
    assert float(masked_mean(x, torch.zeros(3, 4))) == 0.0  # nothing valid: 0, not NaN
    with pytest.raises(AssertionError):
        masked_mean(x, mask[:, :3])


# ------------------------------------------------------------------ factories
def test_windows_factory_matches_the_batch_contract():
    w = make_windows(3, 5, (16, 8), seed=3, pad=[0, 1, 4])
    assert w["observation.state"].shape == (3, 5, STATE.size) and w["observation.state"].dtype == np.float32
    assert w["observation.target"].shape == (3, 5, TARGET.size)
    assert w["action"].shape == (3, 5, ACTION.size)
    d = w["observation.depth"]
    assert d.dtype == np.uint16 and d.shape == (3, 5, 16, 8) and d.max() <= 1000 * DEPTH_FAR and (d == 0).any()
    np.testing.assert_array_equal(w["is_pad"].sum(1), [0, 1, 4])
    np.testing.assert_array_equal(w["action"][2, 1:], np.repeat(w["action"][2, :1], 4, 0))  # pads repeat the last real frame
    for k, v in make_windows(3, 5, (16, 8), seed=3, pad=[0, 1, 4]).items():
        np.testing.assert_array_equal(v, w[k], err_msg=k)  # same seed, same windows
    assert not np.array_equal(make_windows(3, 5, (16, 8), seed=4)["action"], w["action"])

    b = Batch.from_windows(w, make_normalizer())
    assert b.prop.shape == (3, 5, PROP_DIM) and b.depth.shape == (3, 5, 16, 8)
    torch.testing.assert_close(b.depth, torch.from_numpy(d.astype(np.float32) / (1000 * DEPTH_FAR)))
    np.testing.assert_array_equal(b.mask.numpy(), 1 - w["is_pad"])
    norm = make_normalizer(seed=1)
    b2 = make_batch(3, 5, (16, 8), seed=3, pad=[0, 1, 4], norm=norm)
    raw = np.concatenate([w["observation.state"], w["observation.target"]], -1)
    np.testing.assert_allclose(b2.prop.numpy(), np.clip((raw - norm.prop_mean) / norm.prop_std, -10, 10), rtol=1e-5, atol=1e-5)


def test_episode_factory_is_a_valid_episode():
    ep = make_episode(7, seed=2, depth_shape=(16, 16), outcome="contact")
    assert len(ep) == ep.meta.length == 7 and ep.depth_mm.shape == (7, 16, 16)
    assert ep.privileged.shape == (7, PRIVILEGED.size)
    assert ep.done.tolist() == [False] * 6 + [True] and not ep.success.any()
    assert make_episode(3, seed=2).success.tolist() == [False, False, True]
    from dwmp_data.sim.scenes import SceneRecord

    scene = SceneRecord.from_json(ep.meta.scene)
    np.testing.assert_allclose(PRIVILEGED.get(ep.privileged, "target_w")[0], scene.target, rtol=1e-6)
    assert ep.meta.episode_return == pytest.approx(float(ep.reward.sum()), rel=1e-6)


def test_conftest_fixtures_agree_with_each_other(synthetic_windows, synthetic_batch, synthetic_episode, normalizer):
    np.testing.assert_array_equal(synthetic_batch.mask.numpy(), 1 - synthetic_windows["is_pad"])
    assert synthetic_batch.shape == (2, 6) and synthetic_batch.mask.sum() == 10
    torch.testing.assert_close(synthetic_batch.action, torch.from_numpy(normalizer.action(synthetic_windows["action"])))
    assert synthetic_episode.depth_mm.shape[1:] == DEPTH_SHAPE
