"""The bar residual (issue 12): its wiring into the walking controller, its privileged inputs, and
its PPO training command, on the real MuJoCo world."""

import json
import math
import signal
import subprocess
import sys
import time

import mujoco
import numpy as np
import pytest
from test_cli import dwmp

from dwmp_data.sim.env import EnvConfig, G1ObstacleEnv
from dwmp_data.sim.scenes import make_scene
from dwmp_data.spec import PRIVILEGED
from dwmp_data.teachers import bar_residual as br
from dwmp_data.teachers.bar_training import BarTrainConfig, training_scene
from dwmp_data.teachers.teacher import PrivilegedTeacher, TeacherConfig
from dwmp_data.teachers.walking import batched_session


def _start(split: str, seed: int):
    """A fresh teacher and env at the start of bar scene ``seed`` of ``split``."""
    teacher, env, scene = (
        PrivilegedTeacher(TeacherConfig()),
        G1ObstacleEnv(EnvConfig(render_depth=False)),
        make_scene("bar", split, seed),
    )
    obs = env.reset(scene, 0)
    teacher.reset(scene, 0)
    return teacher, env, scene, obs


def _walk(teacher, env, scene, steps, residual=None, seed=0):
    obs = env.reset(scene, seed)
    teacher.reset(scene, seed)
    out = []
    for _ in range(steps):
        q = teacher.act(obs, residual=None if residual is None else residual(obs))
        out.append(q)
        obs, *_ = env.step(q, teacher.gait_phase)
    return np.array(out), obs


def test_batched_walking_policy_rows_equal_single_calls(g1_assets):
    teacher, env, _, obs = _start("seen", 3)
    xs = []
    for _ in range(40):
        x = teacher.prepare(obs)
        xs.append(x)
        q = teacher.finish(teacher.walker.run(x))
        obs, *_ = env.step(q, teacher.gait_phase)
    xs = np.stack(xs).astype(np.float32)
    single = np.concatenate([teacher.walker.session.run(None, {"actor_obs": x[None]})[0] for x in xs])
    np.testing.assert_array_equal(batched_session("fastsac").run(None, {"actor_obs": xs})[0], single)


def test_a_zero_residual_changes_nothing(g1_assets):
    """The residual's path (offsets, command, clock) with a zero action is the walking policy alone, bit for bit."""
    env = G1ObstacleEnv(EnvConfig(render_depth=False))
    scene = make_scene("bar", "seen", 5)
    plain, _ = _walk(PrivilegedTeacher(TeacherConfig()), env, scene, 150)
    zero, _ = _walk(PrivilegedTeacher(TeacherConfig()), env, scene, 150, residual=lambda o: np.zeros(br.ACTION.size))
    np.testing.assert_array_equal(plain, zero)


def test_a_residual_offset_enters_observation_and_targets_alike(g1_assets):
    teacher, env, scene, obs = _start("seen", 5)
    # Walk to the bar's zone, then act with a fixed residual.
    a = np.zeros(br.ACTION.size)
    a[br.ACTION.slices["joint_offset"]] = np.linspace(-1, 1, 8)
    a[br.ACTION.slices["clock"]] = 1.0
    for _ in range(400):
        bar = br.active_bar(scene, PRIVILEGED.get(obs.privileged, "base_pos_w"), teacher.cfg.residual)
        if bar is not None:
            break
        obs, *_ = env.step(teacher.act(obs), teacher.gait_phase)
    assert bar is not None, "the teacher never reached the bar's zone"
    phase = teacher.walker.phase.copy()
    x = teacher.prepare(obs, residual=a)
    eff = br.effect(a, teacher.cfg.residual)
    nominal = teacher.walker.nominal
    np.testing.assert_allclose(teacher.walker.extra, eff.offset)
    assert np.count_nonzero(eff.offset) == 8 and abs(eff.offset).max() == pytest.approx(teacher.cfg.residual.joint_scale)
    from dwmp_data.teachers.walking import LOCO_OBS

    np.testing.assert_allclose(LOCO_OBS.get(x, "dof_pos"), (obs.state[:29] - nominal).astype(np.float32), atol=1e-6)
    raw = np.linspace(-0.5, 0.5, 29).astype(np.float32)
    np.testing.assert_allclose(teacher.finish(raw), nominal + 0.25 * raw.astype(float))
    step = (teacher.walker.phase - phase + math.pi) % (2 * math.pi) - math.pi
    np.testing.assert_allclose(step, 2 * math.pi * (1 + teacher.cfg.residual.clock_scale) / 50)


def test_sole_kinematics_are_the_simulators_own(g1_assets):
    teacher = PrivilegedTeacher(TeacherConfig())
    env = G1ObstacleEnv(EnvConfig(render_depth=False))
    scene = make_scene("bar", "unseen", 2)
    _, obs = _walk(teacher, env, scene, 60)
    soles = teacher.soles(obs)
    mujoco.mj_kinematics(env.m, env.d)  # after mj_step the geom poses are a substep behind qpos
    for k, name in enumerate(br.SOLE_GEOMS):
        g = mujoco.mj_name2id(env.m, mujoco.mjtObj.mjOBJ_GEOM, name)
        axis = env.d.geom_xmat[g].reshape(3, 3)[:, 2] * env.m.geom_size[g][1]
        fwd = env.d.xmat[env.m.geom_bodyid[g]].reshape(3, 3)[:, 0]
        ends = sorted([env.d.geom_xpos[g] - axis, env.d.geom_xpos[g] + axis], key=lambda p: p @ fwd)
        np.testing.assert_allclose(soles[k], np.array(ends), atol=1e-5)  # the state is float32
        assert (soles[k, 1] - soles[k, 0]) @ fwd > 0.15  # rear end first
    # Every foot capsule: each foot's clearance is MuJoCo's own distance from the foot to the bar.
    ends, radius = teacher.feet()
    assert ends.shape[:2] == radius.shape and ends.shape[1] >= 5
    clear = br.sole_clearance(ends, scene.components[0], radius).min(axis=1)
    bar_geom = next(g for g in range(env.m.ngeom) if env.m.geom_type[g] == mujoco.mjtGeom.mjGEOM_CYLINDER)
    for k, name in enumerate(br.SOLE_GEOMS):
        body = env.m.geom_bodyid[mujoco.mj_name2id(env.m, mujoco.mjtObj.mjOBJ_GEOM, name)]
        geoms = [g for g in range(env.m.ngeom) if env.m.geom_bodyid[g] == body and env.m.geom_contype[g]]
        own = min(mujoco.mj_geomDistance(env.m, env.d, g, bar_geom, 5.0, None) for g in geoms)
        assert clear[k] == pytest.approx(own, abs=1e-4)


def test_sole_clearance_is_the_distance_to_the_bar_surface():
    bar = make_scene("bar", "seen", 0).components[0]
    r, cz = bar.params["radius"], bar.params["axis_z"]
    n, t = bar.normal, bar.tangent
    c = np.asarray(bar.center)

    def sole(s0, s1, z, lat=0.3):
        return np.array([[*(c + n * s0 + t * lat), z], [*(c + n * s1 + t * lat), z]])

    above = np.stack([sole(-0.1, 0.1, cz + r + 0.05), sole(0.3, 0.5, 0.02)])
    np.testing.assert_allclose(
        br.sole_clearance(above, bar), [0.05 - br.SOLE_RADIUS, math.hypot(0.3, 0.02 - cz) - r - br.SOLE_RADIUS]
    )
    inside = np.stack([sole(-0.05, 0.05, cz), sole(-0.5, -0.3, 0.0)])
    assert br.sole_clearance(inside, bar)[0] < 0 < br.sole_clearance(inside, bar)[1]


def test_training_scenes_keep_the_family_bands_and_lower_the_bar_below_level_zero():
    rng = np.random.default_rng(0)
    cfg = BarTrainConfig()
    for level in (-0.4, 0.0, 0.5, 1.0):
        for _ in range(20):
            sc = training_scene(rng, level, cfg)
            bar = sc.components[0]
            s = float(np.asarray(bar.center) @ bar.normal)
            assert cfg.start_min - 1e-9 <= s <= cfg.start_max + 1e-9
            top = br.bar_top(bar)
            want = 0.08 + 0.1 * max(level, 0.0) + 0.1 * min(level, 0.0)
            assert top == pytest.approx(want)
            assert 0.05 <= bar.params["radius"] <= 0.09
            assert abs(bar.yaw) <= math.radians(20) + 1e-9


def test_multi_obstacle_training_scenes_are_the_familys_own_with_its_bar_lowered_below_level_zero():
    from dwmp_data.errors import UsageError

    rng = np.random.default_rng(1)
    cfg = BarTrainConfig(scenes="bar,mbar,mceilbar")
    seen = set()
    for level in (-0.4, 0.0, 0.5):
        for _ in range(30):
            sc = training_scene(rng, level, cfg)
            seen.add(sc.family)
            if sc.family == "bar":
                continue
            own = make_scene(sc.family, sc.split, sc.seed, max(level, 0.0))
            assert sc.target == own.target and [c.kind for c in sc.components] == [c.kind for c in own.components]
            for c, o in zip(sc.components, own.components):
                assert c.center == o.center and c.yaw == o.yaw
                drop = 0.1 * min(level, 0.0) if c.kind == "bar" else 0.0
                assert c.params == {**o.params, **({"axis_z": o.params["axis_z"] + drop} if c.kind == "bar" else {})}
    assert seen == {"bar", "mbar", "mceilbar"}
    with pytest.raises(UsageError, match="ceil has none"):
        BarTrainConfig(scenes="bar,ceil")


def test_overspeed_costs_only_above_its_speed_and_grows_with_its_square():
    import dataclasses

    from dwmp_data.teachers.bar_training import DT, BarRewardConfig, step_reward

    plain, fast = BarRewardConfig(), dataclasses.replace(BarRewardConfig(), overspeed=3.0, overspeed_mps=0.8)
    args = (np.array([0.05, 0.2]), np.full(br.ACTION.size, 0.1), np.zeros(br.ACTION.size), np.array([0.0, 0.1, -0.99]), False)
    for v in (-0.2, 0.5, 0.8):
        assert step_reward(fast, v, *args) == step_reward(plain, v, *args)
    for v in (1.0, 1.5, 2.3):
        assert step_reward(plain, v, *args) - step_reward(fast, v, *args) == pytest.approx(3.0 * (v - 0.8) ** 2 * DT)
    touched = step_reward(plain, 0.5, *args[:-1], True)
    assert step_reward(plain, 0.5, *args) - touched == pytest.approx(plain.contact)


def test_the_teacher_without_a_residual_file_says_how_to_get_one(g1_assets):
    from dwmp_data.errors import MissingError

    with pytest.raises(MissingError, match="train-bar-teacher"):
        PrivilegedTeacher(TeacherConfig(bar_residual="no_such_residual"))


def test_train_bar_teacher_survives_a_kill_and_resumes(tmp_path, g1_assets):
    out = tmp_path / "bar"
    args = ("train-bar-teacher", "--envs", "4", "--workers", "2", "--steps-per-env", "8", "--save-every", "1", "--out", str(out))
    run = subprocess.Popen(
        [sys.executable, "-m", "cli.main", *args, "--iterations", "200"], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE
    )
    deadline = time.monotonic() + 300
    while not (out / "model_2.pt").exists() and run.poll() is None and time.monotonic() < deadline:
        time.sleep(0.2)
    run.send_signal(signal.SIGKILL)
    run.wait()
    assert (out / "model_2.pt").exists(), run.stderr.read().decode()
    for f in ("last.pt", "residual.onnx", "residual_00002.onnx", "config.json"):
        assert (out / f).is_file(), f
    assert not list(out.glob("*.data")), "the ONNX file must be self-contained"
    policy = br.ResidualPolicy(str(out / "residual_00002.onnx"))
    assert policy(np.zeros(br.OBS.size)).shape == (br.ACTION.size,)

    again = dwmp(*args, "--iterations", "6")
    assert again.returncode == 2 and "--resume" in again.stderr
    changed = dwmp(*args, "--iterations", "6", "--resume", "--w-crossed", "5")
    assert changed.returncode == 2 and "reward" in changed.stderr
    resumed = dwmp(*args, "--iterations", "6", "--resume")
    assert resumed.returncode == 0, resumed.stderr
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert [row["iteration"] for row in rows] == list(range(6))  # the killed run's unsaved rows are redone once
    assert rows[-1]["env_steps"] == 6 * 4 * 8
    assert (out / "model_6.pt").is_file() and (out / "residual_00006.onnx").is_file()

    # A run saved before a setting existed resumes with it at its default.
    saved = json.loads((out / "config.json").read_text())
    del saved["scenes"], saved["reward"]["clearance_of"]
    (out / "config.json").write_text(json.dumps(saved))
    assert dwmp(*args, "--iterations", "7", "--resume").returncode == 0

    # A new run from this one's checkpoint, on other scenes; a checkpoint of other networks is refused.
    tuned = tmp_path / "tuned"
    fine = [*args[:-1], str(tuned), "--scenes", "mbar", "--iterations", "2", "--init-from", str(out / "last.pt")]
    # The taken-over noise (~0.3) capped from the first rollout on, its level (0) raised to this run's first.
    done = dwmp(*fine, "--std-max", "0.1", "--d-start", "0.2")
    assert done.returncode == 0, done.stderr
    assert json.loads((tuned / "config.json").read_text())["init_from"] == str(out / "last.pt")
    rows = [json.loads(x) for x in (tuned / "metrics.jsonl").read_text().splitlines()]
    assert [r["iteration"] for r in rows] == [0, 1] and all(r["std"] <= 0.1 + 1e-6 for r in rows), rows
    assert all(r["d_max"] == pytest.approx(0.2) for r in rows), rows
    source = json.loads((out / "metrics.jsonl").read_text().splitlines()[-1])
    assert source["std"] > 0.2  # the run it came from explored at its own, larger noise
    other = dwmp(*args[:-1], str(tmp_path / "other"), "--hidden", "16", "--init-from", str(out / "last.pt"))
    assert other.returncode == 2 and "not a checkpoint of this residual" in " ".join(other.stderr.split()), other.stderr
    assert not (tmp_path / "other" / "last.pt").exists()
    assert dwmp(*fine, "--resume").returncode == 2


def test_the_number_of_worker_processes_does_not_change_what_is_trained(tmp_path, g1_assets):
    """--workers spreads the same environments over processes: the same metrics and networks, so a
    --resume may change it (a run started on two cores continues on one while another job runs)."""
    import torch

    def run(name, workers, iterations, *extra):
        out = tmp_path / name
        args = ("train-bar-teacher", "--envs", "4", "--steps-per-env", "8", "--save-every", "1", "--out", str(out))
        res = dwmp(*args, "--workers", str(workers), "--iterations", str(iterations), *extra)
        assert res.returncode == 0, res.stderr
        rows = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
        return [{k: v for k, v in r.items() if k != "steps_per_s"} for r in rows], torch.load(out / "last.pt", weights_only=False)

    one, ck1 = run("one", 1, 2)
    two, ck2 = run("two", 2, 2)
    assert one == two and len(one) == 2
    for k, v in ck1["actor_state_dict"].items():
        assert torch.equal(v, ck2["actor_state_dict"][k]), k
    resumed, _ = run("two", 1, 3, "--resume")  # started on two processes, continued on one
    assert resumed[:2] == two and len(resumed) == 3
    too_many = dwmp("train-bar-teacher", "--envs", "2", "--workers", "3", "--out", str(tmp_path / "x"))
    assert too_many.returncode == 2 and "--workers 3 is more than --envs 2" in too_many.stderr
    assert not (tmp_path / "x").exists()


def test_the_residual_acts_only_in_the_bar_zone(g1_assets):
    """Until the pelvis enters a bar's zone the residual teacher is the walking policy alone, bit for
    bit; inside it, the residual's action changes the targets."""
    cfg = TeacherConfig()
    shipped = sorted(br.RESIDUAL_DIR.glob("*.onnx"))
    assert shipped, "no residual in dwmp_data/teachers/residuals"
    env = G1ObstacleEnv(EnvConfig(render_depth=False))
    for family, split, seed in (("bar", "seen", 1), ("mbar", "unseen", 2)):
        scene = make_scene(family, split, seed)
        plain = PrivilegedTeacher(cfg)
        resid = PrivilegedTeacher(TeacherConfig(bar_residual=shipped[0].stem))
        obs = env.reset(scene, 0)
        plain.reset(scene, 0)
        resid.reset(scene, 0)
        inside = 0
        for _ in range(1500):
            zone = br.active_bar(scene, PRIVILEGED.get(obs.privileged, "base_pos_w"), cfg.residual) is not None
            q, q0 = resid.act(obs), plain.act(obs)
            if not zone and not inside:
                np.testing.assert_array_equal(q, q0)
            if zone:
                inside += 1
                if inside == 5:
                    assert np.abs(q - q0).max() > 1e-3, "the residual did nothing in the bar's zone"
            obs, _, term, trunc, _ = env.step(q, resid.gait_phase)
            if term or trunc or inside > 5:
                break
        assert inside > 5, f"{family} {split} {seed}: never reached the bar's zone"
