"""N environments in lockstep, one batched policy call per control step (the student, issue 10).

Why: the student's networks batch across environments, and ``mujoco.mj_step`` and onnxruntime
release the GIL, so a thread pool stepping a batch of envs beats one env per process on few cores
(docs/g1_facts.md §7). Each control step the policy acts once for every active slot, in the calling
thread, while worker threads have each slot's own privileged teacher label the same observation
(DAgger, :meth:`PrivilegedTeacher.label`); then the calling thread and the workers step the envs
and record the frames. The env runs its own gait clock (``env.step(action, None)``): the student
carries the env's clock, never a teacher's. Observations are shared with the labelers: a policy
must not modify them.

A slot that ends an episode takes the next plan item. Every episode's randomness comes from its
own plan seed (``env.reset(scene, seed)``, ``policy.reset(slot, scene, seed)``, the labeler's
``reset(scene, seed)``), so the episodes do not depend on ``envs`` or ``threads``, and equal
:func:`dwmp_data.collect.simulate`'s for a single-env policy that acts alike on the env's clock.
"""

from __future__ import annotations

from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from contextlib import nullcontext
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from dwmp_data.collect import PlanItem, episode_meta, item_scene
from dwmp_data.episodes import PHASES, EpisodeData, EpisodeRecorder
from dwmp_data.errors import UsageError
from dwmp_data.rollout import EpisodeResult
from dwmp_data.sim.env import EnvConfig, G1ObstacleEnv, Observation, StepInfo
from dwmp_data.sim.scenes import SceneRecord
from dwmp_data.spec import ACTION
from dwmp_data.teachers.teacher import PrivilegedTeacher


@runtime_checkable
class BatchPolicy(Protocol):
    """A policy acting for several env slots at once.

    Optionally, ``exploration(slot) -> int | None`` gives the exploration level of the slot's
    current episode (recorded in ``episode.exploration``; -1 without the method or for None).
    """

    #: A short, stable id recorded with every episode (e.g. ``student/dwmp``).
    policy_id: str

    def reset(self, slot: int, scene: SceneRecord, seed: int) -> None:
        """A new episode starts in env slot ``slot``; ``seed`` drives any randomness of it."""

    def act(self, slots: list[int], obs: list[Observation]) -> np.ndarray:
        """(len(slots), 29) absolute joint targets, row i for ``slots[i]`` (ascending; a subset of
        the slots once the plan runs out)."""


@dataclass
class _Running:
    """One slot's episode in progress."""

    item: PlanItem
    position: int  # in the caller's item list
    scene: SceneRecord
    obs: Observation
    rec: EpisodeRecorder
    mix: np.random.Generator
    total: float = 0.0
    label: np.ndarray | None = None  # the teacher's label of ``obs``
    info: StepInfo | None = None  # of the last step
    ended: bool = False


class TeacherBatchPolicy:
    """A :class:`PrivilegedTeacher` per env slot behind :class:`BatchPolicy`: the sim-only side of
    the throughput benchmark (same env count as the student) and a deterministic policy for tests.

    ``shadow=False``: ``teacher.act`` (its exploration; its walking clock stays internal, the env
    runs its own). ``shadow=True``: ``teacher.label``, the exploration-free expert on the executed
    history, i.e. exactly what a labeler says for the same state. The teachers act one after the
    other in the calling thread (a pool of their own measured slower: their Python holds the GIL).
    """

    def __init__(self, make_teacher: Callable[[], PrivilegedTeacher], shadow: bool = False):
        self.make_teacher, self.shadow = make_teacher, shadow
        self.teachers: dict[int, PrivilegedTeacher] = {0: make_teacher()}
        self.policy_id = self.teachers[0].policy_id

    def reset(self, slot: int, scene: SceneRecord, seed: int) -> None:
        if slot not in self.teachers:
            self.teachers[slot] = self.make_teacher()
        self.teachers[slot].reset(scene, seed)

    def exploration(self, slot: int) -> int | None:
        return None if self.shadow else self.teachers[slot].exploration

    def act(self, slots: list[int], obs: list[Observation]) -> np.ndarray:
        assert len(slots) == len(obs), (len(slots), len(obs))
        teachers = [self.teachers[s] for s in slots]
        return np.stack([t.label(o) if self.shadow else t.act(o) for t, o in zip(teachers, obs)])


def run_episodes(
    policy: BatchPolicy,
    items: list[PlanItem],
    env_cfg: EnvConfig = EnvConfig(),
    envs: int = 1,
    threads: int = 2,
    labeler: Callable[[], PrivilegedTeacher] | None = None,
    phase: str = "student",
    on_episode: Callable[[EpisodeData], None] | None = None,
    stop: Callable[[], bool] | None = None,
    beta: float = 0.0,
) -> list[EpisodeData]:
    """Simulate ``items`` on ``envs`` lockstep env slots; the episodes in the order of ``items``.

    ``labeler``: a factory of the privileged teacher each slot labels its states with (one instance
    per slot); the episodes then carry ``teacher_action``. ``on_episode`` sees each episode as it
    ends (in the order they end). ``stop`` is polled after every control step (e.g.
    ``lambda: req.requested`` of the caller's :class:`dwmp_data.signals.StopRequest`): once true,
    the episodes in progress are dropped and the finished ones returned, in item order.

    ``beta`` (DAgger's mixture, Ross et al. 2011): each step executes the teacher's label instead of
    the policy's action with this probability, drawn from the episode's own seed; the recorded
    ``action`` is what was executed. It keeps an early student's states near the teacher's.
    """
    if phase not in PHASES:
        raise UsageError(f"unknown phase {phase!r}; choose from {PHASES}")
    if not 0.0 <= beta <= 1.0 or (beta > 0 and labeler is None):
        raise UsageError(f"beta must be in [0, 1] and needs a labeler, got beta={beta}")
    if envs < 1 or threads < 1:
        raise UsageError(f"envs and threads must be >= 1, got envs={envs}, threads={threads}")
    n_slots = min(envs, len(items))
    sims = [G1ObstacleEnv(env_cfg) for _ in range(n_slots)]
    labelers = [labeler() for _ in range(n_slots)] if labeler is not None else None
    queue = list(enumerate(items))[::-1]  # popped from the end: item order
    running: dict[int, _Running] = {}
    finished: dict[int, EpisodeData] = {}

    def start(slot: int, position: int, item: PlanItem) -> _Running:
        """Pool side of a slot's new episode (scene build, env and labeler reset)."""
        scene = item_scene(item)
        obs = sims[slot].reset(scene, seed=item.seed)
        if labelers is not None:
            labelers[slot].reset(scene, item.seed)
        mix = np.random.default_rng([item.seed, 15485863])
        return _Running(item, position, scene, obs, EpisodeRecorder(labelled=labelers is not None), mix)

    def label(slot: int) -> None:
        """Pool side: the slot's teacher labels the observation the policy is acting on."""
        running[slot].label = labelers[slot].label(running[slot].obs)

    def step(slot: int, action: np.ndarray) -> None:
        """Pool side of one control step of a slot: step, record."""
        ep = running[slot]
        if beta > 0 and ep.mix.random() < beta:
            action = ep.label
        nxt, reward, terminated, truncated, info = sims[slot].step(action, None)
        ep.total += reward
        ep.rec(ep.obs, action, reward, info, ep.label)
        ep.obs, ep.info, ep.ended = nxt, info, terminated or truncated

    def finish(slot: int) -> None:
        ep = running.pop(slot)
        info = ep.info
        level = policy.exploration(slot) if hasattr(policy, "exploration") else None
        res = EpisodeResult(
            ep.scene.family,
            ep.scene.split,
            ep.scene.seed,
            info.outcome,
            sims[slot].step_count,
            info.contact_steps,
            float(ep.total),
            level,
            sims[slot].contact_events(),
        )
        data = ep.rec.finish(episode_meta(ep.item, ep.scene, res, policy, phase, env_cfg))
        finished[ep.position] = data
        if on_episode is not None:
            on_episode(data)

    # threads - 1 workers: the calling thread steps a share of the envs itself (one hand-off fewer)
    with ThreadPoolExecutor(threads - 1) if threads > 1 else nullcontext() as pool:

        def spread(fn: Callable, jobs: list[tuple]) -> list[Future]:
            """``fn(*job)`` for every job on the workers, one interleaved chunk each; with no workers,
            right here (done on return)."""
            if pool is None:
                _run_chunk(fn, jobs)
                return []
            n = threads - 1
            return [pool.submit(_run_chunk, fn, jobs[i::n]) for i in range(min(n, len(jobs)))]

        def each(fn: Callable, jobs: list[tuple]) -> None:
            """``fn(*job)`` for every job, in ``threads`` interleaved chunks: one here, the rest on the workers."""
            chunks = [jobs[i::threads] for i in range(min(threads, len(jobs)))]
            futures = [pool.submit(_run_chunk, fn, c) for c in chunks[1:]] if pool is not None else []
            for c in chunks[:1] if pool is not None else chunks:
                _run_chunk(fn, c)
            for f in futures:
                f.result()

        def refill(free: list[int]) -> None:
            """Give each free slot the next item: envs (and labelers) reset in parallel, then the policy."""
            jobs = [(slot, *queue.pop()) for slot in free if queue]
            each(lambda slot, pos, item: running.__setitem__(slot, start(slot, pos, item)), jobs)
            for slot, _, item in jobs:
                policy.reset(slot, running[slot].scene, item.seed)

        refill(list(range(n_slots)))
        while running:
            slots = sorted(running)
            # the workers label the observations while the policy acts on them here
            labelling = spread(label, [(s,) for s in slots]) if labelers is not None else []
            actions = np.asarray(policy.act(slots, [running[s].obs for s in slots]), dtype=np.float64)
            assert actions.shape == (len(slots), ACTION.size), f"act gave {actions.shape} for {len(slots)} slots"
            for f in labelling:
                f.result()
            each(step, list(zip(slots, actions)))
            ended = [s for s in slots if running[s].ended]
            for s in ended:
                finish(s)
            if stop is not None and stop():
                break
            refill(ended)
    return [finished[p] for p in sorted(finished)]


def _run_chunk(fn: Callable, jobs: list[tuple]) -> None:
    for job in jobs:
        fn(*job)
