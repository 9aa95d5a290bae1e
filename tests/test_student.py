"""The student network: Eq. (policy_output)'s likelihood, the same features online and offline for
every representation, and nothing privileged in what it sees."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from factories import make_batch, make_episode, make_normalizer
from torch.distributions import Normal

from dwmp_data.episodes import depth_to_m
from dwmp_data.sim.env import Observation
from dwmp_data.sim.scenes import make_scene
from dwmp_data.spec import ACTION, PRIVILEGED, STATE
from dwmp_models.batch import ACTION_DIM
from dwmp_models.config import REPRESENTATION_MODEL, REPRESENTATIONS, StudentConfig, WorldModelConfig
from dwmp_models.factory import build_world_model
from dwmp_models.student import StudentBatchPolicy, StudentPolicy, build_student, network_inputs

SMALL = dict(latent_dim=4, deter_dim=16, hidden=16, channels=(4, 8), depth_shape=(16, 16))
CHANNELS = (4, 8)


def _student(representation: str, seed: int = 0):
    torch.manual_seed(seed)
    kind = REPRESENTATION_MODEL[representation]
    model = build_world_model(WorldModelConfig(kind=kind, **SMALL)) if kind else None
    return build_student(StudentConfig(representation=representation, hidden=32), model, CHANNELS, (16, 16)).eval()


def _observations(ep, privileged_seed: int | None = None) -> list[Observation]:
    """The episode's frames as live observations (depth back in metres), optionally with scrambled privileged data."""
    scene = make_scene("bar", "seen", 3)
    out = []
    rng = np.random.default_rng(privileged_seed)
    for t in range(len(ep)):
        priv = ep.privileged[t] if privileged_seed is None else rng.normal(size=PRIVILEGED.size).astype(np.float32)
        sc = scene if privileged_seed is None else make_scene("narrow", "unseen", int(rng.integers(1000)))
        out.append(Observation(ep.state[t], ep.target[t], depth_to_m(ep.depth_mm[t]), priv, sc, t / 50))
    return out


def test_nll_is_the_gaussian_negative_log_likelihood():
    s = _student("raw")
    x = torch.randn(3, 5, s.representation.feature_dim)
    a = torch.randn(3, 5, ACTION_DIM)
    mask = torch.ones(3, 5)
    mask[0, 3:] = 0
    mean, std = s.policy(x)
    want = -Normal(mean, std).log_prob(a).sum(-1)
    assert float(s.nll(x, a, mask)) == pytest.approx(float((want * mask).sum() / mask.sum()), rel=1e-5)
    assert (std >= s.cfg.min_std).all()


def test_beta_nll_pulls_every_mean_as_least_squares_does():
    """beta 1 per joint: the gradient on each joint's mean is (mean - a) whatever the std (plain NLL
    divides it by std^2, so the states the policy is unsure of teach its mean least); per step: the
    steps weigh alike, the joints as in plain NLL; beta 0 is the plain NLL."""
    s = _student("raw")
    x = torch.randn(4, 6, s.representation.feature_dim)
    a = torch.randn(4, 6, ACTION_DIM)
    mean, std = s.policy(x)
    grads = {}
    for beta, per in ((0.0, "joint"), (1.0, "joint"), (1.0, "step")):
        m = mean.detach().requires_grad_(True)
        s.policy = lambda _x, m=m: (m, std.detach())
        s.step_nll(x, a, beta, per).sum().backward()
        grads[beta, per] = m.grad
    del s.policy
    err, var = mean.detach() - a, std.detach().square()
    torch.testing.assert_close(grads[1.0, "joint"], err)
    torch.testing.assert_close(grads[0.0, "joint"], err / var)
    # per step: plain NLL's weighting of the joints within a step, times the step's geometric-mean variance
    torch.testing.assert_close(grads[1.0, "step"], err / var * var.log().mean(-1, keepdim=True).exp())
    assert torch.equal(s.step_nll(x, a), s.step_nll(x, a, 0.0))
    mask = torch.ones(4, 6)
    loss, nll, mse = s.bc_terms(x, a, mask, 1.0)
    assert float(nll) == pytest.approx(float(s.nll(x, a, mask)), rel=1e-6)  # logged as the plain NLL
    assert float(mse) == pytest.approx(float((mean - a).square().mean()), rel=1e-5)
    assert not nll.requires_grad and loss.requires_grad


@pytest.mark.parametrize("representation", REPRESENTATIONS)
def test_windowed_features_equal_the_online_steps(representation):
    """What the student is trained on (windows from the datasets) is what it acts on (one step at a time)."""
    s = _student(representation)
    b = make_batch(2, 12, depth_shape=(16, 16), seed=2, norm=make_normalizer(seed=1))
    rep = s.representation
    with torch.no_grad():
        xs = rep.windows(b)
        assert xs.shape == (2, 12, rep.feature_dim)
        state, prev = rep.initial_state(2), torch.zeros_like(b.action[:, 0])
        for t in range(12):
            x, state = rep.step(state, b.prop[:, t], b.depth[:, t], prev)
            prev = b.action[:, t]
            torch.testing.assert_close(x, xs[:, t], atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("representation,base", [("dreamer-prop", "dreamer"), ("dwmp-nokoopman", "dwmp")])
def test_proprioception_beside_a_world_models_features(representation, base):
    """dreamer-prop is the Dreamer baseline's [z, h] with the normalised proprioception in front;
    dwmp-nokoopman the dual model's z^vis with it in z^prop's place (the same weights underneath)."""
    with_prop, plain = _student(representation), _student(base)
    b = make_batch(2, 6, depth_shape=(16, 16), seed=2, norm=make_normalizer(seed=1))
    with torch.no_grad():
        x, ref = with_prop.representation.windows(b), plain.representation.windows(b)
    dropped = plain.representation.model.koopman.latent_dim if base == "dwmp" else 0
    assert x.shape[-1] == with_prop.representation.feature_dim == b.prop.shape[-1] + ref.shape[-1] - dropped
    torch.testing.assert_close(x[..., : b.prop.shape[-1]], b.prop)
    torch.testing.assert_close(x[..., b.prop.shape[-1] :], ref[..., dropped:])


def test_the_student_never_reads_privileged_information():
    """Scrambling the privileged vector and the scene record changes no action of any representation."""
    ep = make_episode(10, seed=4, depth_shape=(16, 16))
    norm = make_normalizer(seed=3)
    for representation in REPRESENTATIONS:
        runs = []
        for priv_seed in (None, 11):
            pol = StudentPolicy(_student(representation), norm)
            pol.reset(make_scene("ceil", "seen", 0), 0)
            runs.append(np.stack([pol.act(o) for o in _observations(ep, priv_seed)]))
        np.testing.assert_array_equal(runs[0], runs[1], err_msg=representation)
        assert runs[0].shape == (10, ACTION.size) and np.isfinite(runs[0]).all()
        assert np.ptp(runs[0], axis=0).max() > 1e-4  # the actions do depend on what it sees


def test_batched_slots_act_as_independent_students():
    """One batched call over slots at different points of their episodes equals each slot alone."""
    norm = make_normalizer(seed=3)
    eps = [make_episode(8, seed=s, depth_shape=(16, 16)) for s in (5, 6)]
    obs = [_observations(e) for e in eps]
    alone = []
    for o in obs:
        p = StudentBatchPolicy(_student("dwmp"), norm, 1)
        p.reset(0, None, 0)
        alone.append(np.concatenate([p.act([0], [x]) for x in o]))
    both = StudentBatchPolicy(_student("dwmp"), norm, 2)
    both.reset(0, None, 0)
    got = {0: [], 1: []}
    for t in range(8):
        if t == 2:
            both.reset(1, None, 0)  # slot 1 starts two steps later
        slots = [0] if t < 2 else [0, 1]
        acts = both.act(slots, [obs[s][t if s == 0 else t - 2] for s in slots])
        for s, a in zip(slots, acts):
            got[s].append(a)
    np.testing.assert_allclose(np.stack(got[0]), alone[0], atol=1e-5)
    np.testing.assert_allclose(np.stack(got[1]), alone[1][:6], atol=1e-5)


class _CountingSession:
    """An onnxruntime session that records the batch size of every call."""

    def __init__(self, session):
        self.session, self.batches = session, []

    def run(self, outputs, feed):
        self.batches.append(len(feed["depth"]))
        return self.session.run(outputs, feed)


@pytest.mark.parametrize("representation", REPRESENTATIONS)
def test_the_onnx_engine_acts_as_torch_does(representation):
    """Rollouts run the exported step in onnxruntime: over slots at different points of their
    episodes (recurrent state carried, a slot reset mid-way, a subset acting), with exploration
    noise, the same joint targets as torch. A camera frame held over several steps (as the env
    holds it) is embedded once."""
    import dataclasses

    norm = make_normalizer(seed=3)
    obs = [_observations(make_episode(8, seed=s, depth_shape=(16, 16))) for s in (5, 6, 7)]
    # the camera's frame held for 3 control steps (a copy: equal content is what counts)
    obs = [[dataclasses.replace(o, depth=ob[t - t % 3].depth.copy()) for t, o in enumerate(ob)] for ob in obs]
    student = _student(representation)
    runs = []
    for engine in ("torch", "onnx"):
        p = StudentBatchPolicy(student, norm, 3, explore_std=0.2, engine=engine)
        if engine == "onnx":
            p._embed_session = counting = _CountingSession(p._embed_session)
        for slot in range(3):
            p.reset(slot, None, slot)
        acts = []
        for t in range(8):
            if t == 4:
                p.reset(1, None, 9)
            slots = [0, 1, 2] if t % 3 else [0, 2]
            acts.append(p.act(slots, [obs[s][t] for s in slots]))
        runs.append(np.concatenate(acts))
    np.testing.assert_allclose(runs[1], runs[0], atol=1e-5)
    assert np.ptp(runs[0], axis=0).max() > 1e-3
    # 21 slot-steps act, on 3 + 3 + 2 distinct frames, plus slot 1's new episode at step 4 (frame 3 again)
    assert sum(counting.batches) == 9, counting.batches


def test_network_inputs_match_a_dataset_window():
    norm = make_normalizer(seed=1)
    ep = make_episode(6, seed=0, depth_shape=(16, 16))
    obs = _observations(ep)
    first = np.array([True] + [False] * 5)
    prop, depth, prev = network_inputs(obs, first, norm, (16, 16))
    from dwmp_models.batch import Batch, depth_unit

    w = {
        "observation.state": ep.state[None],
        "observation.target": ep.target[None],
        "observation.depth": ep.depth_mm[None],
        "action": ep.action[None],
        "next.reward": ep.reward[None],
    }
    b = Batch.from_windows(w, norm)
    np.testing.assert_array_equal(prop, b.prop[0].numpy())
    np.testing.assert_array_equal(depth, depth_unit(ep.depth_mm))
    np.testing.assert_allclose(prev[1:], norm.action(STATE.get(ep.state, "prev_action"))[1:])
    assert (prev[0] == 0).all()
