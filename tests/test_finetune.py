"""Algorithm 1 end to end on tiny real data: rollouts in the real simulator labelled by the teacher,
the student dataset, world-model adaptation with frozen transitions, evaluation, exact resume."""

from __future__ import annotations

import json
import os
import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from dwmp_data.errors import DwmpError
from dwmp_models.config import EvalConfig, FinetuneConfig, PretrainConfig, StudentConfig, WorldModelConfig

FAMILIES = ("ceil", "narrow")
TINY = FinetuneConfig(
    iterations=2,
    episodes_per_iter=2,
    envs=2,
    threads=2,
    wm_steps=2,
    policy_steps=3,
    bc_warmup_steps=4,
    beta=0.5,
    lambda_rl=0.5,
    explore_std=0.3,
    batch=4,
    seq_len=6,
    burn_in=2,
    val_fraction=0.5,  # of 4 episodes: at 0.1 none may be held out (the split is by a hash of the episode)
    buffer_frames=10_000,
    max_episode_s=0.6,
    eval_every=2,
    eval_episodes=1,
    policy_windows=8,
)


@pytest.fixture(scope="module")
def tiny_wm(tiny_dataset, tmp_path_factory):
    """A dual world model pretrained for a few steps on the tiny teacher dataset."""
    from dwmp_models.pretrain import pretrain

    out = tmp_path_factory.mktemp("wm") / "wm"
    mcfg = WorldModelConfig(latent_dim=4, deter_dim=16, hidden=16, channels=(4, 8, 8, 8))
    pretrain(
        tiny_dataset,
        out,
        mcfg,
        PretrainConfig(steps=2, batch=2, seq_len=8, val_every=2, ckpt_every=2),
        EvalConfig(context=2, horizon=2, windows=2),
        log=lambda *_: None,
    )
    return out


def _run(
    tiny_dataset, wm, out, cfg=TINY, representation="dwmp", resume=False, families=FAMILIES, log=None, trains=False, **teacher
):
    from dwmp_models.finetune import finetune_student

    return finetune_student(
        tiny_dataset,
        wm,
        out,
        cfg,
        StudentConfig(representation=representation, hidden=32, policy_trains_encoders=trains),
        families,
        resume=resume,
        log=log or (lambda *_: None),
        **teacher,
    )


def test_finetune_runs_algorithm_1_and_keeps_the_transitions_frozen(tiny_dataset, tiny_wm, tmp_path):
    from dwmp_data.dataset_check import validate
    from dwmp_data.features import TEACHER_ACTION_KEY
    from dwmp_data.lerobot_io import read_info
    from dwmp_models.checkpoint import load_world_model
    from dwmp_models.student import load_student

    out = tmp_path / "run"
    summary = _run(tiny_dataset, tiny_wm, out)
    assert summary["iteration"] == 2 and summary["best"]["iteration"] == 2
    rows = [json.loads(ln) for ln in (out / "metrics.jsonl").read_text().splitlines()]
    assert [r["iteration"] for r in rows] == [1, 2]
    for r in rows:
        assert r["env_steps"] > 0 and np.isfinite(r["bc_teacher"]) and np.isfinite(r["val_depth_mse"])
    assert "bc_student" in rows[1] and "wm_loss" in rows[1]
    # line 1 warm-starts pi_theta on D_teacher once; the DAgger mixture decays per iteration
    assert np.isfinite(rows[0]["warmup_bc_teacher"]) and "warmup_bc_teacher" not in rows[1]
    assert rows[0]["beta"] == 0.5 and rows[1]["beta"] == pytest.approx(0.5 * TINY.beta_decay)
    # the reward term (AWR on D_student) and its critic's fit
    for r in rows:
        assert np.isfinite(r["rl_awr"]) and np.isfinite(r["critic_loss"]) and 0 < r["awr_weight"] <= TINY.awr_max_weight
    ev = summary["best"]["eval"]
    assert set(ev) == {"seen", "unseen"} and set(ev["seen"]) == set(FAMILIES)
    # every evaluated iteration's checkpoint is kept, for a longer evaluation to choose among
    kept, _, ck = load_student(out / "evals" / "it0002.pt")
    assert sorted(p.name for p in (out / "evals").iterdir()) == ["it0002.pt"] and ck["iteration"] == 2
    best, _, _ = load_student(out, "best")
    assert all(torch.equal(p, q) for p, q in zip(kept.state_dict().values(), best.state_dict().values()))
    # the student's episodes are a LeRobot dataset with the teacher's labels beside the executed actions
    ds = out / "student_dataset"
    info = read_info(ds)
    assert info["total_episodes"] == 4 and TEACHER_ACTION_KEY in info["features"]
    assert not validate(ds)
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    lds = LeRobotDataset("local/student_dataset", root=ds)
    assert lds[0][TEACHER_ACTION_KEY].shape == (29,)
    executed_label = [torch.equal(lds[i][TEACHER_ACTION_KEY], lds[i]["action"]) for i in range(20)]
    assert any(executed_label) and not all(executed_label)  # beta = 0.5: the label was executed on some steps
    # encoders adapted, transitions (K, GRU, prior) exactly as pretrained
    student, _, _ = load_student(out, "last")
    wm, _, _ = load_world_model(tiny_wm)
    adapted = dict(student.representation.model.named_parameters())
    frozen = {id(p) for p in wm.transition_parameters()}
    for name, p in wm.named_parameters():
        same = torch.equal(p, adapted[name])
        assert same if id(p) in frozen else True, name
    assert any(not torch.equal(p, adapted[n]) for n, p in wm.named_parameters() if id(p) not in frozen)


@pytest.mark.parametrize("trains", [False, True], ids=["detached", "policy-trains-encoders"])
def test_resume_continues_to_the_same_result(tiny_dataset, tiny_wm, tmp_path, trains):
    from dwmp_data.dataset_check import content_hash
    from dwmp_models.student import load_student

    cfg = replace(TINY, iterations=3, eval_every=3, lr_final=0.1)  # the falling rate resumes where it was too
    _run(tiny_dataset, tiny_wm, tmp_path / "full", cfg, trains=trains)
    rows = [json.loads(ln) for ln in (tmp_path / "full" / "metrics.jsonl").read_text().splitlines()]
    np.testing.assert_allclose([r["policy_lr"] for r in rows], [TINY.lr, 0.55 * TINY.lr, 0.1 * TINY.lr])
    _run(tiny_dataset, tiny_wm, tmp_path / "part", replace(cfg, iterations=1), trains=trains)
    _run(tiny_dataset, tiny_wm, tmp_path / "part", cfg, resume=True, trains=trains)
    a, _, ca = load_student(tmp_path / "full", "last")
    b, _, cb = load_student(tmp_path / "part", "last")
    for (n, p), q in zip(a.state_dict().items(), b.state_dict().values()):
        assert torch.equal(p, q), n
    assert ca["history"][-1] == cb["history"][-1]  # the shorter first run also evaluated at its own end (iteration 1)
    assert content_hash(tmp_path / "full" / "student_dataset") == content_hash(tmp_path / "part" / "student_dataset")


def test_the_learning_rates_fall_on_a_cosine_from_the_settings_not_the_optimiser():
    """Head and encoder groups scale together; a resumed optimiser's stored rates do not leak in."""
    from dwmp_models.finetune import lr_scale, set_policy_lr

    cfg = FinetuneConfig(iterations=5, lr_final=0.2)
    assert [round(lr_scale(cfg, i), 6) for i in (1, 3, 5, 9)] == [1.0, 0.6, 0.2, 0.2]
    assert {lr_scale(FinetuneConfig(iterations=5), i) for i in range(1, 6)} == {1.0}
    assert lr_scale(FinetuneConfig(iterations=1, lr_final=0.2), 1) == 1.0
    head, enc = torch.nn.Parameter(torch.zeros(2)), torch.nn.Parameter(torch.zeros(2))
    opt = torch.optim.Adam([{"params": [head], "lr": cfg.lr}, {"params": [enc], "lr": cfg.wm_lr}])
    opt.param_groups[0]["lr"] = 1.0  # as a checkpoint's optimiser state would set it
    assert set_policy_lr(opt, [cfg.lr, cfg.wm_lr], cfg, 5) == pytest.approx(0.2 * cfg.lr)
    assert opt.param_groups[1]["lr"] == pytest.approx(0.2 * cfg.wm_lr)
    with pytest.raises(DwmpError, match="lr_final"):
        FinetuneConfig(lr_final=1.5)


def test_a_run_records_the_code_of_every_start_and_says_when_it_changed(tiny_dataset, tiny_wm, tmp_path):
    """Runs of an editable install take whatever the checkout holds when they start: the run dir
    records it (commit, uncommitted edits) per (re)start, and a resume at other code says so."""
    from dwmp_data.provenance import code_identity

    out, one = tmp_path / "run", replace(TINY, iterations=1, eval_every=1)
    _run(tiny_dataset, tiny_wm, out, one)
    now = code_identity()
    assert json.loads((out / "summary.json").read_text())["code"] == [{"from": 0, **now}]
    ck = torch.load(out / "last.pt", weights_only=False)
    ck["code"][-1]["commit"] = "0" * 40  # as if started at another commit
    torch.save(ck, out / "last.pt")
    said = []
    _run(tiny_dataset, tiny_wm, out, replace(one, iterations=2), resume=True, log=said.append)
    code = json.loads((out / "summary.json").read_text())["code"]
    assert [c["from"] for c in code] == [0, 1] and code[1] == {"from": 1, **now}
    assert any("last (re)started at commit 0000000000" in m for m in said)


def test_bad_inputs_are_refused_before_anything_is_written(tiny_dataset, tiny_wm, tmp_path):
    out = tmp_path / "run"
    with pytest.raises(DwmpError, match="needs a dreamer world model"):
        _run(tiny_dataset, tiny_wm, out, representation="dreamer")
    with pytest.raises(DwmpError, match="takes no --world-model"):
        _run(tiny_dataset, tiny_wm, out, representation="raw")
    with pytest.raises(DwmpError, match="does not exist"):
        _run(tmp_path / "nope", tiny_wm, out)
    with pytest.raises(DwmpError, match="no checkpoint"):
        _run(tiny_dataset, tmp_path / "no_wm", out)
    assert not out.exists()


def test_cli_finetune_eval_and_onnx_export(tiny_dataset, tiny_wm, tmp_path):
    """The commands a user runs: finetune-student, eval --policy student:RUN, export-onnx (parity with torch)."""
    from typer.testing import CliRunner

    from cli.main import app
    from dwmp_models.export import onnx_session
    from dwmp_models.student import load_student

    run = tmp_path / "student"
    tiny = [
        "--iterations",
        1,
        "--episodes-per-iter",
        2,
        "--envs",
        2,
        "--wm-steps",
        1,
        "--policy-steps",
        2,
        "--bc-warmup-steps",
        2,
        "--policy-windows",
        8,
        "--batch",
        4,
        "--seq-len",
        6,
        "--burn-in",
        2,
        "--max-episode-s",
        0.4,
        "--eval-episodes",
        1,
        "--hidden",
        32,
        "--reward-contact",
        5,
    ]
    r = CliRunner().invoke(
        app,
        [
            "finetune-student",
            "--teacher-dataset",
            str(tiny_dataset),
            "--world-model",
            str(tiny_wm),
            "--out",
            str(run),
            "--scenes",
            "ceil,narrow",
            *map(str, tiny),
        ],
    )
    assert r.exit_code == 0, r.output
    assert (run / "best.pt").exists() and "best eval clean success" in r.output
    # the reward options reach the env whose rewards the reward term's returns are made of
    assert torch.load(run / "last.pt", weights_only=False)["settings"]["env"]["reward"]["w_contact"] == 5.0
    r = CliRunner().invoke(
        app, ["eval", "--policy", f"student:{run}", "--scenes", "ceil", "--episodes", "1", "--json", str(tmp_path / "e.json")]
    )
    assert r.exit_code == 0, r.output
    ev = json.loads((tmp_path / "e.json").read_text())
    assert ev["results"][0]["family"] == "ceil" and ev["summary"]["ceil"]["episodes"] == 1
    r = CliRunner().invoke(app, ["eval", "--policy", f"student:{tmp_path / 'nothing'}", "--episodes", "1"])
    assert r.exit_code == 2 and "does not exist" in " ".join(r.output.split())  # rich wraps long lines
    r = CliRunner().invoke(app, ["eval", "--policy", f"student:{run}", "--scenes", "ceil", "--episodes", "1", "--no-depth"])
    assert r.exit_code == 2 and "the student sees depth" in " ".join(r.output.split())

    onnx_path = tmp_path / "student.onnx"
    r = CliRunner().invoke(app, ["export-onnx", "--student", str(run), "--out", str(onnx_path)])
    assert r.exit_code == 0, r.output
    student, norm, _ = load_student(run)
    sess = onnx_session(onnx_path)
    names = [i.name for i in sess.get_inputs()]
    state = student.representation.initial_state(1)
    onnx_state = {k: v.numpy() for k, v in state.items()}
    torch.manual_seed(1)
    h, w = student.depth_shape
    for _ in range(4):  # a carried sequence: the recurrent state goes round through the graph
        obs = {"prop": torch.randn(1, 103), "depth": torch.rand(1, h, w), "prev_action": torch.randn(1, 29)}
        with torch.no_grad():
            x, state = student.representation.step(state, obs["prop"], obs["depth"], obs["prev_action"])
            want = np.clip(student.policy(x)[0].numpy(), -10, 10) * norm.action_std + norm.action_mean
        got = sess.run(None, {n: obs[n].numpy() if n in obs else onnx_state[n] for n in names})
        np.testing.assert_allclose(got[0], want, atol=1e-4, rtol=1e-4)
        onnx_state = dict(zip(list(state), got[1:]))


def test_discounted_returns_and_the_reward_term_needs_exploration():
    from dwmp_models.replay import discounted_returns

    np.testing.assert_allclose(discounted_returns(np.array([1.0, 0.0, 2.0], np.float32), 0.5), [1.5, 1.0, 2.0])
    with pytest.raises(DwmpError, match="explore-std"):
        FinetuneConfig(lambda_rl=1.0)


def test_resume_refuses_changed_settings_and_accepts_ones_added_since(tiny_dataset, tiny_wm, tmp_path):
    """A changed training setting is refused by name; the warm start's length (done before the first
    checkpoint) may change; a setting the checkpoint predates counts as its default."""
    from dwmp_models.checkpoint import CheckpointError

    out = tmp_path / "run"
    one = replace(TINY, iterations=1, eval_every=1)
    _run(tiny_dataset, tiny_wm, out, one)
    with pytest.raises(CheckpointError, match="lr"):
        _run(tiny_dataset, tiny_wm, out, replace(one, iterations=2, lr=1e-3), resume=True)
    ck = torch.load(out / "last.pt", weights_only=False)
    del ck["settings"]["finetune"]["awr_temperature"]  # as a run started before the option existed
    del ck["settings"]["env"]["depth"]["intrinsics"]  # a nested one (the camera model came later)
    torch.save(ck, out / "last.pt")
    summary = _run(tiny_dataset, tiny_wm, out, replace(one, iterations=2, bc_warmup_steps=99), resume=True)
    assert summary["iteration"] == 2
    # the world model named by another spelling of its path is the same world model
    ck = torch.load(out / "last.pt", weights_only=False)
    assert ck["settings"]["world_model"] == str(Path(tiny_wm).resolve())
    ck["settings"]["world_model"] = os.path.relpath(tiny_wm)  # as typed by a run started before paths were resolved
    torch.save(ck, out / "last.pt")
    summary = _run(tiny_dataset, os.path.relpath(tiny_wm), out, replace(one, iterations=3), resume=True)
    assert summary["iteration"] == 3
    shutil.copytree(tiny_wm, tmp_path / "another_wm")
    with pytest.raises(CheckpointError, match="world_model"):
        _run(tiny_dataset, tmp_path / "another_wm", out, replace(one, iterations=4), resume=True)


def test_a_searching_teacher_labels_the_students_states(tiny_dataset, tiny_wm, tmp_path):
    """``--teacher teacher+bar_wip+search``: the same student in the same states, labelled by the
    search instead of the residual alone; the run records it, and a resume without it is refused."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from dwmp_data.features import TEACHER_ACTION_KEY
    from dwmp_data.teachers.bar_search import BarSearchConfig
    from dwmp_models.checkpoint import CheckpointError

    cfg = replace(TINY, iterations=1, episodes_per_iter=1, envs=1, beta=0.0, lambda_rl=0.0, explore_std=0.0, eval_every=5)
    search = BarSearchConfig(candidates=3, horizon=12, replan=4, tail=0.0)
    cols = {}
    for name, bs in (("residual", None), ("search", search)):
        out = tmp_path / name
        _run(tiny_dataset, tiny_wm, out, cfg, families=("bar",), bar_residual="bar_wip", bar_search=bs)
        lds = LeRobotDataset(f"local/{name}", root=out / "student_dataset")
        cols[name] = {k: np.stack([lds[i][k].numpy() for i in range(len(lds))]) for k in ("action", TEACHER_ACTION_KEY)}
    assert np.array_equal(cols["residual"]["action"], cols["search"]["action"])  # beta 0: the student acted, alike
    label, plain = cols["search"][TEACHER_ACTION_KEY], cols["residual"][TEACHER_ACTION_KEY]
    assert label.shape == plain.shape and not np.allclose(label, plain)
    ck = torch.load(tmp_path / "search" / "last.pt", weights_only=False)
    assert ck["settings"]["bar_search"]["candidates"] == 3
    with pytest.raises(CheckpointError, match="bar_search"):
        _run(
            tiny_dataset,
            tiny_wm,
            tmp_path / "search",
            replace(cfg, iterations=2),
            resume=True,
            families=("bar",),
            bar_residual="bar_wip",
        )


def test_the_policy_loss_reads_the_window_after_its_burn_in_alone(tiny_dataset, tiny_wm):
    """drawn_parts keeps only the steps after the burn-in (features computed over the whole window):
    L_student equals the masked loss over whole windows with the burn-in's steps masked out."""
    from dwmp_data.features import MODEL_KEYS
    from dwmp_data.sampler import FrameStore, WindowSampler
    from dwmp_models.batch import Batch
    from dwmp_models.checkpoint import load_world_model
    from dwmp_models.finetune import Part, drawn_parts, student_loss
    from dwmp_models.replay import ReplayBuffer
    from dwmp_models.student import build_student

    model, norm, ck = load_world_model(tiny_wm)
    torch.manual_seed(0)
    student = build_student(StudentConfig(hidden=16), model, tuple(ck["model_config"]["channels"]), model.depth_shape)
    store = FrameStore.open(tiny_dataset, log=lambda *_: None)
    cfg = replace(TINY, nll_beta=0.5, nll_beta_per="step")
    sampler = lambda: WindowSampler(store, seq_len=cfg.seq_len, keys=MODEL_KEYS, part="train", seed=3)
    (part,) = drawn_parts(student, sampler(), ReplayBuffer(1, cfg.seq_len), norm, cfg, torch.device("cpu"))
    assert part.x.shape[1] == part.mask.shape[1] == cfg.seq_len - cfg.burn_in
    b = Batch.from_windows(sampler().sample(cfg.batch), norm)
    mask = b.mask.clone()
    mask[:, : cfg.burn_in] = 0.0
    whole = Part("bc_teacher", student.features(b), b.action, mask, 1.0)
    got, want = student_loss(student, [part], cfg)[0], student_loss(student, [whole], cfg)[0]
    torch.testing.assert_close(got, want, rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("trains", [False, True])
def test_the_policy_loss_trains_the_encoders_only_when_asked(tiny_dataset, tiny_wm, trains):
    """policy_trains_encoders: L_student's gradient reaches the world model's encoders (at --wm-lr),
    never its transitions; off, the policy updates leave the whole world model as it was."""
    from dwmp_data.features import MODEL_KEYS
    from dwmp_data.sampler import FrameStore, WindowSampler
    from dwmp_models.checkpoint import load_world_model
    from dwmp_models.finetune import freeze_transitions, policy_param_groups, update_policy
    from dwmp_models.replay import ReplayBuffer
    from dwmp_models.student import build_student

    with pytest.raises(DwmpError, match="has none"):
        StudentConfig(representation="raw", policy_trains_encoders=True)
    model, norm, ck = load_world_model(tiny_wm)
    before = {n: p.detach().clone() for n, p in model.named_parameters()}
    frozen = {n for n, p in model.named_parameters() if any(p is q for q in model.transition_parameters())}
    torch.manual_seed(0)
    scfg = StudentConfig(hidden=16, policy_trains_encoders=trains)
    student = build_student(scfg, model, tuple(ck["model_config"]["channels"]), model.depth_shape)
    freeze_transitions(student)
    groups = policy_param_groups(student, TINY)
    assert [g["lr"] for g in groups] == ([TINY.lr, TINY.wm_lr] if trains else [TINY.lr])
    opt = torch.optim.Adam(groups)
    params = [p for g in groups for p in g["params"]]
    store = FrameStore.open(tiny_dataset, log=lambda *_: None)
    sampler = WindowSampler(store, seq_len=TINY.seq_len, keys=MODEL_KEYS, part="train", seed=3)
    update_policy(student, sampler, ReplayBuffer(1, TINY.seq_len), norm, opt, params, TINY, torch.device("cpu"), steps=3)
    after = dict(model.named_parameters())
    moved = {n for n in before if not torch.equal(before[n], after[n])}
    assert not moved & frozen
    assert bool(moved) == trains
    if trains:  # the depth encoder and the Koopman encoder both take the policy's gradient
        assert any(n.startswith("visual.encoder") for n in moved) and any(n.startswith("koopman") for n in moved)


@pytest.mark.parametrize("representation", ["dwmp", "dreamer-prop", "vae", "raw"])
def test_a_burn_in_without_gradient_gives_the_same_features(tiny_dataset, representation):
    """Student.features(b, burn_in) streams the burn-in without gradient: the same x_t as the whole
    window's features, and a loss on the later steps still reaches the encoders (for raw, with no
    temporal state, with exactly the whole window's gradient)."""
    from dwmp_data.features import DEPTH_KEY, MODEL_KEYS
    from dwmp_data.sampler import FrameStore, WindowSampler
    from dwmp_models.batch import Batch, Normalizer
    from dwmp_models.factory import build_world_model
    from dwmp_models.student import build_student

    store = FrameStore.open(tiny_dataset, log=lambda *_: None)
    norm = Normalizer.fit(store, store.episodes)
    scfg = StudentConfig(representation=representation, hidden=16, policy_trains_encoders=representation != "raw")
    mcfg = WorldModelConfig(kind=scfg.model_kind or "dwmp", latent_dim=4, deter_dim=16, hidden=16, channels=(4, 8, 8, 8))
    torch.manual_seed(0)
    model = build_world_model(mcfg) if scfg.model_kind else None
    student = build_student(scfg, model, mcfg.channels, tuple(store.arrays[DEPTH_KEY].shape[1:3]))
    b = Batch.from_windows(WindowSampler(store, seq_len=6, keys=MODEL_KEYS, part="train", seed=3).sample(3), norm)
    k = 4
    whole, cut = student.features(b), student.features(b, k)
    torch.testing.assert_close(cut, whole, rtol=1e-5, atol=1e-5)
    rep = list(student.representation.parameters())

    def grads(x):
        g = torch.autograd.grad(x[:, k:].square().sum(), rep, allow_unused=True)
        return [torch.zeros_like(p) if v is None else v for p, v in zip(rep, g)]

    got = grads(cut)
    assert any(v.abs().sum() > 0 for v in got)
    if representation == "raw":
        for want, g in zip(grads(whole), got):
            torch.testing.assert_close(g, want, rtol=1e-4, atol=1e-6)


def test_the_average_of_evaluated_checkpoints_is_their_mean_and_loads(tiny_dataset, tiny_wm, tmp_path):
    """benchmarks/student_average.py: SWA over a run's evals/, a student checkpoint like any other."""
    from conftest import load_benchmark

    from dwmp_models.student import load_student

    out = tmp_path / "run"
    _run(tiny_dataset, tiny_wm, out, cfg=replace(TINY, eval_every=1, lambda_rl=0.0, explore_std=0.0))
    avg = load_benchmark("student_average").average(out, [1, 2])
    one, two = (torch.load(out / "evals" / f"it000{i}.pt", weights_only=False)["student"] for i in (1, 2))
    moved = [k for k in one if torch.is_floating_point(one[k]) and not torch.equal(one[k], two[k])]
    assert moved, "the policy moved between the two iterations"
    for k in one:
        want = (one[k] + two[k]) / 2 if torch.is_floating_point(one[k]) else two[k]
        assert torch.allclose(avg["student"][k], want, atol=1e-7), k
    from dwmp_models.checkpoint import save_checkpoint

    save_checkpoint(tmp_path / "avg.pt", avg)
    student, _, ck = load_student(tmp_path / "avg.pt")
    assert ck["averaged_iterations"] == [1, 2]
    assert all(torch.equal(p, avg["student"][k]) for k, p in student.state_dict().items())
    with pytest.raises(SystemExit, match=r"it0003\.pt"):
        load_benchmark("student_average").average(out, [2, 3])


def test_a_longer_validation_chooses_among_the_kept_checkpoints_and_never_overwrites(
    tiny_dataset, tiny_wm, tmp_path, monkeypatch
):
    """benchmarks/student_select.py: every evals/ checkpoint on validation scenes, the best by
    finetune-student's rule copied out; a taken --out or an iteration never kept is refused."""
    from conftest import load_benchmark

    sel = load_benchmark("student_select")
    assert sel.choose({5: (0.5, 0.9), 10: (0.5, 0.9), 15: (0.4, 1.0)}) == 5, "a tie goes to the earlier iteration"
    assert sel.choose({5: (0.5, 0.8), 10: (0.5, 0.9)}) == 10, "then success with contacts allowed breaks it"

    run = tmp_path / "run"
    _run(tiny_dataset, tiny_wm, run, cfg=replace(TINY, eval_every=1, lambda_rl=0.0, explore_std=0.0))
    out, res = tmp_path / "sel" / "chosen.pt", tmp_path / "sel.json"
    argv = ["student_select.py", str(run), "--episodes", "1", "--envs", "4", "--max-episode-s", "0.6", "--results", str(res)]
    monkeypatch.setattr("sys.argv", [*argv, "--out", str(out)])
    sel.main()
    rec = json.loads(res.read_text())["results"]
    assert sorted(rec["iterations"]) == ["1", "2"] and rec["best_pt_iteration"] in (1, 2)
    got = {int(k): (v["clean_success"], v["success"]) for k, v in rec["iterations"].items()}
    assert rec["chosen"] == sel.choose(got)
    for v in rec["iterations"].values():  # every family and split, one validation episode each
        assert {f: c["episodes"] for f, c in v["table"]["unseen"].items()} == {f: 1 for f in rec["families"]}
        assert v["training_clean_success"] is not None
    assert out.read_bytes() == (run / "evals" / f"it{rec['chosen']:04d}.pt").read_bytes()
    region = load_benchmark("report").render(json.loads(res.read_text()), "sel")  # RESULTS.md's table of it
    assert f"iteration {rec['chosen']} (best.pt" in region and "| chosen" in region

    before = out.read_bytes()
    with pytest.raises(SystemExit, match="exists"):
        sel.main()
    assert out.read_bytes() == before
    monkeypatch.setattr("sys.argv", [*argv, "--out", str(tmp_path / "other.pt"), "--iterations", "2,3"])
    with pytest.raises(SystemExit, match=r"iteration\(s\) \[3\]"):
        sel.main()
    monkeypatch.setattr("sys.argv", [*argv, "--out", str(tmp_path / "other.pt"), "--iterations", "2,x"])
    with pytest.raises(SystemExit, match="comma-separated integers"):
        sel.main()
    assert not (tmp_path / "other.pt").exists()
