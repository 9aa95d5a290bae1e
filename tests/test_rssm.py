"""The RSSM core and DepthDreamer's loss against hand-stepped and independently computed values:
the recurrences, the free-nats clamp and the KL-balancing gradient split, the invalid depth pixels,
the reward's alignment with the transition and the categorical latents (the Dreamer baseline's)
are easy to get subtly wrong while the training curves still look fine."""

from __future__ import annotations

import math

import pytest
import torch
from factories import make_batch
from torch import nn
from torch.distributions import Categorical, Normal, kl_divergence

from dwmp_data.errors import UsageError
from dwmp_models.config import WorldModelConfig
from dwmp_models.depth_dreamer import RSSM, DepthDreamer, RSSMConfig, depth_reconstruction, pixel_sq_error, shift_actions
from dwmp_models.layers import kl_categorical, masked_mean, onehot_sample, symexp, symlog, unimix_probs, valid_depth

EMBED, ACT, B, T = 12, 5, 3, 6


def cfg(**over) -> RSSMConfig:
    """Every field explicit: the config's defaults are not part of what these tests pin."""
    base = dict(stoch=4, deter=8, hidden=16, channels=(4, 8), beta=1.0, free_nats=1.0, kl_balance=0.8, w_reward=1.0)
    base.update(min_std=0.1, classes=0, unimix=0.01)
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
    valid = b.depth > 0  # the factory leaves ~5% of the pixels invalid (0), as the camera does
    assert 0.02 < 1 - float(valid[m].float().mean()) < 0.1
    sq = (rec - b.depth).square()
    torch.testing.assert_close(terms["depth_mse"], sq[valid & m[..., None, None]].mean())  # per valid pixel
    torch.testing.assert_close(terms["depth_rec"], (sq * valid).sum((-2, -1))[m].mean())  # per step, over valid pixels
    # reward[t] (for a_t) from the features of step t + 1, on pairs of valid steps
    pairs = m[:, 1:] & m[:, :-1]
    rew = (model.reward_head(feat[:, 1:]).squeeze(-1) - b.reward[:, :-1]).square()[pairs].mean()
    torch.testing.assert_close(terms["reward"], rew)
    kl = plain_kl(st["post_mean"], st["post_std"], st["prior_mean"], st["prior_std"])[m]
    torch.testing.assert_close(terms["kl"], kl.mean())
    kl_loss = 2 * kl.clamp_min(1.0).mean()
    torch.testing.assert_close(loss, terms["depth_rec"] + 2.0 * rew + 0.5 * kl_loss)
    loss.backward()
    grads = [p.grad for p in model.parameters()]
    assert all(g is not None and torch.isfinite(g).all() for g in grads)
    assert model.encoder.net[0].weight.grad.abs().sum() > 0 and model.decoder.fc.weight.grad.abs().sum() > 0


# ------------------------------------------------------------------ invalid depth pixels
def test_invalid_depth_pixels_are_no_reconstruction_target():
    g = torch.Generator().manual_seed(3)
    truth = torch.rand(B, T, 8, 8, generator=g) * 0.9 + 0.05
    holes = torch.rand(B, T, 8, 8, generator=g) < 0.2
    truth[holes] = 0.0
    pred = torch.rand(B, T, 8, 8, generator=g, requires_grad=True)
    rec, mse = depth_reconstruction(pred, truth, MASK.float())
    # any prediction at the invalid pixels leaves both unchanged, and they get no gradient
    other = pred.detach().clone()
    other[holes] = torch.rand(int(holes.sum()), generator=g) * 5
    rec2, mse2 = depth_reconstruction(other, truth, MASK.float())
    torch.testing.assert_close(rec2, rec.detach(), rtol=0, atol=0)
    torch.testing.assert_close(mse2, mse.detach(), rtol=0, atol=0)
    (grad,) = torch.autograd.grad(rec, pred)
    assert not grad[holes].any() and grad[~holes & MASK.bool()[..., None, None]].abs().min() > 0
    # ...while a valid pixel's prediction counts
    nudged = pred.detach().clone()
    nudged[0, 0][~holes[0, 0]] += 0.1
    assert float(depth_reconstruction(nudged, truth, MASK.float())[0]) != float(rec.detach())
    # mse is the loss's squared error per valid pixel of the valid steps
    m = MASK.bool()[..., None, None].expand_as(truth)
    valid = ~holes & m
    torch.testing.assert_close(mse.detach(), (pred.detach() - truth).square()[valid].mean())


def test_all_valid_frames_give_the_plain_pixel_sum():
    g = torch.Generator().manual_seed(4)
    truth = torch.rand(B, T, 8, 8, generator=g) * 0.9 + 0.05  # every pixel valid
    pred = torch.rand(B, T, 8, 8, generator=g)
    assert torch.equal(valid_depth(truth), torch.ones_like(truth))
    plain = (pred - truth).square().sum((-2, -1))
    torch.testing.assert_close(pixel_sq_error(pred, truth), plain)
    rec, mse = depth_reconstruction(pred, truth, MASK.float())
    torch.testing.assert_close(rec, masked_mean(plain, MASK.float()))
    torch.testing.assert_close(mse, rec / 64)


def test_valid_depth_marks_only_the_zeros():
    d = torch.tensor([0.0, 1e-4, 0.5, 1.0])
    assert valid_depth(d).tolist() == [0.0, 1.0, 1.0, 1.0]


# ------------------------------------------------------------------ reward alignment
@torch.no_grad()
def test_reward_targets_are_shifted_to_the_next_steps_features(dreamer_and_batch):
    """The loss compares reward[t] with the head on step t + 1: the last reward of a window and the
    head's output at step 0 are no part of it; a pair with a padded step is left out."""
    model, b, prev = dreamer_and_batch
    reward_term = lambda r: float(model.loss(b.depth, r, b.mask, prev, sample=False)[1]["reward"])
    base = reward_term(b.reward)
    r = b.reward.clone()
    r[:, -1] = 100.0  # no step after the last
    r[2, 0] = 100.0  # window 2 has 1 real step: (0, 1) is a pair with a padded step
    assert reward_term(r) == pytest.approx(base, rel=1e-6)
    r = b.reward.clone()
    r[0, 0] = 100.0  # (0, 1) of a full window is a pair
    assert reward_term(r) > base + 1
    # A hand-set head reading feature 0: reward[t] = feat[t + 1, 0] is a perfect fit, reward[t] = feat[t, 0] is not.
    model.reward_head = nn.Linear(model.rssm.feature_dim, 1)
    model.reward_head.weight.zero_()
    model.reward_head.weight[0, 0] = 1.0
    model.reward_head.bias.zero_()
    st = model.rssm.observe(model.encoder(b.depth), prev, sample=False)
    f0 = st["s"][..., 0]
    assert reward_term(torch.cat([f0[:, 1:], torch.zeros(B, 1)], 1)) == 0.0
    assert reward_term(f0) > 1e-3


def test_a_reward_of_the_next_frame_alone_is_learnt():
    """Frames are i.i.d. near (0.2) or far (0.8) walls and reward[t] = +1 if frame t + 1 is far, else -1:
    only the features of step t + 1 can know it (from step t it is a coin flip, error >= 1)."""
    torch.manual_seed(0)
    model = DepthDreamer(cfg(w_reward=10.0), ACT, depth_shape=(16, 16))
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    g = torch.Generator().manual_seed(0)
    n, steps = 16, 8

    def batch():
        far = torch.rand(n, steps, generator=g) < 0.5
        depth = (0.2 + 0.6 * far.float())[..., None, None] + 0.02 * torch.rand(n, steps, 16, 16, generator=g)
        reward = torch.cat([far[:, 1:].float() * 2 - 1, torch.zeros(n, 1)], 1)
        return depth, reward, torch.ones(n, steps), torch.zeros(n, steps, ACT)

    for _ in range(40):  # ~0.01 after 40 steps; with the reward read from step t it stays ~0.9
        loss, terms, _ = model.loss(*batch())
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        _, terms, _ = model.loss(*batch(), sample=False)
    assert float(terms["reward"]) < 0.1, terms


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


# ------------------------------------------------------------------ categorical latents (the Dreamer baseline)
G, C = 3, 5  # groups x classes


@pytest.fixture
def cat_rssm():
    torch.manual_seed(0)
    return RSSM(EMBED, ACT, cfg(stoch=G, classes=C))


def test_categorical_state_shapes_and_feature_dim(cat_rssm):
    assert cat_rssm.feature_dim == G * C + 8 and cat_rssm.cfg.stoch_dim == G * C
    h, s = cat_rssm.initial(B)
    assert h.shape == (B, 8) and s.shape == (B, G * C) and not s.any()
    embed, act = inputs()
    st = cat_rssm.observe(embed, act)
    assert {k: tuple(v.shape) for k, v in st.items()} == {
        "h": (B, T, 8),
        "s": (B, T, G * C),
        "post_probs": (B, T, G, C),
        "prior_probs": (B, T, G, C),
    }
    im = cat_rssm.imagine(st["h"][:, -1], st["s"][:, -1], torch.randn(B, 7, ACT))
    assert im["h"].shape == (B, 7, 8) and im["s"].shape == (B, 7, G * C)
    with pytest.raises(AssertionError, match="classes"):
        cfg(classes=1)


def is_onehot(s: torch.Tensor) -> bool:
    s = s.detach().reshape(*s.shape[:-1], G, C)
    near = lambda v: (s - v).abs() < 1e-6
    return bool((near(0) | near(1)).all() and near(1).sum(-1).eq(1).all())


def test_categorical_samples_are_one_hot_and_without_sampling_s_is_the_probabilities(cat_rssm):
    embed, act = inputs()
    st = cat_rssm.observe(embed, act, sample=True)
    assert is_onehot(st["s"])
    det = cat_rssm.observe(embed, act, sample=False)
    assert not is_onehot(det["s"])
    torch.testing.assert_close(det["s"], det["post_probs"].flatten(-2), rtol=0, atol=0)  # E_q[s]
    again = cat_rssm.observe(embed, act, sample=False)
    assert torch.equal(again["s"], det["s"]) and torch.equal(again["h"], det["h"])
    im = cat_rssm.imagine(det["h"][:, -1], det["s"][:, -1], act[:, :3])
    h, s = det["h"][:, -1], det["s"][:, -1]
    for k in range(3):  # the prior's probabilities, step after step
        h, (probs,) = cat_rssm.img_step(h, s, act[:, k])
        s = probs.flatten(-2)
        torch.testing.assert_close(im["s"][:, k], s)
        torch.testing.assert_close(im["h"][:, k], h)


def test_categorical_samples_follow_the_probabilities():
    probs = torch.tensor([[0.1, 0.2, 0.7], [0.5, 0.25, 0.25]])
    torch.manual_seed(0)
    draws = torch.stack([onehot_sample(probs) for _ in range(4000)]).detach()
    torch.testing.assert_close(draws.mean(0), probs, atol=0.03, rtol=0)


def test_unimix_keeps_every_class_probable():
    logits = torch.tensor([[1e4, -1e4, -1e4, -1e4], [0.0, 0.0, 0.0, 0.0], [3.0, -2.0, 0.5, 0.0]])
    probs = unimix_probs(logits, 0.01)
    torch.testing.assert_close(probs.sum(-1), torch.ones(3))
    assert float(probs.min()) >= 0.01 / 4 * (1 - 1e-6)
    torch.testing.assert_close(probs[0], torch.tensor([0.99 + 0.0025, 0.0025, 0.0025, 0.0025]))
    torch.testing.assert_close(probs[2], 0.99 * torch.softmax(logits[2], -1) + 0.0025)
    core = RSSM(EMBED, ACT, cfg(stoch=G, classes=C))
    with torch.no_grad():  # a saturated prior head still leaves 1% / classes to every class
        core.prior_net[-1].weight.mul_(1e4)
        _, (p,) = core.img_step(*core.initial(B), torch.randn(B, ACT))
    assert float(p.min()) >= 0.01 / C * (1 - 1e-6) and float(p.max()) > 0.9


def test_straight_through_passes_the_probabilities_gradient_to_the_logits():
    g = torch.Generator().manual_seed(0)
    logits = torch.randn(B, G, C, generator=g, requires_grad=True)
    w = torch.randn(B, G, C, generator=g)
    probs = unimix_probs(logits, 0.01)
    torch.manual_seed(1)
    s = onehot_sample(probs)
    (g_st,) = torch.autograd.grad((s * w).sum(), logits)
    (g_p,) = torch.autograd.grad((unimix_probs(logits, 0.01) * w).sum(), logits)
    assert g_st.abs().max() > 1e-3
    torch.testing.assert_close(g_st, g_p)
    # and through the whole posterior step: the posterior head learns from what s feeds
    core = RSSM(EMBED, ACT, cfg(stoch=G, classes=C))
    h, s = core.initial(B)
    _, s1, _, _ = core.obs_step(h, s, torch.randn(B, ACT), torch.randn(B, EMBED), sample=True)
    (s1 * torch.randn_like(s1)).sum().backward()
    assert core.post_net[-1].weight.grad.abs().sum() > 0


def cat_dists(seed: int, requires_grad: bool = False):
    g = torch.Generator().manual_seed(seed)
    lg = lambda: torch.randn(B, T, G, C, generator=g, dtype=torch.float64)
    q, p = unimix_probs(lg(), 0.01), unimix_probs(lg(), 0.01)
    return q.requires_grad_(requires_grad), p.requires_grad_(requires_grad)


def test_categorical_kl_is_the_sum_of_per_group_kls_and_zero_for_identical():
    q, p = cat_dists(0)
    ref = kl_divergence(Categorical(probs=q), Categorical(probs=p)).sum(-1)
    torch.testing.assert_close(kl_categorical(q, p), ref)
    assert (kl_categorical(q, p) > 0).all()
    assert kl_categorical(q, q.clone()).abs().max() < 1e-12
    core = RSSM(EMBED, ACT, cfg(stoch=G, classes=C, free_nats=0.7))
    loss, raw = core.kl_loss({"post_probs": q, "prior_probs": q.clone()}, MASK)
    assert abs(float(raw)) < 1e-12 and float(loss) == pytest.approx(2 * 0.7, abs=1e-12)


@pytest.mark.parametrize("balance", [5 / 6, 0.5])
def test_categorical_kl_balance_splits_the_gradient(balance):
    q, p = cat_dists(1, requires_grad=True)
    core = RSSM(EMBED, ACT, cfg(stoch=G, classes=C, free_nats=0.0, kl_balance=balance))
    loss, _ = core.kl_loss({"post_probs": q, "prior_probs": p}, MASK)
    gq, gp = torch.autograd.grad(loss, (q, p))
    kq, kp = torch.autograd.grad(masked_mean(kl_categorical(q, p), MASK), (q, p))
    torch.testing.assert_close(gq, 2 * (1 - balance) * kq)
    torch.testing.assert_close(gp, 2 * balance * kp)


def test_the_dreamer_gets_categoricals_and_dreamerv3_kl_scales_while_dwmp_stays_gaussian():
    d = WorldModelConfig(kind="dreamer", latent_dim=8).rssm()
    assert d.classes == 16 and d.stoch == 8 and d.stoch_dim == 128
    dyn, rep = 2 * d.beta * d.kl_balance, 2 * d.beta * (1 - d.kl_balance)  # the weights kl_loss gives the two terms
    assert dyn == pytest.approx(0.5) and rep == pytest.approx(0.1)
    d2 = WorldModelConfig(kind="dreamer", dreamer_classes=4, dreamer_dyn_scale=1.0, dreamer_rep_scale=0.0).rssm()
    assert d2.classes == 4 and 2 * d2.beta * d2.kl_balance == pytest.approx(1.0) and d2.kl_balance == 1.0
    for kind in ("dwmp", "vae"):
        r = WorldModelConfig(kind=kind, latent_dim=8, beta=0.7, kl_balance=0.6).rssm()
        assert r.classes == 0 and r.stoch_dim == 8 and (r.beta, r.kl_balance) == (0.7, 0.6)
    with pytest.raises(UsageError, match="dreamer_classes"):
        WorldModelConfig(kind="dreamer", dreamer_classes=1)


def test_symlog_and_symexp_are_inverse_and_odd():
    x = torch.tensor([-1e3, -math.e + 1, -0.5, 0.0, 1e-3, math.e - 1, 20.0], dtype=torch.float64)
    torch.testing.assert_close(symlog(x)[[1, 3, 5]], torch.tensor([-1.0, 0.0, 1.0], dtype=torch.float64))
    torch.testing.assert_close(symexp(symlog(x)), x)
    torch.testing.assert_close(symlog(-x), -symlog(x))
    assert float(symlog(torch.tensor(1e3))) == pytest.approx(math.log(1001))


def test_dreamer_loss_is_dreamerv3s_recipe_on_independent_terms():
    """Symlog input and targets, categorical KL with dynamics 0.5 / representation 0.1 and 1 free nat,
    the depth error over valid pixels, the reward of a_t from step t + 1."""
    from dwmp_models.factory import build_world_model

    torch.manual_seed(0)
    small = dict(latent_dim=G, dreamer_classes=C, deter_dim=16, hidden=16, channels=(4, 8), depth_shape=(16, 16))
    model = build_world_model(WorldModelConfig(kind="dreamer", **small))
    assert model.feature_dim == G * C + 16
    b = make_batch(B, T, (16, 16), seed=0, pad=[0, 2, 5])
    b.prop = b.prop * 4  # magnitudes where symlog and the identity differ
    b.reward = b.reward * 5
    torch.manual_seed(7)
    loss, terms = model(b)
    symlog = lambda x: torch.sign(x) * torch.log(1 + x.abs())
    embed = torch.cat([model.depth_enc(b.depth), model.prop_enc(symlog(b.prop))], -1)
    torch.manual_seed(7)  # the same categorical draws
    st = model.rssm.observe(embed, shift_actions(b.action))
    assert is_onehot(st["s"])
    feat = torch.cat([st["s"], st["h"]], -1)
    m = b.mask.bool()
    valid = (b.depth > 0) & m[..., None, None]
    sq = (model.depth_dec(feat) - b.depth).square()
    torch.testing.assert_close(terms["depth_mse"], sq[valid].mean())
    torch.testing.assert_close(terms["depth_rec"], (sq * valid).sum((-2, -1))[m].mean())
    prop_rec = (model.prop_dec(feat) - symlog(b.prop)).square().sum(-1)[m].mean()
    torch.testing.assert_close(terms["prop_rec"], prop_rec)
    pairs = m[:, 1:] & m[:, :-1]
    rew = (model.reward_head(feat[:, 1:]).squeeze(-1) - symlog(b.reward[:, :-1])).square()[pairs].mean()
    torch.testing.assert_close(terms["reward"], rew)
    kl = kl_divergence(Categorical(probs=st["post_probs"]), Categorical(probs=st["prior_probs"])).sum(-1)[m]
    torch.testing.assert_close(terms["kl"], kl.mean())
    kl_term = 0.5 * kl.clamp_min(1.0).mean() + 0.1 * kl.clamp_min(1.0).mean()  # dyn and rep have the KL's value
    torch.testing.assert_close(loss, terms["depth_rec"] + prop_rec + rew + kl_term)
    # decode undoes the symlog: proprioception comes back in normalised units
    with torch.no_grad():
        out = model.decode({"h": st["h"], "s": st["s"]})
        torch.testing.assert_close(out["prop"], torch.sign(p := model.prop_dec(feat)) * (p.abs().exp() - 1))
