"""Every world model implements one interface, and the encoder / transition split the student
freezes is exact: the transition layers are K, the GRU and the prior, nothing else."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
import torch

from dwmp_models.batch import ACTION_DIM, PROP_DIM
from dwmp_models.config import MODEL_KINDS, WorldModelConfig
from dwmp_models.factory import MODELS, build_world_model
from dwmp_models.world_model import SequenceWorldModel, WorldModel

SMALL = dict(latent_dim=4, deter_dim=16, hidden=16, channels=(4, 8), depth_shape=(16, 16))


def test_every_kind_is_built_and_implements_the_interface():
    assert set(MODELS) == set(MODEL_KINDS)
    for kind in MODEL_KINDS:
        m = build_world_model(WorldModelConfig(kind=kind, **SMALL))
        assert isinstance(m, WorldModel) and m.kind == kind and m.depth_shape == (16, 16)
        assert m.can_imagine == isinstance(m, SequenceWorldModel) == (kind != "vae")
        state = m.initial_state(3)
        x, new = m.encode_step(state, torch.randn(3, PROP_DIM), torch.rand(3, 16, 16), torch.randn(3, ACTION_DIM))
        assert x.shape == (3, m.feature_dim) and new.keys() == state.keys()


def test_the_base_cannot_be_instantiated_and_a_model_must_implement_every_method():
    with pytest.raises(TypeError):
        WorldModel(WorldModelConfig())

    class Partial(SequenceWorldModel):
        kind = "dwmp"

        def forward(self, batch):
            raise AssertionError

    with pytest.raises(TypeError, match="abstract"):
        Partial(WorldModelConfig())


@pytest.mark.parametrize("kind", MODEL_KINDS)
def test_encoder_and_transition_parameters_partition_the_model(kind):
    m = build_world_model(WorldModelConfig(kind=kind, **SMALL))
    enc, tr = {id(p) for p in m.encoder_parameters()}, {id(p) for p in m.transition_parameters()}
    assert not enc & tr and enc | tr == {id(p) for p in m.parameters()}
    names = {n for n, p in m.named_parameters() if id(p) in tr}
    if kind == "vae":
        assert not names
        return
    core = "visual.rssm" if kind == "dwmp" else "rssm"
    for part in ("inp", "gru", "prior_net"):
        assert any(n.startswith(f"{core}.{part}.") for n in names), part
    koopman = {"koopman.K", "koopman.S", "koopman.B"}  # K = S^-1 C(W) S, and B with control (the defaults)
    assert all(n.startswith(f"{core}.") and ".post_net." not in n for n in names - koopman)
    assert (names & koopman == koopman) == (kind == "dwmp")


def test_freezing_the_transition_keeps_it_while_the_encoders_adapt():
    torch.manual_seed(0)
    m = build_world_model(WorldModelConfig(kind="dwmp", **SMALL))
    for p in m.transition_parameters():
        p.requires_grad_(False)
    before = {n: p.detach().clone() for n, p in m.named_parameters()}
    opt = torch.optim.Adam(m.encoder_parameters(), lr=1e-2)
    state = m.initial_state(4)
    x, _ = m.encode_step(state, torch.randn(4, PROP_DIM), torch.rand(4, 16, 16))
    x.square().mean().backward()
    opt.step()
    moved = {n for n, p in m.named_parameters() if not torch.equal(p, before[n])}
    assert not moved & {"koopman.K", "koopman.S", "koopman.B"} and not any(".gru." in n or ".prior_net." in n for n in moved)
    assert any(n.startswith("koopman.phi") for n in moved) and any(n.startswith("visual.encoder") for n in moved)


def test_the_interface_module_imports_no_model():
    """The old world_model <-> dual / baselines import cycle stays gone."""
    code = "import sys, dwmp_models.world_model; print(sorted(m for m in sys.modules if m.startswith('dwmp_models')))"
    mods = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert "dwmp_models.dual" not in mods and "dwmp_models.baselines" not in mods and "dwmp_models.factory" not in mods


@pytest.mark.parametrize("kind", MODEL_KINDS)
def test_window_features_equal_streamed_encode_steps(kind, synthetic_batch):
    """What the student trains on offline (windows) is what it sees online (one step at a time)."""
    torch.manual_seed(0)
    b = synthetic_batch
    m = build_world_model(WorldModelConfig(kind=kind, **{**SMALL, "depth_shape": tuple(b.depth.shape[-2:])})).eval()
    xs = m.window_features(b)
    B, T = b.shape
    assert xs.shape == (B, T, m.feature_dim)
    state, prev = m.initial_state(B), torch.zeros_like(b.action[:, 0])
    with torch.no_grad():
        for t in range(T):
            x, state = m.encode_step(state, b.prop[:, t], b.depth[:, t], prev)
            prev = b.action[:, t]
            torch.testing.assert_close(x, xs[:, t], atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("kind", ["dwmp", "dreamer"])
def test_streaming_drift_compares_each_window_with_the_stream_at_the_same_steps(kind, normalizer):
    """The window that starts at the episode's first step is the stream itself: zero drift at every
    offset (an off-by-one between window and stream would show here); later windows start from the
    zero state and differ, most at their first step."""
    from factories import make_episode

    from dwmp_models.evaluate import streaming_drift
    from dwmp_models.imagination import episode_batch

    torch.manual_seed(0)
    ep = episode_batch(make_episode(30, seed=1), normalizer)
    m = build_world_model(WorldModelConfig(kind=kind, **{**SMALL, "depth_shape": tuple(ep.depth.shape[-2:])}))
    L = ep.shape[1]
    drift = streaming_drift(m, ep, window=8, stride=4)
    assert sorted(drift) == [0, 1, 2, 4]
    n = len(range(0, L - 8 + 1, 4))
    assert all(v.shape == (n,) and np.isfinite(v).all() for v in drift.values())
    assert all(v[0] < 1e-5 for v in drift.values())  # the stream itself, up to float rounding
    assert drift[0][1:].min() > 1e-3
