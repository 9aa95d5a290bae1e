"""Collection: run a policy over a deterministic plan of scenes, in parallel, into a sink.

The plan is a pure function of (families, split, seed, difficulty): item ``i`` is family
``families[i % F]`` with scene seed ``seed + i``, so a longer run extends a shorter one and
``--resume`` simply continues at the first plan index not yet written. Every episode's
randomness (scene, exploration, depth noise) comes from its own seed, so the data do not depend
on the number of workers.

Simulation runs in worker processes (no GIL between envs; measured faster here than a thread
pool, see benchmarks/RESULTS.md); finished episodes come back in plan order and the writer in the
main process stores them while the workers simulate on. Episodes travel through files, not the
pool's pipe, so a worker never waits for the parent (busy writing, holding the GIL) to drain a 4 MB
episode. Measured with one worker: 0.84-0.87x the sim-only loop with files, 0.80x through the pipe.

Episodes end at the first obstacle contact by default (:data:`CONTACT_TERMINATES`), as the paper's
Phase 1 does; every episode records whether they did, and ``--resume`` refuses to mix the two.

With a ``labeler`` (``dwmp collect --label``), every frame also stores the exploration-free
privileged teacher's action for that state (``action.teacher``, shadowing the executed history as
DAgger's labels do): an exploring teacher's data keep their off-expert states, and a student
cloning them can imitate the expert's answer there rather than the noise that was executed.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import pickle
import shutil
import tempfile
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass
from pathlib import Path

from dwmp_data.episodes import PHASES, EpisodeData, EpisodeMeta, EpisodeRecorder
from dwmp_data.errors import DatasetError, MissingError, UsageError
from dwmp_data.policy import Policy
from dwmp_data.rollout import EpisodeResult, run_episode
from dwmp_data.sim.contacts import events_to_json
from dwmp_data.sim.env import EnvConfig, G1ObstacleEnv
from dwmp_data.sim.scenes import SceneRecord, check_split, make_scene, parse_families

#: ``dwmp collect``'s default: the paper's Phase 1 collects its pretraining data in an environment
#: that "resets when the robot collides with obstacles or reaches the target", so a dataset holds
#: no frames of a robot pushing through an obstacle, and a success in it is a clean one.
CONTACT_TERMINATES = True


@dataclass(frozen=True)
class PlanItem:
    index: int
    family: str
    split: str
    seed: int
    difficulty: float


@dataclass(frozen=True)
class CollectPlan:
    families: tuple[str, ...]
    split: str
    seed: int
    difficulty: float = 0.0

    def __post_init__(self):
        parse_families(list(self.families))
        check_split(self.split)
        if self.seed < 0:
            raise UsageError(f"seed must be non-negative, got {self.seed}")

    def item(self, i: int) -> PlanItem:
        return PlanItem(i, self.families[i % len(self.families)], self.split, self.seed + i, self.difficulty)

    def items(self, start: int, stop: int) -> list[PlanItem]:
        return [self.item(i) for i in range(start, stop)]


def parse_shard(text: str | None) -> tuple[int, int] | None:
    """``"K/N"`` (K in 0..N-1) -> (K, N); None for no sharding."""
    if text is None:
        return None
    try:
        k, n = (int(v) for v in text.split("/"))
    except ValueError:
        raise UsageError(f"--shard must look like K/N (e.g. 0/3), got {text!r}") from None
    if n < 1 or not 0 <= k < n:
        raise UsageError(f"--shard {text}: K must lie in 0..N-1 and N be at least 1")
    return k, n


def shard_range(episodes: int, shard: tuple[int, int] | None) -> range:
    """The plan items shard K of N holds: the K-th of N contiguous blocks of 0..episodes-1, so that
    merging the shards in order gives the unsharded plan order (and its content hash)."""
    if shard is None:
        return range(episodes)
    k, n = shard
    return range(k * episodes // n, (k + 1) * episodes // n)


def item_scene(item: PlanItem) -> SceneRecord:
    return make_scene(item.family, item.split, item.seed, item.difficulty)


def data_settings(env_cfg: EnvConfig, policy: Policy) -> str:
    """Every setting that changes what an episode holds, as canonical JSON: the whole env config
    (depth camera and its noise and latency, terminations, reward, walking policy gains) and the
    policy's exploration levels. Two runs with the same plan and these settings give the same data,
    so ``--resume`` refuses a run whose settings differ."""
    levels = getattr(policy, "levels", None)
    return json.dumps(
        {"env": asdict(env_cfg), "exploration": None if levels is None else sorted(int(v) for v in levels)},
        sort_keys=True,
        separators=(",", ":"),
    )


def _settings_diff(stored: str, wanted: str) -> list[str]:
    """``key: stored -> wanted`` for each leaf that differs (dotted keys)."""

    def leaves(x, pre=""):
        if isinstance(x, dict):
            return {k: v for key, val in x.items() for k, v in leaves(val, f"{pre}{key}.").items()}
        return {pre.rstrip("."): x}

    a, b = leaves(json.loads(stored)), leaves(json.loads(wanted))
    return [f"{k}: {a.get(k)!r} -> {b.get(k)!r}" for k in sorted(set(a) | set(b)) if a.get(k) != b.get(k)]


def episode_meta(
    item: PlanItem, scene: SceneRecord, res: EpisodeResult, policy: Policy, phase: str, env_cfg: EnvConfig
) -> EpisodeMeta:
    """The metadata of plan item ``item``'s episode (also ``vec_rollout``'s), with the settings it
    was simulated under (:func:`data_settings`)."""
    return EpisodeMeta(
        plan_index=item.index,
        family=item.family,
        split=item.split,
        seed=item.seed,
        difficulty=item.difficulty,
        scene=scene.to_json(),
        outcome=res.outcome,
        length=res.steps,
        policy_id=policy.policy_id,
        phase=phase,
        exploration=-1 if res.exploration is None else int(res.exploration),
        contact_steps=res.contact_steps,
        episode_return=res.episode_return,
        contact_terminates=env_cfg.contact_terminates,
        contacts=events_to_json(res.contacts),
        settings=data_settings(env_cfg, policy),
    )


def simulate(item: PlanItem, env: G1ObstacleEnv, policy: Policy, phase: str, labeler=None) -> EpisodeData:
    """One plan item -> one recorded episode; with a ``labeler`` (a :class:`PrivilegedTeacher` of
    its own), each frame also carries its label of that frame's observation."""
    scene = item_scene(item)
    rec = EpisodeRecorder(labelled=labeler is not None)
    on_step = rec
    if labeler is not None:
        labeler.reset(scene, item.seed)
        on_step = lambda obs, action, reward, info: rec(obs, action, reward, info, labeler.label(obs))
    res = run_episode(env, policy, scene, item.seed, on_step=on_step)
    return rec.finish(episode_meta(item, scene, res, policy, phase, env.cfg))


# ------------------------------------------------------------------ worker processes
_WORKER: dict = {}


def _worker_init(
    policy_factory: Callable[[], Policy], env_cfg: EnvConfig, phase: str, handoff: str, labeler_factory: Callable | None
) -> None:
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent handles Ctrl-C and stops the pool
    labeler = labeler_factory() if labeler_factory is not None else None
    _WORKER.update(env=G1ObstacleEnv(env_cfg), policy=policy_factory(), phase=phase, handoff=handoff, labeler=labeler)


def _worker_run(item: PlanItem) -> str:
    ep = simulate(item, _WORKER["env"], _WORKER["policy"], _WORKER["phase"], _WORKER["labeler"])
    path = os.path.join(_WORKER["handoff"], f"{item.index}.pkl")
    with open(path + ".tmp", "wb") as f:
        pickle.dump(ep, f, protocol=pickle.HIGHEST_PROTOCOL)
    os.replace(path + ".tmp", path)
    return path


def _take(path: str) -> EpisodeData:
    with open(path, "rb") as f:
        ep = pickle.load(f)
    os.unlink(path)
    return ep


def _start_pool(ctx, workers: int, initargs: tuple):
    """The worker pool, its processes started with SIGINT ignored: a terminal Ctrl-C reaches the whole
    process group, and a worker still importing (before ``_worker_init``) would print a traceback. An
    ignored signal stays ignored across the spawn's exec; the parent handles Ctrl-C and stops the pool."""
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread():
        return ctx.Pool(workers, initializer=_worker_init, initargs=initargs)
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        return ctx.Pool(workers, initializer=_worker_init, initargs=initargs)
    finally:
        signal.signal(signal.SIGINT, previous)


#: Episodes simulated ahead of the writer beyond one per worker: at most this many simulated but
#: unwritten episodes (~4 MB each) wait in the hand-off, and are what a Ctrl-C or a kill can lose.
#: Measured cold, one worker (benchmarks/collect_ahead.py, RESULTS.md): 8 is as fast as no bound,
#: 2 a few percent slower; the writer's ~3 s start (lerobot's import) is what short runs pay.
AHEAD = 8


def run_plan(
    items: list[PlanItem],
    policy_factory: Callable[[], Policy],
    env_cfg: EnvConfig,
    workers: int,
    phase: str = "teacher",
    handoff: Path | str | None = None,
    labeler_factory: Callable | None = None,
) -> Iterator[EpisodeData]:
    """Recorded episodes in plan order (labelled by a teacher of ``labeler_factory`` when given).
    ``workers=0`` simulates inline (no processes).

    The workers start at once, not at the first ``next()``: they simulate while the caller opens
    its dataset (importing lerobot alone takes ~3 s). At most ``workers + AHEAD`` episodes are in
    flight (simulating or waiting for the caller), each handed over as a file in ``handoff`` (a
    fresh temporary directory if None; removed when the iterator closes). Closing the iterator
    stops the workers."""
    if phase not in PHASES:
        raise UsageError(f"unknown phase {phase!r}; choose from {PHASES}")
    if workers < 0:
        raise UsageError(f"workers must be >= 0, got {workers}")
    if workers == 0:
        env, policy = G1ObstacleEnv(env_cfg), policy_factory()
        labeler = labeler_factory() if labeler_factory is not None else None
        return (simulate(item, env, policy, phase, labeler) for item in items)
    ctx = mp.get_context("spawn")  # fresh interpreters: no forked ONNX / torch thread state
    if handoff is None:
        handoff = tempfile.mkdtemp(prefix="dwmp-collect-")
    else:
        shutil.rmtree(handoff, ignore_errors=True)  # a killed run's leftovers (its lock is gone)
        Path(handoff).mkdir(parents=True)
    handoff = str(handoff)
    pool = _start_pool(ctx, workers, (policy_factory, env_cfg, phase, handoff, labeler_factory))
    todo = iter(items)

    def drain() -> Iterator[EpisodeData]:
        pending: deque = deque()

        def submit() -> None:
            item = next(todo, None)
            if item is not None:
                pending.append(pool.apply_async(_worker_run, (item,)))

        try:
            for _ in range(workers + AHEAD):
                submit()
            yield None  # primed below, so that close() (or garbage collection) always stops the pool
            while pending:
                path = pending.popleft().get()
                submit()  # before handing this one over: the freed worker starts the next at once
                yield _take(path)
            pool.close()
        finally:
            pool.terminate()
            pool.join()
            shutil.rmtree(handoff, ignore_errors=True)

    episodes = drain()
    next(episodes)
    return episodes


# ------------------------------------------------------------------ into a dataset
@dataclass
class CollectResult:
    written: int
    skipped: int  # already in the dataset (resume)
    frames: int
    interrupted: bool
    sim_write_s: float  # seconds the writer spent writing
    total: int = 0  # episodes in the dataset now (more than --episodes when it already held more)


def _plan_key(row_or_item) -> tuple:
    g = row_or_item.get if isinstance(row_or_item, dict) else lambda k: getattr(row_or_item, k)
    return (g("family"), g("split"), int(g("seed")), round(float(g("difficulty")), 6))


def _flag(contact_terminates) -> str:
    return "--contact-terminates" if contact_terminates else "--no-contact-terminates"


def pending_items(
    plan: CollectPlan,
    episodes: int,
    existing: list[dict],
    policy_id: str | None = None,
    contact_terminates: bool | None = None,
    settings: str | None = None,
) -> list[PlanItem]:
    """Plan items not yet in the dataset; refuses a dataset collected with other arguments
    (``policy_id``, ``contact_terminates``, ``settings`` from :func:`data_settings`: None accepts any).
    ``episodes`` may be a range of plan indices (a shard's share) rather than a count."""
    wanted = episodes if isinstance(episodes, range) else range(episodes)
    done = {}
    for row in existing:
        i = row.get("plan_index")
        if i is None or i < 0:
            raise DatasetError(
                "the dataset holds episodes that no collection plan produced (imported or merged); "
                "resume is only possible on a dataset written by dwmp collect"
            )
        if _plan_key(row) != _plan_key(plan.item(i)):
            raise DatasetError(
                f"episode {row['episode_index']} (plan index {i}: {_plan_key(row)}) does not match this "
                f"run's plan ({_plan_key(plan.item(i))}); resume with the original --scenes/--split/--seed/--difficulty"
            )
        if policy_id is not None and row.get("policy_id") != policy_id:
            raise DatasetError(f"the dataset was collected by {row.get('policy_id')!r}, not {policy_id!r}")
        stored = row.get("contact_terminates")
        if contact_terminates is not None and (stored is None or bool(stored) != contact_terminates):
            had = "does not record whether contact ended" if stored is None else f"was collected with {_flag(stored)}"
            raise DatasetError(
                f"the dataset {had} (episode {row['episode_index']}), this run has {_flag(contact_terminates)}; "
                "resume with the original flag, or collect into another --repo-id"
            )
        stored = row.get("settings")
        if settings is not None and stored != settings:
            diff = "it does not record its settings" if stored is None else "; ".join(_settings_diff(stored, settings))
            raise DatasetError(
                f"episode {row['episode_index']} was collected with other settings ({diff}); resume with the "
                "original --exploration/--depth-noise/--depth-latency options, or collect into another --repo-id"
            )
        if i in done:
            raise DatasetError(f"plan index {i} appears twice in the dataset (episodes {done[i]} and {row['episode_index']})")
        if isinstance(episodes, range) and i not in wanted:
            raise DatasetError(
                f"episode {row['episode_index']} is plan item {i}, outside this shard's items "
                f"{wanted.start}..{wanted.stop - 1}; resume with the original --shard and --episodes"
            )
        done[i] = row["episode_index"]
    return [plan.item(i) for i in wanted if i not in done]


def collect_to_dataset(
    plan: CollectPlan,
    episodes: int,
    policy_factory: Callable[[], Policy],
    env_cfg: EnvConfig,
    workers: int,
    path,
    repo_id: str,
    resume: bool = False,
    phase: str = "teacher",
    checkpoint_s: float = 10.0,
    on_episode=None,
    on_start=None,
    log=print,
    shard: tuple[int, int] | None = None,
    labeler_factory: Callable | None = None,
) -> CollectResult:
    """Collect ``episodes`` plan items into the LeRobot dataset at ``path`` (with ``shard`` (K, N):
    only the K-th contiguous share of them, a complete dataset of its own; see ``dwmp dataset merge``).
    ``labeler_factory``: every frame also stores that teacher's label (``action.teacher``); a dataset
    is labelled throughout or not at all (``--resume`` refuses to mix).

    Ctrl-C or SIGTERM stop cleanly: every finished episode is finalized and ``--resume`` continues.
    """

    from dwmp_data.lerobot_io import EpisodeWriter, episode_table
    from dwmp_data.signals import StopRequest

    if episodes < 1:
        raise UsageError(f"episodes must be >= 1, got {episodes}")
    path = Path(path)
    if resume and not path.exists():
        raise MissingError(f"--resume: {path} does not exist (drop --resume to create it)")
    probe = policy_factory() if resume else None
    probe_id = probe.policy_id if resume else None
    # Checks and crash recovery first; lerobot is opened once the workers are simulating.
    labelled = labeler_factory is not None
    writer = EpisodeWriter(
        path, repo_id, "resume" if resume else "create", checkpoint_s, log=log, lazy=True, teacher_action=labelled
    )
    existing = episode_table(path) if resume else []
    settings = data_settings(env_cfg, probe) if resume else None
    share = shard_range(episodes, shard)
    if not share:
        raise UsageError(f"shard {shard[0]}/{shard[1]} of {episodes} episodes holds none; use fewer shards or more --episodes")
    items = pending_items(plan, share if shard else episodes, existing, probe_id, env_cfg.contact_terminates, settings)
    skipped = len(share) - len(items)
    if on_start is not None:
        on_start(skipped)
    written = frames = 0
    # The hand-off lives beside the dataset (under its lock), not in the system temp directory: a
    # killed run's episodes in flight are removed by the next run, never leaked.
    handoff = path.with_name(f".{path.name}.handoff")
    shutil.rmtree(handoff, ignore_errors=True)
    simulated = run_plan(items, policy_factory, env_cfg, workers, phase, handoff=handoff, labeler_factory=labeler_factory)
    with StopRequest(on_request=lambda: log("stopping after the episode being simulated; it will be kept")) as stop:
        try:
            writer.open()
            for ep in simulated:
                writer.write(ep)
                written += 1
                frames += len(ep)
                if on_episode is not None:
                    on_episode(ep)
                if stop.requested:
                    break
        finally:
            simulated.close()
            writer.close()
    interrupted = stop.requested and written < len(items)
    return CollectResult(written, skipped, frames, interrupted, writer.stats.write_s, len(existing) + written)
