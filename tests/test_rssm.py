"""The RSSM core and DepthDreamer's loss against hand-stepped and independently computed values:
the recurrences, the free-nats clamp and the KL-balancing gradient split are easy to get subtly
wrong while the training curves still look fine."""

from __future__ import annotations

import pytest
import torch
from factories import make_batch
from torch.distributions import Normal, kl_divergence

from dwmp_models.depth_dreamer import RSSM, DepthDreamer, RSSMConfig, shift_actions
from dwmp_models.layers import masked_mean

EMBED, ACT, B, T = 12, 5, 3, 6


def cfg(**over) -> RSSMConfig:
    """Every field explicit: the config's defaults are not part of what these tests pin."""
    base = dict(stoch=4, deter=8, hidden=16, channels=(4, 8), beta=1.0, free_nats=1.0, kl_balance=0.8, w_reward=1.0, min_std=0.1)
    return RSSMConfig(**{**base, **over})


@pytest.fixture
def rssm():
    torch.manual_seed(0)
    return RSSM(EMBED, ACT, cfg())


def inputs(seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(B, T, EMBED, generator=g), torch.randn(B, T, ACT, generator=g)


def test_shift_actions_is_the_previous_action_with_zero_first():
    a = torch.arange(2 * 3 * 2, dtype=torch.float32).reshape(2, 3, 2)
    out = shift_actions(a)
    torch.testing.assert_close(out[:, 0], torch.zeros(2, 2))
    torch.testing.assert_close(out[:, 1:], a[:, :-1])


def test_step_shapes(rssm):
    h, s = rssm.initial(B)
    assert h.shape == (B, 8) and s.shape == (B, 4) and not h.any() and not s.any()
    h1, (pm, ps) = rssm.img_step(h, s, torch.randn(B, ACT))
    assert h1.shape == (B, 8) and pm.shape == ps.shape == (B, 4) and (ps >= 0.1).all()
    h2, s2, (qm, qs), prior = rssm.obs_step(h, s, torch.randn(B, ACT), torch.randn(B, EMBED))
    assert h2.shape == (B, 8) and s2.shape == qm.shape == qs.shape == prior[0].shape == (B, 4)
    with pytest.raises(AssertionError):
        rssm.img_step(h, s, torch.randn(B, ACT + 1))
    embed, act = inputs()
    st = rssm.observe(embed, act)
    assert {k: tuple(v.shape) for k, v in st.items()} == {
        "h": (B, T, 8),
        "s": (B, T, 4),
        "post_mean": (B, T, 4),
        "post_std": (B, T, 4),
        "prior_mean": (B, T, 4),
        "prior_std": (B, T, 4),
    }
    im = rssm.imagine(st["h"][:, -1], st["s"][:, -1], torch.randn(B, 7, ACT))
    assert im["h"].shape == (B, 7, 8) and im["s"].shape == (B, 7, 4)
    assert rssm.feature_dim == 12


def test_observe_without_sampling_is_deterministic_and_equals_hand_stepping(rssm):
    embed, act = inputs()
    st = rssm.observe(embed, act, sample=False)
    again = rssm.observe(embed, act, sample=False)
    for k in st:
        torch.testing.assert_close(st[k], again[k], rtol=0, atol=0)
    torch.testing.assert_close(st["s"], st["post_mean"], rtol=0, atol=0)
    h, s = rssm.initial(B)
    for t in range(T):
        h, s, (qm, qs), (pm, ps) = rssm.obs_step(h, s, act[:, t], embed[:, t], sample=False)
        for k, v in zip(("h", "s", "post_mean", "post_std", "prior_mean", "prior_std"), (h, s, qm, qs, pm, ps)):
            torch.testing.assert_close(st[k][:, t], v, msg=f"{k} at t={t}")
    # Continuing from a carried state gives the same roll as one long window.
    head = rssm.observe(embed[:, :2], act[:, :2], sample=False)
    tail = rssm.observe(embed[:, 2:], act[:, 2:], sample=False, state=(head["h"][:, -1], head["s"][:, -1]))
    torch.testing.assert_close(tail["h"], st["h"][:, 2:])


def test_observe_with_sampling_draws_from_the_posterior(rssm):
    embed, act = inputs()
    torch.manual_seed(5)
    a = rssm.observe(embed, act, sample=True)
    torch.manual_seed(5)
    b = rssm.observe(embed, act, sample=True)
    torch.testing.assert_close(a["s"], b["s"], rtol=0, atol=0)
    z = ((a["s"] - a["post_mean"]) / a["post_std"]).detach()  # standard normal noise if s ~ q
    assert z.abs().max() > 1e-3 and abs(float(z.mean())) < 0.5 and 0.5 < float(z.std()) < 1.5


def test_imagine_equals_repeated_prior_steps(rssm):
    embed, act = inputs()
    st = rssm.observe(embed, act, sample=False)
    h, s = st["h"][:, -1], st["s"][:, -1]
    future = torch.randn(B, 4, ACT, generator=torch.Generator().manual_seed(9))
    im = rssm.imagine(h, s, future)
    for k in range(4):
        h, (mean, _) = rssm.img_step(h, s, future[:, k])
        s = mean
        torch.testing.assert_close(im["h"][:, k], h)
        torch.testing.assert_close(im["s"][:, k], s)


# ------------------------------------------------------------------ KL: free nats and balancing
def gaussians(seed: int = 0, scale: float = 1.0, requires_grad: bool = False):
    g = torch.Generator().manual_seed(seed)
    r = lambda: torch.randn(B, T, 4, generator=g, dtype=torch.float64)
    ts = [r() * scale, (r() * 0.3 * scale).exp(), r() * scale, (r() * 0.3 * scale).exp()]
    return [t.requires_grad_(requires_grad) for t in ts]


def as_post(qm, qs, pm, ps) -> dict:
    return {"post_mean": qm, "post_std": qs, "prior_mean": pm, "prior_std": ps}


MASK = torch.tensor([[1.0] * T, [1.0] * 4 + [0.0] * 2, [1.0] + [0.0] * (T - 1)], dtype=torch.float64)


def plain_kl(qm, qs, pm, ps) -> torch.Tensor:
    return kl_divergence(Normal(qm, qs), Normal(pm, ps)).sum(-1)


@pytest.mark.parametrize("balance", [0.0, 0.5, 0.8, 1.0])
def test_free_nats_floor_when_posterior_equals_prior(balance):
    """KL = 0 at every step, so every step is clamped to free_nats in both directions; the
    formula's 2 * (b + (1 - b)) * free_nats = 2 * free_nats whatever the balance."""
    qm, qs, _, _ = gaussians()
    core = RSSM(EMBED, ACT, cfg(free_nats=0.7, kl_balance=balance))
    loss, raw = core.kl_loss(as_post(qm, qs, qm.clone(), qs.clone()), MASK)
    assert float(raw) == 0.0
    assert float(loss) == pytest.approx(2 * 0.7, abs=1e-12)


def test_free_nats_clamps_each_step_not_the_mean():
    qm, qs, pm, ps = gaussians(1, scale=0.4)
    kl = plain_kl(qm, qs, pm, ps)
    free = float(kl.median())  # some steps above the floor, some below
    core = RSSM(EMBED, ACT, cfg(free_nats=free, kl_balance=0.8))
    loss, raw = core.kl_loss(as_post(qm, qs, pm, ps), MASK)
    valid = MASK.bool()
    torch.testing.assert_close(raw, kl[valid].mean())
    torch.testing.assert_close(loss, 2 * kl.clamp_min(free)[valid].mean())
    assert float(loss) > 2 * max(free, float(raw))  # the per-step clamp lifts the mean above both


@pytest.mark.parametrize("balance", [0.5, 0.8, 0.25])
def test_kl_balance_splits_the_plain_kl_gradient(balance):
    """d loss / d prior = 2b * d KL / d prior and d loss / d posterior = 2(1-b) * d KL / d posterior;
    b = 0.5 is exactly the plain KL's gradient."""
    qm, qs, pm, ps = gaussians(2, requires_grad=True)
    core = RSSM(EMBED, ACT, cfg(free_nats=0.0, kl_balance=balance))
    loss, raw = core.kl_loss(as_post(qm, qs, pm, ps), MASK)
    g_bal = torch.autograd.grad(loss, (qm, qs, pm, ps))
    g_kl = torch.autograd.grad(masked_mean(plain_kl(qm, qs, pm, ps), MASK), (qm, qs, pm, ps))
    for name, gb, gk, w in zip(
        ("post_mean", "post_std", "prior_mean", "prior_std"), g_bal, g_kl, (2 * (1 - balance),) * 2 + (2 * balance,) * 2
    ):
        assert gk.abs().max() > 1e-3, name  # a real gradient to compare against
        torch.testing.assert_close(gb, w * gk, msg=name)
        assert not gb[~MASK.bool()].any(), f"{name}: padded steps must get no gradient"
    # The value is what the formula writes: 2 * KL (only the gradient is the plain KL's at b = 0.5).
    torch.testing.assert_close(loss, 2 * raw)


def test_steps_under_the_free_nats_get_no_gradient():
    qm, qs, pm, ps = gaussians(3, scale=0.01, requires_grad=True)
    core = RSSM(EMBED, ACT, cfg(free_nats=1.0, kl_balance=0.8))
    loss, raw = core.kl_loss(as_post(qm, qs, pm, ps), MASK)
    assert 0 < float(raw.detach()) < 0.1
    assert all(not g.any() for g in torch.autograd.grad(loss, (qm, qs, pm, ps)))


# ------------------------------------------------------------------ DepthDreamer loss
@pytest.fixture
def dreamer_and_batch():
    torch.manual_seed(0)
    model = DepthDreamer(cfg(beta=0.5, w_reward=2.0), ACT, depth_shape=(16, 16))
    batch = make_batch(B, T, (16, 16), seed=0, pad=[0, 2, 5])
    prev = shift_actions(torch.randn(B, T, ACT, generator=torch.Generator().manual_seed(1)))
    return model, batch, prev


def test_depth_dreamer_loss_terms_are_the_weighted_sum_of_independent_terms(dreamer_and_batch):
    model, b, prev = dreamer_and_batch
    loss, terms, st = model.loss(b.depth, b.reward, b.mask, prev, sample=False)
    assert all(torch.isfinite(v) for v in (loss, *terms.values()))
    feat = torch.cat([st["s"], st["h"]], -1)
    rec = model.decoder(feat)
    m = b.mask.bool()
    per_pixel = (rec - b.depth).square()[m].mean()  # over valid steps and pixels
    torch.testing.assert_close(terms["depth_mse"], per_pixel)
    torch.testing.assert_close(terms["depth_rec"], per_pixel * 16 * 16)
    rew = (model.reward_head(feat).squeeze(-1) - b.reward).square()[m].mean()
    torch.testing.assert_close(terms["reward"], rew)
    kl = plain_kl(st["post_mean"], st["post_std"], st["prior_mean"], st["prior_std"])[m]
    torch.testing.assert_close(terms["kl"], kl.mean())
    kl_loss = 2 * kl.clamp_min(1.0).mean()
    torch.testing.assert_close(loss, per_pixel * 256 + 2.0 * rew + 0.5 * kl_loss)
    loss.backward()
    grads = [p.grad for p in model.parameters()]
    assert all(g is not None and torch.isfinite(g).all() for g in grads)
    assert model.encoder.net[0].weight.grad.abs().sum() > 0 and model.decoder.fc.weight.grad.abs().sum() > 0


def test_padded_steps_do_not_reach_the_depth_dreamer_loss(dreamer_and_batch):
    model, b, prev = dreamer_and_batch
    loss, terms, _ = model.loss(b.depth, b.reward, b.mask, prev, sample=False)
    depth, reward = b.depth.clone(), b.reward.clone()
    pad = b.mask == 0
    depth[pad] = torch.rand_like(depth[pad])
    reward[pad] = 100.0
    loss2, terms2, _ = model.loss(depth, reward, b.mask, prev, sample=False)
    torch.testing.assert_close(loss2, loss)
    for k in terms:
        torch.testing.assert_close(terms2[k], terms[k], msg=k)
