"""The Koopman model learns a system whose finite Koopman embedding is known exactly.

Slow-manifold system (Lusch et al. 2018, Brunton et al. 2016): x' = mu x, y' = lam (y - x^2).
In the observables (x, y, x^2) it is linear, w' = A w with A = [[mu, 0, 0], [0, lam, -lam],
[0, 0, 2 mu]], so the sampled system's Koopman operator has eigenvalues exp(dt mu),
exp(dt lam), exp(2 dt mu) and trajectories are exact: w_t = expm(A dt t) w_0.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from dwmp_models.koopman import KoopmanConfig, KoopmanModel, ObservationFunctionLayer

MU, LAM, DT = -0.1, -1.0, 0.1
STEPS = 1000
TRUE_EIGS = np.sort(np.exp(DT * np.array([MU, LAM, 2 * MU])))


def trajectories(n: int, T: int, gen: torch.Generator) -> torch.Tensor:
    A = torch.tensor([[MU, 0, 0], [0, LAM, -LAM], [0, 0, 2 * MU]], dtype=torch.float64)
    step = torch.linalg.matrix_exp(A * DT)
    xy = torch.rand(n, 2, generator=gen, dtype=torch.float64) * 2 - 1
    w = torch.stack([xy[:, 0], xy[:, 1], xy[:, 0] ** 2], -1)
    out = [w]
    for _ in range(T - 1):
        out.append(out[-1] @ step.T)
    return torch.stack(out, 1)[..., :2].float()  # observe (x, y) only


@pytest.fixture(scope="module", params=["paper", "stable"])
def trained(request):
    """The paper's plain loss, and K = S^-1 C S with ||C|| <= 1 (dwmp's default parametrisation).

    Not here: the scale-invariant latent terms, which on this system learn the x^2 mode as a second
    x mode (|eigenvalues| 0.902 / 0.990 / 0.991 against 0.905 / 0.980 / 0.990) while on the robot's
    data they cost nothing measurable and stop the latent's collapse (benchmarks/RESULTS.md)."""
    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(0)
    extra = {"stable": True} if request.param == "stable" else {}
    model = KoopmanModel(
        KoopmanConfig(input_dim=2, latent_dim=3, hidden=64, layers=2, pred_horizon=16, w_pred=1.0, exp_clip=4.0, **extra)
    )
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, STEPS)
    for _ in range(STEPS):
        x = trajectories(64, 20, gen)
        loss, _, _ = model.loss(x, torch.ones(x.shape[:2]))
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
    return model


def test_learned_K_has_the_true_eigenvalues(trained):
    sp = trained.spectrum()
    eigs = np.sort(np.abs(np.array(sp["real"]) + 1j * np.array(sp["imag"])))
    assert np.allclose(np.array(sp["imag"]), 0, atol=0.01), sp
    print("learned", eigs, "true", TRUE_EIGS)
    assert np.allclose(eigs, TRUE_EIGS, atol=0.005), f"learned {eigs}, true {TRUE_EIGS}"
    assert sp["spectral_radius"] < 1.0


def test_predicts_50_steps_ahead(trained):
    x = trajectories(64, 51, torch.Generator().manual_seed(123))
    with torch.no_grad():
        pred = trained.decode(trained.advance(trained.encode(x[:, 0]), 50))
    err = (pred - x[:, 50]).abs().max().item()
    print("50-step max abs error", err)
    assert err < 0.05, f"max abs error 50 steps ahead {err:.4f} (signal range ~1)"
    # and the linear model is not just decaying to zero: the truth at t=50 is far from it
    assert x[:, 50].abs().max() > 0.4


def test_observation_function_layer_is_safe_and_shaped():
    layer = ObservationFunctionLayer(exp_clip=4.0)
    x = torch.tensor([[0.0, 50.0, -1e4]], requires_grad=True)
    y = layer(x)
    assert y.shape == (1, 9)
    assert torch.isfinite(y).all() and float(y[0, 7]) == pytest.approx(np.exp(4.0), rel=1e-6)
    y.sum().backward()
    assert torch.isfinite(x.grad).all()
    with pytest.raises(AssertionError, match="Koopman input"):
        KoopmanModel(
            KoopmanConfig(input_dim=3, latent_dim=2, hidden=256, layers=2, pred_horizon=8, w_pred=1.0, exp_clip=4.0)
        ).encode(torch.zeros(4, 5))
