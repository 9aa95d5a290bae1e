"""Koopman model pieces against hand computations (the learning test is tests/test_koopman.py):
the OFTL, K^k, and each loss term on padded windows, where an off-by-one in the horizon masks
would silently train on padding."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from factories import make_batch

from dwmp_models.batch import PROP_DIM
from dwmp_models.koopman import SCALE_PIN, KoopmanConfig, KoopmanModel, ObservationFunctionLayer


def cfg(**over) -> KoopmanConfig:
    """Every field explicit: the config's defaults are not part of what these tests pin."""
    base = dict(
        input_dim=PROP_DIM,
        latent_dim=6,
        hidden=16,
        layers=1,
        pred_horizon=3,
        w_pred=0.5,
        exp_clip=2.0,
        identity=False,
        stable=False,
        scale_invariant=False,
        control_dim=0,
    )
    return KoopmanConfig(**{**base, **over})


def model(**over) -> KoopmanModel:
    torch.manual_seed(0)
    m = KoopmanModel(cfg(**over))
    with torch.no_grad():  # a non-trivial K (it starts at the identity, where K^k = K hides bugs)
        m.K.copy_(torch.eye(m.latent_dim) * 0.9 + 0.1 * torch.randn(m.latent_dim, m.latent_dim))
    return m


@pytest.mark.parametrize("identity", [False, True])
def test_oftl_is_cos_sin_clamped_exp(identity):
    x = np.array([[-3.0, 0.0, 1.5, 2.5, 9.0]], np.float32)
    out = ObservationFunctionLayer(exp_clip=2.0, identity=identity)(torch.from_numpy(x)).numpy()
    parts = [np.cos(x), np.sin(x), np.exp(np.minimum(x, 2.0))]
    if identity:
        parts.insert(0, x)
    np.testing.assert_allclose(out, np.concatenate(parts, -1), rtol=1e-6)
    x_t = torch.tensor([1.0, 3.0], requires_grad=True)
    ObservationFunctionLayer(exp_clip=2.0)(x_t)[4:].sum().backward()  # the exp part only
    np.testing.assert_allclose(x_t.grad.numpy(), [np.e, 0.0], rtol=1e-6)  # no gradient beyond the clamp


def test_advance_is_a_matrix_power_of_K():
    m = model()
    z = torch.randn(2, 3, m.latent_dim, dtype=torch.float32)
    K = m.K.detach().double()
    for k in (0, 1, 4):
        expected = z.double() @ torch.linalg.matrix_power(K, k).T
        torch.testing.assert_close(m.advance(z, k).double(), expected, rtol=1e-5, atol=1e-5)


def hand_terms(m: KoopmanModel, x: torch.Tensor, mask: torch.Tensor, action=None) -> dict[str, float]:
    """Each loss term as an explicit loop over windows, steps and horizons."""
    with torch.no_grad():
        z = m.encode(x)
        K = m.operator().double()
        Bm = m.B.double() if m.controlled else None

        def step(zt, b, t):  # z_{t+1} from z_t, with a_t when controlled
            out = K @ zt
            return out + Bm @ action[b, t].double() if Bm is not None else out

        B, T, _ = x.shape
        H = min(m.cfg.pred_horizon, T - 1)
        valid_z = torch.stack([z[b, t].double() for b in range(B) for t in range(T) if mask[b, t]])
        n_in = m.cfg.input_dim if m.cfg.state_inclusive else 0
        var = valid_z[:, n_in:].var(0, unbiased=False)
        scale = torch.cat([torch.ones(n_in, dtype=torch.float64), var]) if m.cfg.scale_invariant else torch.ones(m.latent_dim)
        sums = {k: [0.0, 0] for k in ("koopman_rec", "koopman_lin", "koopman_pred_latent", "koopman_pred_state")}
        lat_h, st_h = np.zeros(H + 1), np.zeros(H + 1)
        cnt_h = np.zeros(H + 1)
        for b in range(B):
            for t in range(T):
                if not mask[b, t]:
                    continue
                sums["koopman_rec"][0] += float((x[b, t] - m.decode(z[b, t])).square().mean())
                sums["koopman_rec"][1] += 1
                if t + 1 < T and mask[b, t + 1]:
                    sums["koopman_lin"][0] += float(
                        ((z[b, t + 1].double() - step(z[b, t].double(), b, t)).square() / scale).mean()
                    )
                    sums["koopman_lin"][1] += 1
                if t < T - H:
                    zh = z[b, t].double()
                    for h in range(1, H + 1):
                        if not mask[b, t : t + h + 1].all():
                            break
                        zh = step(zh, b, t + h - 1)
                        lat_h[h] += float(((z[b, t + h].double() - zh).square() / scale).mean())
                        st_h[h] += float((x[b, t + h] - m.decode(zh.float())).square().mean())
                        cnt_h[h] += 1
    out = {k: s / n for k, (s, n) in sums.items() if n}
    out["koopman_pred_latent"] = float(np.mean(lat_h[1:] / cnt_h[1:]))
    out["koopman_pred_state"] = float(np.mean(st_h[1:] / cnt_h[1:]))
    out["pin"] = SCALE_PIN * float(torch.log(var).square().mean()) if m.cfg.scale_invariant else 0.0
    return out


VARIANTS = {
    "paper": {},
    "stable": {"stable": True},
    "scale_invariant": {"scale_invariant": True},
    "control": {"control_dim": 5},
    "state_inclusive": {"state_inclusive": True},
    "all": {"stable": True, "scale_invariant": True, "control_dim": 5, "state_inclusive": True},
}


@pytest.mark.parametrize("variant", VARIANTS)
@pytest.mark.parametrize("pad", [[0, 0, 0], [0, 2, 4]])
def test_loss_terms_equal_a_hand_computation_on_padded_windows(pad, variant):
    m = model(**VARIANTS[variant])
    b = make_batch(3, 7, (16, 16), seed=2, pad=pad)
    action = None
    if m.controlled:
        with torch.no_grad():
            m.B.copy_(0.3 * torch.randn_like(m.B))
        action = torch.randn(3, 7, 5, generator=torch.Generator().manual_seed(3))
    loss, terms, z = m.loss(b.prop, b.mask, action)
    assert z.shape == (3, 7, m.latent_dim)
    assert set(terms) == {"koopman_rec", "koopman_lin", "koopman_pred_latent", "koopman_pred_state", "koopman_z_std"}
    assert all(torch.isfinite(v) for v in (loss, *terms.values()))
    hand = hand_terms(m, b.prop, b.mask, action)
    pin = hand.pop("pin")
    for k, v in hand.items():
        assert float(terms[k].detach()) == pytest.approx(v, rel=1e-4), k
    expected = hand["koopman_rec"] + hand["koopman_lin"] + 0.5 * (hand["koopman_pred_latent"] + hand["koopman_pred_state"])
    expected += pin
    assert float(loss.detach()) == pytest.approx(expected, rel=1e-4)
    loss.backward()
    assert torch.isfinite(m.K.grad).all() and m.K.grad.abs().sum() > 0
    if m.controlled:
        assert m.B.grad.abs().sum() > 0


def test_stable_operator_is_similar_to_a_contraction():
    m = model(stable=True)
    with torch.no_grad():
        m.K.copy_(torch.tensor(np.diag(np.linspace(0.2, 1.7, m.latent_dim)), dtype=torch.float32))
        m.S.copy_(torch.eye(m.latent_dim) + 0.5 * torch.randn(m.latent_dim, m.latent_dim))
    K = m.operator().detach().double()
    C = m.K.detach().double() / 1.7
    S = m.S.detach().double()
    torch.testing.assert_close(K, torch.linalg.solve(S, C @ S), rtol=1e-4, atol=1e-4)  # float32 solve
    assert float(torch.linalg.matrix_norm(K, ord=2)) > 1.0  # not a contraction itself ...
    assert m.spectrum()["spectral_radius"] == pytest.approx(1.0, abs=1e-5)  # ... but no mode grows
    with torch.no_grad():  # a contraction W is used as it is
        m.K.mul_(0.5 / 1.7)
        m.S.copy_(torch.eye(m.latent_dim))
    torch.testing.assert_close(m.operator(), m.K)
    assert model(stable=False).spectrum()["spectral_radius"] > 1.0  # the free K of model() grows


def test_latent_terms_are_blind_to_the_latent_scale():
    """Shrinking phi's output (its last layer) must not lower the latent terms (issue 11: z shrank)."""
    b = make_batch(3, 7, (16, 16), seed=5)
    for invariant in (False, True):
        m = model(scale_invariant=invariant)
        _, t1, _ = m.loss(b.prop, b.mask)
        with torch.no_grad():
            m.phi[-1].weight.mul_(0.1)
            m.phi[-1].bias.mul_(0.1)
        _, t2, _ = m.loss(b.prop, b.mask)
        ratio = float(t2["koopman_lin"].detach() / t1["koopman_lin"].detach())
        assert float(t2["koopman_z_std"] / t1["koopman_z_std"]) == pytest.approx(0.1, rel=1e-4)
        assert ratio == pytest.approx(1.0, rel=1e-4) if invariant else ratio == pytest.approx(0.01, rel=1e-4)


def test_control_steps_with_the_action_and_needs_it():
    m = model(control_dim=5)
    with torch.no_grad():
        m.B.copy_(torch.randn_like(m.B))
    z, a = torch.randn(4, m.latent_dim), torch.randn(4, 5)
    torch.testing.assert_close(m.step(z, a), z @ m.operator().T + a @ m.B.T)
    acts = torch.randn(4, 3, 5)
    torch.testing.assert_close(m.advance(z, 3, acts), m.step(m.step(m.step(z, acts[:, 0]), acts[:, 1]), acts[:, 2]))
    with pytest.raises(AssertionError, match="with control needs"):
        m.step(z)


def test_one_step_loss_only_without_a_horizon():
    m = model(pred_horizon=0)
    b = make_batch(2, 5, (16, 16), seed=1)
    loss, terms, _ = m.loss(b.prop, b.mask)
    assert set(terms) == {"koopman_rec", "koopman_lin", "koopman_z_std"}
    torch.testing.assert_close(loss, terms["koopman_rec"] + terms["koopman_lin"])


@pytest.mark.parametrize("variant", ["paper", "all"])
def test_predict_error_is_the_k_step_decoded_mse(variant):
    m = model(**VARIANTS[variant])
    b = make_batch(3, 6, (16, 16), seed=4, pad=[0, 1, 3])
    action = torch.randn(3, 6, 5, generator=torch.Generator().manual_seed(1)) if m.controlled else None
    if m.controlled:
        with torch.no_grad():
            m.B.copy_(0.3 * torch.randn_like(m.B))
    err = m.predict_error(b.prop, b.mask, horizons=(1, 2, 5, 6, 10), action=action)
    assert sorted(err) == [1, 2, 5]  # horizons that do not fit in the window are skipped
    with torch.no_grad():
        z = m.encode(b.prop).double()
        K = m.operator().double()
        for k, got in err.items():
            num, n = 0.0, 0
            for i in range(3):
                for t in range(6 - k):
                    if b.mask[i, t] and b.mask[i, t + k]:
                        zk = z[i, t]
                        for j in range(k):
                            zk = K @ zk + (m.B.double() @ action[i, t + j].double() if m.controlled else 0.0)
                        pred = m.decode(zk.float())
                        num += float((b.prop[i, t + k] - pred).square().mean())
                        n += 1
            assert got == pytest.approx(num / n, rel=1e-4), k


def test_spectrum_of_a_known_K():
    m = model(latent_dim=3)
    with torch.no_grad():
        m.K.copy_(torch.tensor([[0.5, 0.0, 0.0], [0.0, 0.0, -1.2], [0.0, 1.2, 0.0]]))  # 0.5 and +-1.2i
    sp = m.spectrum()
    assert sp["spectral_radius"] == pytest.approx(1.2)
    np.testing.assert_allclose(np.abs(np.array(sp["real"]) + 1j * np.array(sp["imag"])), [1.2, 1.2, 0.5], rtol=1e-6)
    np.testing.assert_allclose(sorted(sp["imag"]), [-1.2, 0.0, 1.2], atol=1e-6)
