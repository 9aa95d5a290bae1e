"""Test setup: offline, caches in temp dirs, the real G1 assets (``dwmp assets`` installs them), and
synthetic model inputs from ``factories`` for the unit tests that need neither simulator nor assets."""

from __future__ import annotations

import importlib.util
import os
import sys
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("MPLBACKEND", "Agg")
# The tests' models are tiny: on a shared 2-core machine one torch thread trains them up to 6x faster
# than two (the Koopman eigenvalue fit: 57 vs 333 ms a step beside a training run), in this process
# and in the commands it starts. Set before torch is imported; a caller's own setting wins.
os.environ.setdefault("OMP_NUM_THREADS", "1")

import pytest

from dwmp_data import assets

BENCH = Path(__file__).resolve().parents[1] / "benchmarks"


def load_benchmark(name: str):
    """A benchmarks/ script as a module; its directory goes on sys.path, since the scripts import
    ``_record`` as they do when run."""
    if str(BENCH) not in sys.path:
        sys.path.insert(0, str(BENCH))
    spec = importlib.util.spec_from_file_location(f"bench_{name}", BENCH / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="session", autouse=True)
def _hf_home(tmp_path_factory):
    os.environ.setdefault("HF_HOME", str(tmp_path_factory.mktemp("hf_home")))
    os.environ.setdefault("DWMP_CACHE", str(tmp_path_factory.mktemp("frame_cache")))


@pytest.fixture(scope="session")
def g1_assets():
    """The installed assets; a clear failure (not a skip) when they are missing."""
    try:
        return assets.verify()
    except assets.AssetError as e:
        pytest.fail(f"{e}\n(the Makefile's `make test` runs `dwmp assets` first)")


@pytest.fixture
def normalizer():
    """The identity normaliser (see ``factories.make_normalizer``)."""
    from factories import make_normalizer

    return make_normalizer()


@pytest.fixture
def synthetic_windows():
    """Sampler-shaped windows (B=2, T=6, 16x16 depth), the second with 2 padded steps."""
    from factories import make_windows

    return make_windows(2, 6, (16, 16), seed=0, pad=[0, 2])


@pytest.fixture
def synthetic_batch(synthetic_windows, normalizer):
    from dwmp_models.batch import Batch

    return Batch.from_windows(synthetic_windows, normalizer)


@pytest.fixture
def synthetic_episode():
    """A short consistent ``EpisodeData`` at the wire format's depth size, for writer/IO tests."""
    from factories import make_episode

    return make_episode(8, seed=0)


TINY = dict(families=("ceil", "narrow"), split="seen", seed=0, episodes=4)


class BlindWalker:
    """A policy that walks straight ahead on the walking policy, blind to obstacles: it touches any
    slit narrower than the robot (0.56 m), whatever the teacher learns to do."""

    policy_id = "test/blind-walker"

    def __init__(self):
        from dwmp_data.teachers.walking import WalkingController

        self.walk = WalkingController()

    def reset(self, scene, seed):
        self.walk.reset()

    def act(self, obs):
        import numpy as np

        return self.walk.act(obs.state, np.array([0.5, 0.0, 0.0]))

    @property
    def gait_phase(self):
        return self.walk.phase


def collect_env():
    """The env ``dwmp collect`` runs with by default (depth on, episodes end at the first contact)."""
    from dwmp_data.collect import CONTACT_TERMINATES
    from dwmp_data.sim.env import EnvConfig

    return EnvConfig(contact_terminates=CONTACT_TERMINATES)


def collect_tiny(path, workers: int = 0, episodes: int = TINY["episodes"]):
    """A small real dataset: the privileged teacher with all exploration levels, written by dwmp
    with ``dwmp collect``'s defaults (the CLI's data must hash the same)."""
    from cli.policies import policy_factory
    from dwmp_data.collect import CollectPlan, collect_to_dataset

    plan = CollectPlan(TINY["families"], TINY["split"], TINY["seed"])
    return collect_to_dataset(
        plan, episodes, policy_factory("teacher", "all"), collect_env(), workers, path, "local/tiny", log=lambda *_: None
    )


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory, g1_assets):
    path = tmp_path_factory.mktemp("datasets") / "local" / "tiny"
    collect_tiny(path)
    return path


@pytest.fixture(scope="session")
def tiny_hash(tiny_dataset):
    from dwmp_data.dataset_check import content_hash

    return content_hash(tiny_dataset)
