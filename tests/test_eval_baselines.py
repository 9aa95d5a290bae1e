"""The proprioception baselines beside the Koopman k-step errors (copy-last, DMD, DMDc), the
worst-episode reconstruction error and the invalid-depth masking of the evaluation metrics."""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
from factories import make_normalizer

from dwmp_data.features import ACTION_KEY, DEPTH_KEY, STATE_KEY, TARGET_KEY
from dwmp_data.sampler import FrameStore, WindowFilter
from dwmp_data.spec import ACTION, STATE
from dwmp_models.batch import PROP_DIM, Batch, Normalizer, depth_unit
from dwmp_models.checkpoint import load_checkpoint, save_checkpoint
from dwmp_models.config import EvalConfig, WorldModelConfig
from dwmp_models.evaluate import HORIZONS, evaluate, fixed_windows, masked_depth_mse
from dwmp_models.factory import build_world_model
from dwmp_models.layers import valid_depth
from dwmp_models.pretrain import PretrainConfig, pretrain
from dwmp_models.prop_baselines import LinearDynamics, copy_last_error, fit_baselines, moments, solve_ridge, training_episodes

SMALL = dict(latent_dim=4, deter_dim=32, hidden=32, channels=(4, 8, 8, 8))
EVAL = EvalConfig(context=4, horizon=8, windows=12, batch=5, val_fraction=0.5)


# ------------------------------------------------------------------ synthetic linear systems
def _linear_system(seed: int, control: bool, episodes: int = 60, length: int = 20):
    """A FrameStore over frames of a known x_{t+1} = A x_t (+ B u_t) + c in normalised units
    (identity normaliser), each episode restarted from its own random state."""
    rng = np.random.default_rng(seed)
    q, _ = np.linalg.qr(rng.normal(size=(PROP_DIM, PROP_DIM)))
    A = (q * rng.uniform(0.5, 0.95, PROP_DIM)) @ q.T  # stable, spectral radius <= 0.95
    B = rng.normal(0, 0.05, (PROP_DIM, ACTION.size)) if control else np.zeros((PROP_DIM, ACTION.size))
    c = rng.normal(0, 0.05, PROP_DIM)
    xs, us, rows = [], [], []
    for e in range(episodes):
        x = rng.normal(0, 1.0, PROP_DIM)
        u = rng.normal(0, 1.0, (length, ACTION.size))
        for t in range(length):
            xs.append(x)
            x = A @ x + B @ u[t] + c
        us.append(u)
        rows.append({"episode_index": e, "from": e * length, "to": (e + 1) * length, "length": length, "split": "seen"})
    x, u = np.asarray(xs, np.float32), np.concatenate(us).astype(np.float32)
    assert np.abs(x).max() < 10  # inside the normaliser's clip
    arrays = {STATE_KEY: x[:, : STATE.size], TARGET_KEY: x[:, STATE.size :], ACTION_KEY: u}
    return FrameStore(Path("synthetic"), arrays, rows, 50), (A, B, c)


def _windows(store: FrameStore, T: int = 20):
    """Every episode cut into windows of T steps, as (prop, action, mask) tensors."""
    norm = make_normalizer()
    starts = [s for r in store.episodes for s in range(r["from"], r["to"] - T + 1, T)]
    idx = np.asarray(starts)[:, None] + np.arange(T)
    prop = norm.prop(store.arrays[STATE_KEY][idx], store.arrays[TARGET_KEY][idx])
    action = norm.action(store.arrays[ACTION_KEY][idx])
    return torch.from_numpy(prop), torch.from_numpy(action), torch.ones(idx.shape)


@pytest.mark.parametrize("control", [False, True])
def test_dmd_recovers_a_known_linear_system(control):
    store, (A, B, c) = _linear_system(seed=1, control=control)
    lin = LinearDynamics.fit(store, store.episodes, make_normalizer(), control=control)
    assert lin.pairs == sum(r["to"] - r["from"] - 1 for r in store.episodes)  # never across episodes
    assert (lin.B is not None) == control
    exact = LinearDynamics.fit(store, store.episodes, make_normalizer(), control=control, ridge=0.0)
    for fit, atol in ((lin, 1e-3), (exact, 1e-6)):  # the tiny default ridge biases the parameters by ~1e-4
        assert np.allclose(fit.A, A, atol=atol) and np.allclose(fit.c, c, atol=atol)
        if control:
            assert np.allclose(fit.B, B, atol=atol)
    prop, action, mask = _windows(store)
    err = lin.predict_error(prop, action, mask, HORIZONS)
    assert set(err) == set(HORIZONS)
    assert max(err.values()) < 1e-8, err
    copy = copy_last_error(prop, mask, HORIZONS)
    assert min(copy.values()) > 1e-3, copy  # the data does move


def test_dmd_without_control_cannot_explain_the_actions_dmdc_can():
    store, _ = _linear_system(seed=2, control=True)
    fitted = fit_baselines(store, store.episodes, make_normalizer())
    prop, action, mask = _windows(store)
    dmd, dmdc = (fitted[k].predict_error(prop, action, mask, (1, 4)) for k in ("dmd", "dmdc"))
    assert dmdc[1] < 1e-8 and dmd[1] > 1e-4, (dmd, dmdc)


def test_moments_are_chunk_independent_and_stay_inside_episodes():
    store, _ = _linear_system(seed=3, control=True, episodes=3, length=17)
    norm = make_normalizer()
    G, C, n = moments(store, store.episodes, norm)
    G7, C7, n7 = moments(store, store.episodes, norm, chunk=7)  # chunk edges inside episodes
    assert n == n7 == 3 * 16
    assert np.allclose(G, G7) and np.allclose(C, C7)
    # the same sums by hand, pair by pair
    x = np.concatenate([store.arrays[STATE_KEY], store.arrays[TARGET_KEY]], 1).astype(np.float64)
    u = store.arrays[ACTION_KEY].astype(np.float64)
    pairs = [t for r in store.episodes for t in range(r["from"], r["to"] - 1)]
    z = np.concatenate([x[pairs], u[pairs], np.ones((len(pairs), 1))], 1)
    assert np.allclose(G, z.T @ z) and np.allclose(C, z.T @ x[np.asarray(pairs) + 1])


def test_solve_ridge_is_least_squares_and_survives_a_constant_slot():
    rng = np.random.default_rng(0)
    z = np.concatenate([rng.normal(size=(200, 5)), np.full((200, 1), 3.0), np.ones((200, 1))], 1)  # slot 5 constant
    W_true = rng.normal(size=(7, 4))
    y = z @ W_true
    W = solve_ridge(z.T @ z, z.T @ y)
    assert np.isfinite(W).all()
    assert np.allclose(z @ W, y, atol=1e-4)  # the fit is exact even where W itself is not identifiable


def test_predictors_skip_masked_anchors_and_horizons_past_the_window():
    store, _ = _linear_system(seed=4, control=True)
    lin = LinearDynamics.fit(store, store.episodes, make_normalizer(), control=True)
    prop, action, mask = _windows(store, T=20)
    prop, mask = prop.clone(), mask.clone()
    prop[0, 15:] = 100.0  # padded steps: garbage that must not count
    mask[0, 15:] = 0.0
    err = lin.predict_error(prop, action, mask, (1, 8, 16, 20, 32))
    assert set(err) == {1, 8, 16} and max(err.values()) < 1e-8, err


def test_copy_last_is_zero_on_a_constant_sequence_and_k2v2_on_a_ramp():
    const = torch.full((3, 20, PROP_DIM), 0.7)
    mask = torch.ones(3, 20)
    assert all(v == 0.0 for v in copy_last_error(const, mask, HORIZONS).values())
    v = torch.linspace(-0.1, 0.1, PROP_DIM)
    ramp = (torch.arange(20.0)[None, :, None] * v).expand(3, 20, PROP_DIM)
    err = copy_last_error(ramp, mask, HORIZONS)
    for k in HORIZONS:
        assert err[k] == pytest.approx(k**2 * float(v.square().mean()), rel=1e-5)


# ------------------------------------------------------------------ depth masking
def test_masked_depth_mse_ignores_invalid_pixels():
    g = torch.Generator().manual_seed(0)
    truth = torch.rand(2, 3, 8, 8, generator=g) * 0.9 + 0.05
    pred = torch.rand(2, 3, 8, 8, generator=g)
    drop = torch.rand(2, 3, 8, 8, generator=g) < 0.3
    truth[drop] = 0.0
    assert torch.equal(valid_depth(truth), (~drop).float())
    by_hand = float(((pred - truth).square()[~drop]).mean())
    assert float(masked_depth_mse(pred, truth)) == pytest.approx(by_hand, rel=1e-6)
    poked = pred.clone()
    poked[drop] = 5.0  # whatever is predicted where the sensor saw nothing does not count
    assert float(masked_depth_mse(poked, truth)) == pytest.approx(by_hand, rel=1e-6)
    assert float((poked - truth).square().mean()) > 2 * by_hand  # the unmasked mean would
    per_step = masked_depth_mse(pred, truth, (0, 2, 3))
    for s in range(3):
        m = ~drop[:, s]
        assert float(per_step[s]) == pytest.approx(float((pred[:, s] - truth[:, s]).square()[m].mean()), rel=1e-6)
    assert float(masked_depth_mse(pred, torch.zeros_like(truth))) == 0.0


# ------------------------------------------------------------------ evaluate() on real collected data
@pytest.fixture(scope="module")
def store(tiny_dataset):
    return FrameStore.open(tiny_dataset)


@pytest.fixture(scope="module")
def model_and_norm(store):
    torch.manual_seed(0)
    norm = Normalizer.fit(store, training_episodes(store, EVAL.val_fraction))
    return build_world_model(WorldModelConfig(kind="dwmp", **SMALL)).eval(), norm


def test_evaluate_reports_the_baselines_beside_koopman(store, model_and_norm):
    model, norm = model_and_norm
    cfg = replace(EVAL, part="train", windows=10_000, batch=128)  # every training window (828), in few batches
    res = evaluate(model, store, norm, cfg)
    hs = [k for k in HORIZONS if k <= cfg.horizon]
    for m in res.values():
        for k in hs:
            for name in ("koopman", "dmd", "dmdc", "copy_last_prop"):
                assert np.isfinite(m[f"{name}_mse@{k}"]), (name, k)
        assert np.isfinite(m["depth_mse_max"]) and m["depth_mse_max"] >= m["depth_mse"]
        assert m["depth_mse_max_episode"] in {r["episode_index"] for r in store.episodes}
    m = res["all"]
    print({k: round(v, 5) for k, v in m.items() if "prop_mse@" in k or "dmd" in k})
    # on its own training windows, least squares beats copying (A = I, c = 0 is one of its
    # candidates), and the actions only add information
    assert m["dmdc_mse@1"] < m["dmd_mse@1"] < m["copy_last_prop_mse@1"]
    assert m["dmd_mse@1"] < m["copy_last_prop_mse@8"]
    # one fit per call, on the train part: the same numbers as a fit passed in (on fewer windows)
    few = replace(cfg, windows=24)
    fitted = fit_baselines(store, training_episodes(store, cfg.val_fraction), norm)
    own, again = (evaluate(model, store, norm, few, baselines=b)["all"] for b in (None, fitted))
    assert all(again[f"{n}_mse@{k}"] == own[f"{n}_mse@{k}"] for n in ("dmd", "dmdc") for k in hs)
    none = evaluate(model, store, norm, few, baselines={})["all"]
    assert not any(k.startswith("dmd") for k in none) and "copy_last_prop_mse@1" in none


def test_depth_metrics_skip_zero_pixels_and_max_is_the_worst_episode(store, model_and_norm):
    model, norm = model_and_norm
    depth = np.array(store.arrays[DEPTH_KEY])
    rng = np.random.default_rng(0)
    depth[rng.random(depth.shape) < 0.2] = 0  # sensor dropouts in a fifth of the pixels
    depth[:, :, :8] = 0  # and a dead band
    holed = FrameStore(store.path, {**store.arrays, DEPTH_KEY: depth}, store.episodes, store.fps)
    cfg = replace(EVAL, part="all", windows=9)
    m = evaluate(model, holed, norm, cfg, baselines={})["all"]

    s = fixed_windows(holed, cfg, WindowFilter())
    ids = np.unique(np.linspace(0, len(s) - 1, cfg.windows).round().astype(int))
    w = s.windows(ids)
    b = Batch.from_windows(w, norm)
    with torch.no_grad():
        rec = model.reconstruct(b)["depth"].numpy()
    truth = depth_unit(w[DEPTH_KEY])
    valid = truth > 0
    err = (rec - truth) ** 2
    assert m["depth_mse"] == pytest.approx(float(err[valid].mean()), rel=1e-5)
    assert m["depth_mse"] != pytest.approx(float(err.mean()), rel=1e-2)  # what counting the holes would give
    ep_of = {r["episode_index"]: (r["from"], r["to"]) for r in holed.episodes}
    per_ep = {}
    for i, start in enumerate(w["index"][:, 0]):
        ep = next(e for e, (a, z) in ep_of.items() if a <= start < z)
        se, n = per_ep.get(ep, (0.0, 0))
        per_ep[ep] = (se + float(err[i][valid[i]].sum()), n + int(valid[i].sum()))
    worst = max(per_ep, key=lambda e: per_ep[e][0] / per_ep[e][1])
    assert m["depth_mse_max_episode"] == worst
    assert m["depth_mse_max"] == pytest.approx(per_ep[worst][0] / per_ep[worst][1], rel=1e-5)
    c = cfg.context
    for k in (1, cfg.horizon):
        t, last = truth[:, c + k - 1], truth[:, c - 1]
        v = t > 0
        assert m[f"copy_last_mse@{k}"] == pytest.approx(float(((last - t) ** 2)[v].mean()), rel=1e-5)


# ------------------------------------------------------------------ eval-wm
def _cli(*args):
    return subprocess.run([sys.executable, "-m", "cli.main", *map(str, args)], capture_output=True, text=True, timeout=600)


def test_eval_wm_reports_the_baselines_fitted_on_the_training_episodes(tiny_dataset, store, tmp_path):
    run = tmp_path / "run"
    train = PretrainConfig(steps=2, batch=4, seq_len=12, val_every=2, ckpt_every=2, log_every=1, val_fraction=0.5)
    pretrain(tiny_dataset, run, WorldModelConfig(kind="dwmp", **SMALL), train, EVAL, log=lambda *_: None)
    val = json.loads((run / "val.jsonl").read_text().splitlines()[-1])
    assert "dmdc_mse@1" in val["all"] and "depth_mse_max" in val["all"]  # pretrain's validation too

    r = _cli("eval-wm", "--checkpoint", run, "--dataset", tiny_dataset, "--windows", 6, "--json", tmp_path / "m.json")
    assert r.returncode == 0, r.stderr[-2000:]
    print(r.stdout)
    res = json.loads((tmp_path / "m.json").read_text())
    for key in ("dmd_mse@1", "dmdc_mse@16", "copy_last_prop_mse@16", "koopman_mse@16", "depth_mse_max"):
        assert all(np.isfinite(g[key]) for g in res["groups"].values()), key
    fit = res["baselines_fit"]
    assert fit["source"] == "checkpoint training episodes"
    assert fit["episodes"] == len(training_episodes(store, 0.5))
    for col in ("koopman", "dmd", "dmdc", "copy-last", "depth_mse_max", "windowed vs streamed"):
        assert col in r.stdout, col
    drift = res["stream_drift"]  # windows of the run's 12 steps over the evaluated episodes
    assert drift["window"] == 12 and drift["windows"] >= 1 and all(np.isfinite(v["median"]) for v in drift["offsets"].values())

    # the training dataset gone from its recorded path: fitted on the evaluated data, with a note
    ck = load_checkpoint(run)
    ck["dataset"] = {**ck["dataset"], "path": str(tmp_path / "moved")}
    save_checkpoint(tmp_path / "moved.pt", ck)
    r = _cli(
        "eval-wm", "--checkpoint", tmp_path / "moved.pt", "--dataset", tiny_dataset, "--windows", 6, "--json", tmp_path / "f.json"
    )
    assert r.returncode == 0, r.stderr[-2000:]
    note = " ".join(r.stderr.split())  # rich wraps long lines
    assert "is not here: DMD baselines fitted on the train part" in note, note
    moved = json.loads((tmp_path / "f.json").read_text())
    assert moved["baselines_fit"]["source"] == "evaluated dataset, train part"
    # here the evaluated dataset is the training one: the same fit, the same numbers
    assert moved["groups"]["all"]["dmd_mse@4"] == pytest.approx(res["groups"]["all"]["dmd_mse@4"], rel=1e-6)

    r = _cli("eval-wm", "--help")
    assert r.returncode == 0 and "DMD" in r.stdout
