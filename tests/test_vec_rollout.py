"""Lockstep env slots with one batched policy call per step, teacher labels, and student datasets."""

import dataclasses
import functools

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from dwmp_data.collect import CollectPlan, simulate
from dwmp_data.dataset_check import dataset_info, validate
from dwmp_data.episodes import EpisodeData
from dwmp_data.errors import DatasetError, UsageError
from dwmp_data.features import ACTION_KEY, TEACHER_ACTION_KEY
from dwmp_data.lerobot_io import EpisodeWriter, _lerobot, check_schema
from dwmp_data.sampler import read_dataset_episode
from dwmp_data.sim.env import EnvConfig, G1ObstacleEnv
from dwmp_data.spec import ACTION, DEFAULT_JOINT_POS
from dwmp_data.teachers.teacher import PrivilegedTeacher
from dwmp_data.vec_rollout import BatchPolicy, TeacherBatchPolicy, run_episodes

SHORT = EnvConfig(max_time_s=1.6)  # depth on: its noise is per-episode randomness too
ALL_LEVELS = functools.partial(PrivilegedTeacher, exploration_levels=(0, 1, 2, 3))


def _items(n, families=("ceil", "bar", "narrow")):
    return CollectPlan(families, "seen", 3).items(0, n)


class NoisyStand:
    """Standing pose plus Gaussian target noise of a per-episode size: deterministic from the seed,
    and it falls after a seed-dependent number of steps (slots finish at different times)."""

    policy_id = "test/noisy-stand"
    gait_phase = None  # the env's own clock, as in run_episodes

    def reset(self, scene, seed):
        self.rng = np.random.default_rng([seed, 5])
        self.sigma = self.rng.uniform(0.05, 0.4)

    def act(self, obs):
        return DEFAULT_JOINT_POS + self.rng.normal(0, self.sigma, ACTION.size)


class NoisyStandBatch:
    """:class:`NoisyStand` per slot, one call for all slots."""

    policy_id = NoisyStand.policy_id

    def __init__(self):
        self.slots: dict[int, NoisyStand] = {}
        self.calls = 0

    def reset(self, slot, scene, seed):
        self.slots.setdefault(slot, NoisyStand()).reset(scene, seed)

    def act(self, slots, obs):
        self.calls += 1
        assert slots == sorted(slots) and len(slots) == len(obs)
        return np.stack([self.slots[s].act(o) for s, o in zip(slots, obs)])


class EnvClockTeacher:
    """A privileged teacher as a single-env Policy on the env's clock: run_episodes' teacher adapter."""

    def __init__(self):
        self.t = ALL_LEVELS()
        self.policy_id = self.t.policy_id

    def reset(self, scene, seed):
        self.t.reset(scene, seed)

    def act(self, obs):
        return self.t.act(obs)

    @property
    def exploration(self):
        return self.t.exploration

    gait_phase = None


def assert_same_episodes(got: list[EpisodeData], want: list[EpisodeData], labels: bool = True) -> None:
    assert len(got) == len(want)
    for a, b in zip(got, want):
        assert a.meta == b.meta
        for f in dataclasses.fields(EpisodeData):
            x, y = getattr(a, f.name), getattr(b, f.name)
            if f.name == "meta" or (f.name == "teacher_action" and not labels):
                continue
            if x is None or y is None:
                assert x is y, f.name
            else:
                assert x.dtype == y.dtype and np.array_equal(x, y), f.name


def test_episodes_do_not_depend_on_envs_or_threads_and_equal_simulate(g1_assets):
    items = _items(5)
    env = G1ObstacleEnv(SHORT)
    want = [simulate(it, env, NoisyStand(), "student") for it in items]
    assert len({len(e) for e in want}) > 2, "episode lengths must differ for the slot schedule to matter"
    for envs, threads in ((1, 1), (3, 1), (3, 2), (4, 3), (8, 2)):
        got = run_episodes(NoisyStandBatch(), items, SHORT, envs=envs, threads=threads)
        assert [e.meta.plan_index for e in got] == [it.index for it in items]
        assert all(e.teacher_action is None and e.meta.phase == "student" and e.meta.exploration == -1 for e in got)
        assert_same_episodes(got, want)
    # labelled: the same episodes, and the same labels whatever the slot schedule
    lab1 = run_episodes(NoisyStandBatch(), items, SHORT, envs=1, threads=1, labeler=PrivilegedTeacher)
    lab3 = run_episodes(NoisyStandBatch(), items, SHORT, envs=3, threads=2, labeler=PrivilegedTeacher)
    assert_same_episodes(lab1, want, labels=False)
    assert_same_episodes(lab3, lab1)
    assert all(e.teacher_action.shape == (len(e), ACTION.size) for e in lab1)


def test_teacher_adapter_equals_simulate_with_exploration_levels(g1_assets):
    items = _items(4)
    want = [simulate(it, G1ObstacleEnv(SHORT), EnvClockTeacher(), "teacher") for it in items]
    assert len({e.meta.exploration for e in want}) > 1
    policy = TeacherBatchPolicy(ALL_LEVELS)
    assert isinstance(policy, BatchPolicy)
    got = run_episodes(policy, items, SHORT, envs=2, threads=2, phase="teacher")
    assert_same_episodes(got, want)


def test_labels_are_the_teacher_on_the_state_the_policy_acted_on(g1_assets):
    """A policy that is the shadowing teacher acts exactly as its labels say (labels come from the
    observation the action did); an exploring teacher's actions differ from them."""
    items = _items(3)
    same = run_episodes(TeacherBatchPolicy(PrivilegedTeacher, shadow=True), items, SHORT, 3, 2, labeler=PrivilegedTeacher)
    for e in same:
        np.testing.assert_allclose(e.teacher_action, e.action, atol=1e-6, rtol=0)
    noisy = run_episodes(
        TeacherBatchPolicy(functools.partial(PrivilegedTeacher, exploration_levels=(3,))),
        items,
        SHORT,
        2,
        2,
        labeler=PrivilegedTeacher,
    )
    for e in noisy:
        assert e.meta.exploration == 3
        assert (np.abs(e.teacher_action - e.action).max(axis=1) > 1e-3).mean() > 0.9


def test_beta_executes_the_teacher_label_on_that_share_of_steps(g1_assets):
    """DAgger's mixture: beta=1 is the shadowing teacher (every executed action is its label), 0.5
    executes the label on about half the steps and the policy's action on the rest, the same
    steps whatever the slot schedule; without a labeler there is nothing to mix."""
    items = _items(3)
    full = run_episodes(NoisyStandBatch(), items, SHORT, 3, 2, labeler=PrivilegedTeacher, beta=1.0)
    for e in full:
        np.testing.assert_array_equal(e.action, e.teacher_action)
    half = run_episodes(NoisyStandBatch(), items, SHORT, 3, 2, labeler=PrivilegedTeacher, beta=0.5)
    executed = np.concatenate([np.all(e.action == e.teacher_action, axis=1) for e in half])
    assert 0.3 < executed.mean() < 0.7, executed.mean()
    assert_same_episodes(run_episodes(NoisyStandBatch(), items, SHORT, 1, 1, labeler=PrivilegedTeacher, beta=0.5), half)
    with pytest.raises(UsageError, match="beta"):
        run_episodes(NoisyStandBatch(), items, SHORT, beta=0.5)


def test_stop_keeps_the_finished_episodes_in_plan_order(g1_assets):
    items = _items(5)
    policy = NoisyStandBatch()
    seen = []
    full = run_episodes(NoisyStandBatch(), items, SHORT, envs=2, threads=2)
    first_end = min(len(e) for e in full[:2])
    got = run_episodes(
        policy, items, SHORT, envs=2, threads=2, on_episode=seen.append, stop=lambda: policy.calls >= first_end + 1
    )
    order = [e.meta.plan_index for e in got]
    assert 1 <= len(got) < len(items) and order == sorted(order)
    assert {id(e) for e in seen} == {id(e) for e in got}
    by_index = {e.meta.plan_index: e for e in full}
    assert_same_episodes(got, [by_index[e.meta.plan_index] for e in got])


def test_bad_arguments_are_usage_errors(g1_assets):
    with pytest.raises(UsageError, match="phase"):
        run_episodes(NoisyStandBatch(), _items(1), SHORT, phase="rehearsal")
    with pytest.raises(UsageError, match="envs"):
        run_episodes(NoisyStandBatch(), _items(1), SHORT, envs=0)
    assert run_episodes(NoisyStandBatch(), [], SHORT) == []


# ------------------------------------------------------------------ student datasets
@pytest.fixture(scope="module")
def student_episodes(g1_assets):
    return run_episodes(TeacherBatchPolicy(ALL_LEVELS), _items(2), SHORT, envs=2, threads=2, labeler=PrivilegedTeacher)


@pytest.fixture(scope="module")
def student_dataset(student_episodes, tmp_path_factory):
    path = tmp_path_factory.mktemp("student") / "local" / "student"
    w = EpisodeWriter(path, "local/student", teacher_action=True, log=lambda *_: None)
    for ep in student_episodes:
        w.write(ep)
    w.close()
    return path


def test_stock_lerobot_loads_a_student_dataset(student_dataset, student_episodes):
    ds = _lerobot()("local/student", root=student_dataset, video_backend="pyav")
    assert ds.num_episodes == 2
    feat = ds.meta.features[TEACHER_ACTION_KEY]
    assert feat["dtype"] == "float32" and tuple(feat["shape"]) == (ACTION.size,) and feat["names"] == ACTION.names
    keys = list(ds.meta.features)
    assert keys.index(TEACHER_ACTION_KEY) == keys.index(ACTION_KEY) + 1
    ep = student_episodes[1]
    start = student_episodes[0].meta.length
    for t in (0, len(ep) - 1):
        frame = ds[start + t]
        np.testing.assert_array_equal(frame[TEACHER_ACTION_KEY].numpy(), ep.teacher_action[t])
        np.testing.assert_array_equal(frame[ACTION_KEY].numpy(), ep.action[t])
    assert validate(student_dataset) == []
    assert TEACHER_ACTION_KEY in dataset_info(student_dataset)["features"]


def test_read_dataset_episode_returns_the_labels(student_dataset, student_episodes, tmp_path):
    for i, want in enumerate(student_episodes):
        got = read_dataset_episode(student_dataset, i, cache_dir=tmp_path)
        np.testing.assert_array_equal(got.teacher_action, want.teacher_action)
        np.testing.assert_array_equal(got.action, want.action)


def test_a_student_dataset_resumes_as_one_and_refuses_unlabelled_episodes(student_dataset, student_episodes, tmp_path):
    import shutil

    path = tmp_path / "local" / "student"
    shutil.copytree(student_dataset, path)
    assert check_schema(path) is True
    unlabelled = dataclasses.replace(student_episodes[0], teacher_action=None)
    w = EpisodeWriter(path, "local/student", "resume", log=lambda *_: None)
    assert w.teacher_action
    with pytest.raises(DatasetError, match="unlabelled"):
        w.write(unlabelled)
    m = student_episodes[0].meta  # the next plan item (a plan index and a scene seed not yet written)
    w.write(dataclasses.replace(student_episodes[0], meta=dataclasses.replace(m, plan_index=99, seed=m.seed + 99)))
    w.close()
    assert validate(path) == [] and dataset_info(path)["episodes"] == 3
    with pytest.raises(DatasetError, match="a dataset with teacher labels"):
        EpisodeWriter(path, "local/student", "resume", teacher_action=False, log=lambda *_: None)
    # and a teacher dataset takes no labelled episodes, nor resumes as a student one
    teacher = tmp_path / "local" / "teacher"
    w = EpisodeWriter(teacher, "local/teacher", log=lambda *_: None)
    with pytest.raises(DatasetError, match="has no teacher labels"):
        w.write(student_episodes[0])
    w.write(unlabelled)
    w.close()
    assert check_schema(teacher) is False and TEACHER_ACTION_KEY not in dataset_info(teacher)["features"]
    with pytest.raises(DatasetError, match="without teacher labels"):
        EpisodeWriter(teacher, "local/teacher", "resume", teacher_action=True, log=lambda *_: None)


def test_validate_reports_nan_teacher_labels(student_dataset, tmp_path):
    import shutil

    path = tmp_path / "local" / "student"
    shutil.copytree(student_dataset, path)
    f = sorted((path / "data").glob("*/*.parquet"))[0]
    t = pq.read_table(f)
    col = t.column(TEACHER_ACTION_KEY).combine_chunks()
    vals = col.flatten().to_numpy().copy()
    vals[7] = np.inf
    fixed = pa.FixedSizeListArray.from_arrays(pa.array(vals), col.type.list_size)
    pq.write_table(t.set_column(t.schema.get_field_index(TEACHER_ACTION_KEY), TEACHER_ACTION_KEY, fixed), f)
    assert any(TEACHER_ACTION_KEY in p and "NaN/inf" in p for p in validate(path))
