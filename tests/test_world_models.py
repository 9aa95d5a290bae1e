"""World models on real collected windows: shapes, finite losses, open-loop imagination,
overfitting, checkpoints, resume, DDP and the commands' errors."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from dwmp_data.provenance import code_identity
from dwmp_data.sampler import FrameStore, WindowSampler
from dwmp_models.batch import PROP_DIM, WINDOW_KEYS, Batch, Normalizer
from dwmp_models.checkpoint import CheckpointError, load_checkpoint, load_world_model, save_checkpoint
from dwmp_models.config import MODEL_KINDS, WorldModelConfig
from dwmp_models.evaluate import EvalConfig
from dwmp_models.factory import build_world_model
from dwmp_models.pretrain import PretrainConfig, pretrain

SMALL = dict(latent_dim=4, deter_dim=32, hidden=32, channels=(4, 8, 8, 8))
SMALL_ARGS = ("--latent-dim", 4, "--deter-dim", 32, "--hidden", 32, "--channels", "4,8,8,8")  # SMALL as options
TRAIN = dict(batch=4, seq_len=12, val_every=3, ckpt_every=3, log_every=1, val_fraction=0.5)
EVAL = EvalConfig(context=4, horizon=8, windows=4, val_fraction=0.5)


@pytest.fixture(scope="module")
def store(tiny_dataset):
    return FrameStore.open(tiny_dataset)


@pytest.fixture(scope="module")
def windows(store):
    s = WindowSampler(store, seq_len=12, keys=WINDOW_KEYS, part="all", seed=0)
    return s, Normalizer.fit(store, s.episodes)


def test_normalizer_standardises_real_proprioception(windows):
    s, norm = windows
    b = Batch.from_windows(s.sample(64), norm)
    assert b.prop.shape == (64, 12, PROP_DIM) and b.depth.shape == (64, 12, 64, 64)
    assert abs(float(b.prop.mean())) < 0.3 and 0.3 < float(b.prop.std()) < 1.5
    assert float(b.depth.min()) >= 0.0 and float(b.depth.max()) <= 1.0


@pytest.mark.parametrize("kind", MODEL_KINDS)
def test_every_model_trains_on_real_windows_and_encodes_step_by_step(kind, windows):
    torch.manual_seed(0)
    s, norm = windows
    model = build_world_model(WorldModelConfig(kind=kind, **SMALL))
    b = Batch.from_windows(s.sample(4), norm)
    loss, terms = model(b)
    assert torch.isfinite(loss) and all(torch.isfinite(v) for v in terms.values())
    loss.backward()
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in model.parameters() if p.requires_grad)
    rec = model.reconstruct(b)
    assert rec["depth"].shape == b.depth.shape
    st = model.initial_state(4)
    for t in range(3):
        x, st = model.encode_step(st, b.prop[:, t], b.depth[:, t], b.action[:, t - 1] if t else torch.zeros_like(b.action[:, 0]))
    assert x.shape == (4, model.feature_dim) and torch.isfinite(x).all()
    with pytest.raises(AssertionError):
        model.encode_step(model.initial_state(4), b.prop[:, 0, :10], b.depth[:, 0], b.action[:, 0])


@pytest.mark.parametrize("kind", ["dwmp", "dreamer"])
def test_imagination_is_open_loop(kind, windows):
    """Observations after the context cannot change what the model imagines."""
    torch.manual_seed(0)
    s, norm = windows
    model = build_world_model(WorldModelConfig(kind=kind, **SMALL)).eval()
    b = Batch.from_windows(s.sample(3), norm)
    im = model.imagine(b, context=4, horizon=8)
    assert im["depth"].shape == (3, 8, 64, 64) and im["prop"].shape == (3, 8, PROP_DIM)
    poked = Batch(b.prop.clone(), b.depth.clone(), b.action, b.reward, b.mask)
    poked.prop[:, 4:] += 5.0
    poked.depth[:, 4:] = 1.0 - poked.depth[:, 4:]
    im2 = model.imagine(poked, context=4, horizon=8)
    assert torch.equal(im["depth"], im2["depth"]) and torch.equal(im["prop"], im2["prop"])
    poked.depth[:, 3] = 0.0  # ...while the context does
    assert not torch.equal(model.imagine(poked, context=4, horizon=8)["depth"], im["depth"])


def test_depth_dreamer_overfits_a_tiny_depth_dataset(windows):
    torch.manual_seed(0)
    s, norm = windows
    b = Batch.from_windows(s.windows(np.arange(0, len(s), len(s) // 4)[:4]), norm)
    model = build_world_model(WorldModelConfig(kind="dwmp", **SMALL))
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    first = None
    for _ in range(150):
        _, terms = model(b)
        opt.zero_grad()
        terms["loss"].backward()
        opt.step()
        first = first or float(terms["depth_mse"].detach())
    final = float((model.reconstruct(b)["depth"] - b.depth).square().mean())
    print(f"depth MSE {first:.4f} -> {final:.4f}")
    assert final < 0.15 * first, f"depth MSE {first:.4f} -> {final:.4f}"


def test_dreamer_baseline_learns_real_windows(windows):
    """The DreamerV3-style baseline (categorical latents, symlog) trains on real windows: finite terms,
    categorical latents, and its loss falls on a fixed batch within a few dozen steps (~390 -> ~90 here)."""
    torch.manual_seed(0)
    s, norm = windows
    b = Batch.from_windows(s.windows(np.arange(0, len(s), len(s) // 4)[:4]), norm)
    model = build_world_model(WorldModelConfig(kind="dreamer", **SMALL))
    assert model.feature_dim == 4 * model.cfg.dreamer_classes + 32
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    losses = []
    for _ in range(50):
        loss, terms = model(b)
        assert all(torch.isfinite(v) for v in terms.values()), terms
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    first, last = np.mean(losses[:5]), np.mean(losses[-5:])
    print(f"dreamer loss {first:.1f} -> {last:.1f}")
    assert last < 0.4 * first, losses
    probs = model.posterior(b)["s"].reshape(*b.shape, 4, -1)  # the posterior's probabilities, unimixed
    torch.testing.assert_close(probs.sum(-1), torch.ones(b.shape + (4,)))
    assert float(probs.min()) >= 0.01 / probs.shape[-1] * (1 - 1e-5) and float(probs.max()) > 0.5


def _run(dataset, out, steps, resume=False, kind="dwmp", **over):
    cfg = PretrainConfig(steps=steps, **{**TRAIN, **over})
    return pretrain(dataset, out, WorldModelConfig(kind=kind, **SMALL), cfg, EVAL, resume=resume, log=lambda *_: None)


def test_resume_reproduces_an_uninterrupted_run(tiny_dataset, tmp_path):
    seen = {"splits": ("seen",)}  # a tuple setting must compare equal to the list the checkpoint stores
    _run(tiny_dataset, tmp_path / "straight", 6, **seen)
    _run(tiny_dataset, tmp_path / "split", 3, **seen)
    summary = _run(tiny_dataset, tmp_path / "split", 6, resume=True, **seen)
    assert summary["step"] == 6
    a, b = load_checkpoint(tmp_path / "straight"), load_checkpoint(tmp_path / "split")
    assert a["step"] == b["step"] == 6
    for k in a["model"]:
        assert torch.equal(a["model"][k], b["model"][k]), k
    rows = (tmp_path / "split" / "metrics.csv").read_text().splitlines()
    assert [r.split(",")[0] for r in rows[1:]] == [str(i) for i in range(1, 7)]
    # the run records the code of each (re)start (dwmp_data.provenance)
    assert [c["from"] for c in b["code"]] == [0, 3] and summary["code"] == b["code"]
    assert b["code"][0] == {"from": 0, **code_identity()}
    val = (tmp_path / "split" / "val.jsonl").read_text()
    assert '"seen"' in val and "koopman_mse@1" in val


def test_checkpoint_round_trip_and_refusals(tiny_dataset, tmp_path):
    run = tmp_path / "run"
    _run(tiny_dataset, run, 3)
    model, norm, ck = load_world_model(run)
    fresh = build_world_model(WorldModelConfig.from_dict(ck["model_config"]))
    fresh.load_state_dict(ck["model"])
    s = WindowSampler(FrameStore.open(tiny_dataset), seq_len=12, keys=WINDOW_KEYS, part="all", seed=1)
    b = Batch.from_windows(s.sample(2), norm)
    assert torch.equal(model.reconstruct(b)["depth"], fresh.eval().reconstruct(b)["depth"])
    with pytest.raises(FileExistsError, match="--resume"):
        _run(tiny_dataset, run, 6)
    with pytest.raises(CheckpointError, match="model settings differ"):
        pretrain(tiny_dataset, run, WorldModelConfig(latent_dim=5), PretrainConfig(steps=6, **TRAIN), resume=True, log=print)
    with pytest.raises(CheckpointError, match="training settings differ"):
        _run(tiny_dataset, run, 6, resume=True, lr=1e-2)
    bad = dict(ck, wire="0000")
    save_checkpoint(tmp_path / "wire.pt", bad)
    with pytest.raises(CheckpointError, match="wire format"):
        load_world_model(tmp_path / "wire.pt")
    # Checkpoints of before the categorical Dreamer lack ``dreamer_classes``: a dwmp one still loads, a
    # dreamer one (Gaussian weights) is refused with a sentence, by eval-wm and by --resume alike.
    before = {k: v for k, v in ck["model_config"].items() if k != "dreamer_classes"}
    save_checkpoint(tmp_path / "old_dwmp.pt", dict(ck, model_config=before))
    assert load_world_model(tmp_path / "old_dwmp.pt")[0].cfg.dreamer_classes == 16
    save_checkpoint(tmp_path / "old_dreamer" / "last.pt", dict(ck, model_config={**before, "kind": "dreamer"}))
    with pytest.raises(CheckpointError, match=r"older dwmp .* retrain it with `dwmp pretrain --model dreamer`"):
        load_world_model(tmp_path / "old_dreamer")
    with pytest.raises(CheckpointError, match=r"older dwmp"):
        _run(tiny_dataset, tmp_path / "old_dreamer", 6, resume=True, kind="dreamer")
    data = (run / "last.pt").read_bytes()
    (tmp_path / "cut.pt").write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="damaged"):
        load_world_model(tmp_path / "cut.pt")


def _cli(*args, **kw):
    return subprocess.run([sys.executable, "-m", "cli.main", *map(str, args)], capture_output=True, text=True, timeout=600, **kw)


def test_pretrain_and_eval_wm_commands(tiny_dataset, tmp_path):
    out = tmp_path / "run"
    small = [*SMALL_ARGS, "--batch", 4, "--seq-len", 12, "--val-windows", 4]
    r = _cli("pretrain", "--dataset", tiny_dataset, "--out", out, "--model", "dreamer", "--steps", 2, *small)
    assert r.returncode == 0, r.stderr[-2000:]
    r = _cli("eval-wm", "--checkpoint", out, "--dataset", tiny_dataset, "--windows", 4, "--json", tmp_path / "m.json")
    assert r.returncode == 0, r.stderr[-2000:]
    assert "openloop_mse@16" in (tmp_path / "m.json").read_text()
    r = _cli("pretrain", "--dataset", tiny_dataset, "--out", tmp_path / "x", "--model", "transformer")
    assert r.returncode == 2 and "unknown model" in r.stderr
    r = _cli("eval-wm", "--checkpoint", tmp_path / "nothing", "--dataset", tiny_dataset)
    assert r.returncode == 2 and "no checkpoint" in r.stderr
    r = _cli("pretrain", "--dataset", tmp_path / "nodata", "--out", tmp_path / "y")
    assert r.returncode == 2 and "not a LeRobot dataset" in r.stderr
    assert not (tmp_path / "x").exists() and not (tmp_path / "y").exists()


def test_ddp_under_torchrun_with_two_cpu_processes(tiny_dataset, tmp_path):
    out = tmp_path / "ddp"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cmd = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--standalone",
        "--nproc-per-node",
        "2",
        "-m",
        "cli.main",
        "pretrain",
        "--dataset",
        str(tiny_dataset),
        "--out",
        str(out),
        "--steps",
        "3",
        "--latent-dim",
        "4",
        "--deter-dim",
        "32",
        "--hidden",
        "32",
        "--channels",
        "4,8,8,8",
        "--batch",
        "2",
        "--seq-len",
        "8",
        "--val-windows",
        "2",
    ]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=600, env=env, cwd=Path(__file__).parents[1])
    assert r.returncode == 0, r.stderr[-3000:]
    ck = load_checkpoint(out)
    assert ck["step"] == 3 and len(ck["rng"]) == 2
    assert ck["rng"][0]["numpy"] != ck["rng"][1]["numpy"]  # each rank drew its own windows


@pytest.mark.slow
def test_open_loop_imagination_beats_copying_the_last_frame(tmp_path, g1_assets):
    """On held-out windows of real collected episodes, the prior's open-loop depth prediction is
    closer to the truth than repeating the last observed frame (several minutes: marked slow)."""
    from conftest import collect_tiny

    from dwmp_models.evaluate import evaluate

    path = tmp_path / "local" / "tiny"
    collect_tiny(path, workers=2, episodes=20)
    run = tmp_path / "run"
    cfg = PretrainConfig(steps=300, batch=16, seq_len=32, lr=1e-3, val_every=300, ckpt_every=300)
    pretrain(path, run, WorldModelConfig(kind="dwmp", latent_dim=8), cfg, log=lambda *_: None)
    model, norm, _ = load_world_model(run)
    res = evaluate(model, FrameStore.open(path), norm, EvalConfig(context=8, horizon=16, windows=64, part="val"))["all"]
    for k in (8, 16):
        assert res[f"openloop_mse@{k}"] < res[f"copy_last_mse@{k}"], res


def test_ctrl_c_checkpoints_at_a_step_boundary_and_resume_finishes(tiny_dataset, tmp_path):
    import signal
    import time

    out = tmp_path / "run"
    args = [
        "pretrain",
        "--dataset",
        tiny_dataset,
        "--out",
        out,
        "--steps",
        400,
        *SMALL_ARGS,
        *("--batch", 2, "--seq-len", 8, "--log-every", 1, "--ckpt-every", 5, "--val-every", 1000, "--val-windows", 2),
    ]
    proc = subprocess.Popen(
        [sys.executable, "-m", "cli.main", *map(str, args)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    t0 = time.time()
    while not (out / "metrics.csv").exists() or len((out / "metrics.csv").read_text().splitlines()) < 12:
        assert proc.poll() is None and time.time() - t0 < 300, proc.communicate()[1][-2000:]
        time.sleep(0.1)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err[-2000:]
    assert "--resume" in err
    step = load_checkpoint(out)["step"]
    assert 11 <= step < 400  # the step it stopped at, not the last multiple of --ckpt-every
    r = _cli(*[a if a != 400 else 14 + step for a in args], "--resume")
    assert r.returncode == 0, r.stderr[-2000:]
    assert load_checkpoint(out)["step"] == 14 + step


@pytest.mark.parametrize("content", [b"", b"abc", b"PK\x03\x04" + b"\x00" * 26, b"\x80\x02}q\x00."])
def test_damaged_checkpoint_files_are_one_clear_error(content, tmp_path):
    """Issue 14: an empty last.pt, a 3-byte file, a torn zip, a bare pickle: CheckpointError, never IndexError/KeyError."""
    f = tmp_path / "last.pt"
    f.write_bytes(content)
    with pytest.raises(CheckpointError, match=r"is empty, not a checkpoint|is damaged or not a checkpoint|is not a dwmp"):
        load_checkpoint(f)
    with pytest.raises(CheckpointError):
        load_checkpoint(tmp_path)  # the run directory holding it


def test_a_failed_save_leaves_no_partial_file_and_keeps_the_old_checkpoint(tmp_path, monkeypatch):
    """Issue 14 item 6: a save on a full disk left .last.pt.<pid>.tmp behind (keeping the disk full)."""
    import errno

    import torch

    f = tmp_path / "last.pt"
    save_checkpoint(f, {"format": "old"})
    real_save = torch.save

    def full_disk(obj, fh, *a, **k):
        real_save(obj, fh, *a, **k)  # some bytes reach the file, then the disk is full
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(torch, "save", full_disk)
    with pytest.raises(CheckpointError, match=r"No space left on device.*previous checkpoint is kept"):
        save_checkpoint(f, {"format": "new"})
    assert sorted(p.name for p in tmp_path.iterdir()) == ["last.pt"]
    monkeypatch.undo()
    assert torch.load(f, weights_only=True) == {"format": "old"}
