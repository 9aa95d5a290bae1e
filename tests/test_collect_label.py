"""dwmp collect --label: an exploring teacher's dataset that also stores the exploration-free
teacher's action for every state (action.teacher), and the student cloning those labels."""

from dataclasses import replace

import numpy as np
import pytest
from conftest import collect_env, load_benchmark

from cli.policies import labeler_factory, policy_factory
from dwmp_data.collect import CollectPlan, collect_to_dataset
from dwmp_data.dataset_check import content_hash, validate
from dwmp_data.errors import DatasetError, UsageError
from dwmp_data.features import ACTION_KEY, MODEL_KEYS, TEACHER_ACTION_KEY
from dwmp_data.lerobot_io import _lerobot
from dwmp_data.sampler import FrameStore, WindowSampler, read_dataset_episodes
from dwmp_models.batch import Normalizer
from dwmp_models.config import FinetuneConfig
from dwmp_models.finetune import draw, teacher_keys
from dwmp_models.replay import ReplayBuffer

#: Plan seed 0 on ceil: item 0 draws exploration level 0 (the expert), item 1 level 3 (the novice).
PLAN = CollectPlan(("ceil",), "seen", 0)
SHORT = replace(collect_env(), max_time_s=4.0)


def _collect(path, resume=False, labelled=True, episodes=2):
    return collect_to_dataset(
        PLAN,
        episodes,
        policy_factory("teacher", "0,3"),
        SHORT,
        0,
        path,
        "local/labelled",
        resume=resume,
        log=lambda *_: None,
        labeler_factory=labeler_factory("teacher") if labelled else None,
    )


@pytest.fixture(scope="module")
def labelled(tmp_path_factory, g1_assets):
    path = tmp_path_factory.mktemp("datasets") / "local" / "labelled"
    res = _collect(path)
    assert res.written == 2 and not res.interrupted
    return path


def test_labels_are_the_expert_where_it_acted_and_differ_where_it_explored(labelled):
    assert validate(labelled) == []
    expert, novice = read_dataset_episodes(labelled, [0, 1])
    assert (expert.meta.exploration, novice.meta.exploration) == (0, 3)
    assert len(expert) > 100 and len(novice) > 100
    # the labeller shadows the executed history: where nothing was perturbed it says what was done
    np.testing.assert_allclose(expert.teacher_action, expert.action, atol=1e-5, rtol=0)
    gap = np.abs(novice.teacher_action - novice.action).max(axis=1)
    assert (gap > 1e-3).mean() > 0.9 and np.isfinite(novice.teacher_action).all()
    # stock lerobot reads the labels as a feature of its own
    ds = _lerobot()(repo_id="local/labelled", root=labelled, video_backend="pyav")
    assert TEACHER_ACTION_KEY in ds.meta.features
    assert np.allclose(ds[0][TEACHER_ACTION_KEY].numpy(), expert.teacher_action[0])


def test_resume_refuses_to_mix_labelled_and_unlabelled_episodes(labelled, tiny_dataset, tiny_hash):
    before = content_hash(labelled)
    with pytest.raises(DatasetError, match="with teacher labels"):
        _collect(labelled, resume=True, labelled=False, episodes=3)
    assert content_hash(labelled) == before
    with pytest.raises(DatasetError, match="without teacher labels"):
        collect_to_dataset(
            CollectPlan(("ceil", "narrow"), "seen", 0),
            5,
            policy_factory("teacher", "all"),
            collect_env(),
            0,
            tiny_dataset,
            "local/tiny",
            resume=True,
            log=lambda *_: None,
            labeler_factory=labeler_factory("teacher"),
        )
    assert content_hash(tiny_dataset) == tiny_hash


def test_only_a_teacher_labels():
    with pytest.raises(UsageError, match="teacher spec"):
        labeler_factory("student:runs/x")


@pytest.mark.parametrize("clone", ["label", "executed"])
def test_the_student_clones_the_labels_unless_told_the_executed_actions(labelled, clone):
    store = FrameStore.open(labelled)
    cfg = FinetuneConfig(clone=clone, seq_len=16, burn_in=8)
    keys = teacher_keys(store, cfg, log=lambda *_: None)
    assert (TEACHER_ACTION_KEY in keys) == (clone == "label")
    norm = Normalizer.fit(store, store.episodes)
    make = lambda k: WindowSampler(store, seq_len=16, keys=k, part="all", pad=False, seed=3)
    ((name, batch, labels, share, ret),) = draw(make(keys), ReplayBuffer(1, 16), norm, 8, cfg, "cpu")
    w = make((*MODEL_KEYS, TEACHER_ACTION_KEY)).sample(8)  # the same windows, both actions
    assert (name, share, ret) == ("bc_teacher", 1.0, None)
    want = w[TEACHER_ACTION_KEY] if clone == "label" else w[ACTION_KEY]
    np.testing.assert_array_equal(labels.numpy(), norm.action(want))
    np.testing.assert_array_equal(batch.action.numpy(), norm.action(w[ACTION_KEY]))  # the world model's a_t stays executed
    if clone == "label":
        explored = [r for r in store.episodes if r["exploration"] == 3]
        assert explored and not np.array_equal(norm.action(w[TEACHER_ACTION_KEY]), norm.action(w[ACTION_KEY]))


def test_an_unlabelled_teacher_dataset_is_cloned_on_its_executed_actions(tiny_dataset):
    assert teacher_keys(FrameStore.open(tiny_dataset), FinetuneConfig(), log=lambda *_: None) == MODEL_KEYS


def test_label_noise_benchmark_measures_the_gap_per_level(labelled, tiny_dataset):
    mod = load_benchmark("label_noise")
    res = mod.label_noise(FrameStore.open(labelled))
    assert set(res["levels"]) == {"0", "3"} and sum(r["frames"] for r in res["levels"].values()) == res["frames"]
    assert res["levels"]["0"]["mse"] < 1e-9 < 1e-2 < res["levels"]["3"]["mse"]
    with pytest.raises(DatasetError, match="--label"):
        mod.label_noise(FrameStore.open(tiny_dataset))
