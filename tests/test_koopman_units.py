"""Koopman model pieces against hand computations (the learning test is tests/test_koopman.py):
the OFTL, K^k, and each loss term on padded windows, where an off-by-one in the horizon masks
would silently train on padding."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from factories import make_batch

from dwmp_models.batch import PROP_DIM
from dwmp_models.koopman import KoopmanConfig, KoopmanModel, ObservationFunctionLayer


def cfg(**over) -> KoopmanConfig:
    """Every field explicit: the config's defaults are not part of what these tests pin."""
    base = dict(input_dim=PROP_DIM, latent_dim=6, hidden=16, layers=1, pred_horizon=3, w_pred=0.5, exp_clip=2.0, identity=False)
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


def hand_terms(m: KoopmanModel, x: torch.Tensor, mask: torch.Tensor) -> dict[str, float]:
    """Each loss term as an explicit loop over windows, steps and horizons."""
    with torch.no_grad():
        z = m.encode(x)
        K = m.K.double()
        B, T, _ = x.shape
        H = min(m.cfg.pred_horizon, T - 1)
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
                    sums["koopman_lin"][0] += float((z[b, t + 1].double() - K @ z[b, t].double()).square().mean())
                    sums["koopman_lin"][1] += 1
                if t < T - H:
                    for h in range(1, H + 1):
                        if not mask[b, t : t + h + 1].all():
                            break
                        zh = torch.linalg.matrix_power(K, h) @ z[b, t].double()
                        lat_h[h] += float((z[b, t + h].double() - zh).square().mean())
                        st_h[h] += float((x[b, t + h] - m.decode(zh.float())).square().mean())
                        cnt_h[h] += 1
    out = {k: s / n for k, (s, n) in sums.items() if n}
    out["koopman_pred_latent"] = float(np.mean(lat_h[1:] / cnt_h[1:]))
    out["koopman_pred_state"] = float(np.mean(st_h[1:] / cnt_h[1:]))
    return out


@pytest.mark.parametrize("pad", [[0, 0, 0], [0, 2, 4]])
def test_loss_terms_equal_a_hand_computation_on_padded_windows(pad):
    m = model()
    b = make_batch(3, 7, (16, 16), seed=2, pad=pad)
    loss, terms, z = m.loss(b.prop, b.mask)
    assert z.shape == (3, 7, m.latent_dim)
    assert set(terms) == {"koopman_rec", "koopman_lin", "koopman_pred_latent", "koopman_pred_state"}
    assert all(torch.isfinite(v) for v in (loss, *terms.values()))
    hand = hand_terms(m, b.prop, b.mask)
    for k, v in hand.items():
        assert float(terms[k].detach()) == pytest.approx(v, rel=1e-4), k
    expected = hand["koopman_rec"] + hand["koopman_lin"] + 0.5 * (hand["koopman_pred_latent"] + hand["koopman_pred_state"])
    assert float(loss.detach()) == pytest.approx(expected, rel=1e-4)
    loss.backward()
    assert torch.isfinite(m.K.grad).all() and m.K.grad.abs().sum() > 0


def test_one_step_loss_only_without_a_horizon():
    m = model(pred_horizon=0)
    b = make_batch(2, 5, (16, 16), seed=1)
    loss, terms, _ = m.loss(b.prop, b.mask)
    assert set(terms) == {"koopman_rec", "koopman_lin"}
    torch.testing.assert_close(loss, terms["koopman_rec"] + terms["koopman_lin"])


def test_predict_error_is_the_k_step_decoded_mse():
    m = model()
    b = make_batch(3, 6, (16, 16), seed=4, pad=[0, 1, 3])
    err = m.predict_error(b.prop, b.mask, horizons=(1, 2, 5, 6, 10))
    assert sorted(err) == [1, 2, 5]  # horizons that do not fit in the window are skipped
    with torch.no_grad():
        z = m.encode(b.prop).double()
        for k, got in err.items():
            num, n = 0.0, 0
            Kk = torch.linalg.matrix_power(m.K.double(), k)
            for i in range(3):
                for t in range(6 - k):
                    if b.mask[i, t] and b.mask[i, t + k]:
                        pred = m.decode((Kk @ z[i, t]).float())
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
