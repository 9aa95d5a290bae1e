"""Training the bar residual with PPO (rsl-rl-lib), in the project's own MuJoCo world (issue 12).

The environment is the teacher's own loop: :class:`~dwmp_data.sim.env.G1ObstacleEnv` on a one-bar
scene, the privileged teacher walking with the residual's action applied near the bar
(:meth:`PrivilegedTeacher.act` with ``residual=``). An episode ends where the family's episodes
do, at the target 1.0-1.8 m past the bar (``crossed``, or ``touched`` if anything touched the bar
on the way; the residual's hand-back and the stop at the target are part of it: ending at the bar
taught a run at it that fell after the hand-back), at a fall, or at a stall. Bars are drawn over both splits' bands (radius, yaw, lateral offset) at a
difficulty that grows as the residual succeeds (a curriculum), from 0.9-2.6 m ahead: a standing
start close to the bar and an arrival at walking speed both occur.

Environments run in worker processes (the GIL-bound teacher and env code does not parallelise in
threads); rsl-rl's PPO runs in the calling process on the CPU.
"""

from __future__ import annotations

import contextlib
import json
import math
import multiprocessing as mp
import pickle
import shutil
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from dwmp_data.errors import UsageError
from dwmp_data.settings import check_choice, check_settings, setting
from dwmp_data.sim.env import EnvConfig, G1ObstacleEnv
from dwmp_data.sim.scenes import FAMILY_COMPONENTS, Component, SceneRecord, make_scene, parse_families
from dwmp_data.spec import CONTROL_HZ, PRIVILEGED, STATE
from dwmp_data.teachers import bar_residual as br
from dwmp_data.teachers.teacher import PrivilegedTeacher, TeacherConfig

DT = 1.0 / CONTROL_HZ
CLEARANCE_OF = ("foot", "sole")  # a foot's nearest collision capsule, or its central sole capsule alone


@dataclass(frozen=True)
class BarRewardConfig:
    """Per-second weights (times the control step), per-step contact and terminal rewards.

    Contacts do not end a training episode: with the paper's Phase-1 reset on contact, stopping
    before the bar (a penalty later, discounted) paid better than trying; here every step in contact
    costs, crossing cleanly pays most, crossing after a touch pays less, and a stall ends the episode.
    """

    progress: float = setting(2.0, "x forward speed along the bar's normal (clipped to [-0.5, 1] m/s), per second.", min=0)
    alive: float = setting(0.0, "per second upright (0: standing before the bar must not pay).", min=0)
    clearance: float = setting(4.0, "penalty x sum over feet of exp(-clearance / clearance-scale), per second.", min=0)
    clearance_scale: float = setting(0.03, "m: how near the bar a foot starts to cost.", min=1e-4)
    clearance_of: str = setting(
        "foot",
        "a foot's clearance: foot (its nearest collision capsule: a yawed or rolled foot's toe corners clip the bar "
        "first) or sole (the central sole capsule alone, as runs before 2026-12-21 had it).",
    )
    overspeed: float = setting(
        0.0,
        "penalty x (speed along the bar's normal - overspeed-mps)^2 above it, per second (a residual that runs at the "
        "bar arrives at the next obstacle before its posture has settled).",
        min=0,
    )
    overspeed_mps: float = setting(0.8, "m/s: the speed above which overspeed costs (the walking policy walks ~0.5).", min=0)
    action: float = setting(0.5, "penalty x mean squared residual action, per second.", min=0)
    action_rate: float = setting(0.5, "penalty x mean squared change of the residual action, per second.", min=0)
    tilt: float = setting(2.0, "penalty x |gravity_xy|^2 in the pelvis frame, per second.", min=0)
    crossed: float = setting(20.0, "terminal reward: at the scene's target past the bar, no obstacle touched on the way.", min=0)
    crossed_touched: float = setting(
        5.0,
        "terminal reward: at the target, having touched an obstacle (the bar, or a multi-obstacle scene's ceiling or slit).",
        min=0,
    )
    contact: float = setting(
        0.5,
        "penalty per control step with an obstacle contact (training goes on through it: a terminal penalty taught stopping before the bar).",
        min=0,
    )
    fall: float = setting(10.0, "terminal penalty: a fall.", min=0)
    stall: float = setting(
        10.0, "terminal penalty: less than stall-m of progress in stall-s (stopping before the bar is no way out).", min=0
    )
    stall_m: float = setting(0.15, "m of progress along the bar's normal that must be made ...", min=0)
    stall_s: float = setting(2.5, "... within this many seconds.", min=0.1)

    def __post_init__(self):
        check_settings(self)
        check_choice(self.clearance_of, CLEARANCE_OF, "clearance_of")


@dataclass(frozen=True)
class BarTrainConfig:
    envs: int = setting(64, "environments stepped in lockstep (split over --workers processes).", min=1)
    workers: int = setting(
        2,
        "environment processes (one per core is best; what is trained does not depend on it, so --resume may change it).",
        min=1,
    )
    steps_per_env: int = setting(24, "steps per environment per PPO iteration.", min=1)
    iterations: int = setting(1500, "PPO iterations in all (a resumed run continues to this).", min=1)
    seed: int = setting(0, "seeds the scenes, the environments and the networks.", min=0)
    max_episode_s: float = setting(12.0, "s: an episode that has not crossed by then is cut (a time-out, bootstrapped).", min=1)
    scenes: str = setting(
        "bar",
        "scene families trained in, comma-separated, each with a bar: bar (one bar, the start drawn start-min..start-max "
        "before it), mbar, mceilbar (the family's own scenes: the arrival after a ceiling or slit and the hand-back "
        "before one are learnt too).",
    )
    start_min: float = setting(0.9, "m: nearest start to the bar's axis.", min=0.3)
    start_max: float = setting(2.6, "m: farthest start to the bar's axis (arrivals at walking speed).", min=0.3)
    #: Curriculum over a level L: bars drawn at levels U(L - spread, L) (a level 0 with p_easy once
    #: L > 0); a level d >= 0 is the scene difficulty d, a level d < 0 the easiest bar lowered by
    #: -d * 0.1 m (a speed bump). L grows by d_step when the last ``window`` episodes near L
    #: crossed at a rate >= promote.
    d_start: float = setting(0.0, "first curriculum level (< 0: the easiest bar lowered by -level x 0.1 m).", min=-0.8, max=1.0)
    d_final: float = setting(1.0, "last curriculum level (1.0: the hard 0.18 m bar).", min=-0.8, max=1.0)
    d_step: float = setting(0.05, "curriculum step.", min=0.0)
    spread: float = setting(0.5, "levels are drawn from [L - spread, L].", min=0.0)
    p_easy: float = setting(0.3, "share of episodes at level 0 (the default difficulty) once L > 0.", min=0.0, max=1.0)
    window: int = setting(200, "episodes the promotion rate is taken over.", min=1)
    promote: float = setting(0.3, "clean crossing rate that moves the curriculum on.", min=0.0, max=1.0)
    save_every: int = setting(50, "iterations between checkpoints (last.pt, model_N.pt, residual.onnx).", min=1)
    learning_rate: float = setting(1e-3, "PPO learning rate (adapted to a KL of 0.01).", min=0.0)
    entropy_coef: float = setting(0.0, "PPO entropy bonus (0.005 let the action noise grow and the robot fall more).", min=0.0)
    init_std: float = setting(0.3, "initial action noise (action units).", min=0.0)
    std_max: float = setting(
        0.0,
        "cap on the action noise's std (action units; 0: none). A std of 0.25 is ~0.1 rad on each leg joint every "
        "20 ms, enough on its own to clip a bar; the cap also holds a network taken over with --init-from (its std parameter is clipped to it).",
        min=0.0,
    )
    hidden: tuple[int, ...] = setting((256, 128, 64), "hidden layer sizes of actor and critic.")
    reward: BarRewardConfig = field(default_factory=BarRewardConfig)
    residual: br.BarResidualConfig = field(default_factory=br.BarResidualConfig)
    walking_policy: str = setting("fastsac", "the walking policy under the residual.")

    def __post_init__(self):
        check_settings(self)
        if self.workers > self.envs:
            raise UsageError(
                f"--workers {self.workers} is more than --envs {self.envs}: each worker process needs an environment"
            )
        without = [f for f in parse_families(self.scenes) if "bar" not in FAMILY_COMPONENTS[f]]
        if without:
            raise UsageError(f"the bar residual trains only in scenes with a bar; {', '.join(without)} has none")

    @property
    def families(self) -> tuple[str, ...]:
        return tuple(parse_families(self.scenes))


def training_scene(rng: np.random.Generator, level: float, cfg: BarTrainConfig) -> SceneRecord:
    """A training scene at a curriculum ``level`` (see :class:`BarTrainConfig`) from either split's
    bands, its family drawn from ``cfg.scenes``: for ``bar`` one bar ``start_min..start_max`` ahead,
    for a multi-obstacle family that family's own scene; a level < 0 lowers its bar."""
    split = "seen" if rng.random() < 0.5 else "unseen"
    families = cfg.families
    # One family draws nothing: a one-bar run's scenes stay those of the runs before --scenes existed.
    family = families[int(rng.integers(0, len(families)))] if len(families) > 1 else families[0]
    base = make_scene(family, split, int(rng.integers(0, 2**31 - 1)), float(max(level, 0.0)))
    drop = 0.1 * min(level, 0.0)
    if family != "bar":
        parts = tuple(_lowered(c, drop) for c in base.components)
        return SceneRecord(family, split, base.seed, base.difficulty, parts, base.target)
    bar = base.components[0]
    heading = bar.normal
    shift = float(rng.uniform(cfg.start_min, cfg.start_max)) - float(np.asarray(bar.center) @ heading)
    center = np.asarray(bar.center) + heading * shift
    target = np.asarray(base.target[:2]) + heading * shift  # as far past the bar as in the family's scenes
    moved = _lowered(Component(bar.kind, (float(center[0]), float(center[1])), bar.yaw, bar.params), drop)
    return SceneRecord("bar", split, base.seed, base.difficulty, (moved,), (float(target[0]), float(target[1]), 0.0))


def _lowered(c: Component, drop: float) -> Component:
    """``c``, a bar lowered by ``-drop`` m (drop <= 0; other components as they are)."""
    if c.kind != "bar" or drop == 0.0:
        return c
    return Component(c.kind, c.center, c.yaw, {**c.params, "axis_z": c.params["axis_z"] + drop})


def step_reward(
    w: BarRewardConfig, v: float, clear: np.ndarray, a: np.ndarray, prev: np.ndarray, gravity_b: np.ndarray, contact: bool
) -> float:
    """One control step's reward before the terminal ones: ``v`` m/s along the bar's normal, ``clear``
    (2,) each foot's clearance, ``a`` / ``prev`` this and the last residual action."""
    return (
        w.progress * min(max(v, -0.5), 1.0)
        + w.alive
        - w.clearance * float(np.exp(-np.maximum(clear, 0.0) / w.clearance_scale).sum())
        - w.overspeed * max(v - w.overspeed_mps, 0.0) ** 2
        - w.action * float(np.mean(a**2))
        - w.action_rate * float(np.mean((a - prev) ** 2))
        - w.tilt * float(gravity_b[0] ** 2 + gravity_b[1] ** 2)
    ) * DT - w.contact * float(contact)


class _Slot:
    """One environment of a worker: env, teacher, its episode's bar and bookkeeping."""

    def __init__(self, cfg: BarTrainConfig, seed: int):
        self.cfg = cfg
        self.env = G1ObstacleEnv(EnvConfig(render_depth=False, contact_terminates=False, walking_policy=cfg.walking_policy), seed)
        self.teacher = PrivilegedTeacher(
            TeacherConfig(walking_policy=cfg.walking_policy, bar_residual=None, residual=cfg.residual)
        )
        self.rng = np.random.default_rng([seed, 4241])
        self.max_steps = int(round(cfg.max_episode_s * CONTROL_HZ))

    def reset(self, d_max: float) -> np.ndarray:
        c = self.cfg
        if d_max > 0 and self.rng.random() < c.p_easy:
            d = 0.0
        else:
            d = float(self.rng.uniform(max(d_max - c.spread, min(c.d_start, 0.0)), d_max))
        self.scene = training_scene(self.rng, d, c)
        self.bar = next(c for c in self.scene.components if c.kind == "bar")
        seed = int(self.rng.integers(0, 2**31 - 1))
        self.obs = self.env.reset(self.scene, seed)
        self.teacher.reset(self.scene, seed)
        self.steps = 0
        self.s = br.bar_frame(self.bar, PRIVILEGED.get(self.obs.privileged, "base_pos_w"))[0]
        self.prev = np.zeros(br.ACTION.size)
        self.difficulty = d
        self.history = [self.s]
        self.touched = False
        return self._input()

    def _input(self) -> np.ndarray:
        self.soles = self.teacher.soles(self.obs)
        return self.teacher.residual_input(self.obs, self.bar, self.soles)

    def prepare(self, action: np.ndarray) -> np.ndarray:
        """The walking policy's input for this step, the residual's ``action`` applied."""
        self.a = np.clip(action, -self.cfg.residual.clip, self.cfg.residual.clip)
        return self.teacher.prepare(self.obs, residual=self.a)

    def step(self, raw: np.ndarray, d_max: float) -> tuple[np.ndarray, float, bool, bool, str | None, float]:
        """Step with the walking policy's output ``raw`` for the prepared step."""
        w, a = self.cfg.reward, self.a
        q = self.teacher.finish(raw)
        self.obs, _, terminated, _, info = self.env.step(q, self.teacher.gait_phase)
        self.steps += 1
        x = self._input()
        s = float(br.OBS.get(x, "bar")[0])
        v = (s - self.s) / DT
        self.s = s
        g = STATE.get(self.obs.state, "gravity_b")
        if w.clearance_of == "foot":
            ends, radius = self.teacher.feet()
            clear = br.sole_clearance(ends, self.bar, radius).min(axis=1)
        else:
            clear = br.sole_clearance(self.soles, self.bar)
        r = step_reward(w, v, clear, a, self.prev, g, info.contact)
        self.touched |= info.contact
        self.prev = a
        self.history.append(s)
        window = int(round(w.stall_s * CONTROL_HZ))
        # Only where the residual acts: past the hand-back the planner slows to the target on its own,
        # and before the zone (a multi-obstacle scene's ceiling or slit) the teacher walks unchanged.
        zone = -self.cfg.residual.before <= s < self.cfg.residual.after
        stalled = zone and len(self.history) > window and s - self.history[-1 - window] < w.stall_m
        over = info.outcome == "success"  # the target, past the bar
        outcome = None
        if info.outcome == "fall":
            outcome = "fall"
            r -= w.fall
        elif stalled:
            outcome = "stall"
            r -= w.stall
        elif over:
            outcome = "touched" if self.touched else "crossed"
            r += w.crossed_touched if self.touched else w.crossed
        elif terminated or self.steps >= self.max_steps:
            outcome = "timeout"
        done = outcome is not None
        timeout = outcome == "timeout"
        difficulty = self.difficulty
        if done:
            x = self.reset(d_max)
        return x, r, done, timeout, outcome, difficulty


def _worker(conn, cfg: BarTrainConfig, seeds: list[int]) -> None:
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent handles Ctrl-C and closes us
    from dwmp_data.teachers.walking import batched_session

    slots = [_Slot(cfg, s) for s in seeds]
    walking = batched_session(cfg.walking_policy)
    name = walking.get_inputs()[0].name
    while True:
        msg = conn.recv()
        if msg[0] == "reset":
            conn.send(np.stack([sl.reset(msg[1]) for sl in slots]))
        elif msg[0] == "step":
            _, actions, d_max = msg
            x = np.stack([sl.prepare(a) for sl, a in zip(slots, actions)]).astype(np.float32)
            raw = walking.run(None, {name: x})[0]
            out = [sl.step(r, d_max) for sl, r in zip(slots, raw)]
            conn.send(
                (
                    np.stack([o[0] for o in out]),
                    np.array([o[1] for o in out]),
                    np.array([o[2] for o in out]),
                    np.array([o[3] for o in out]),
                    [(o[4], o[5]) for o in out if o[4] is not None],
                )
            )
        elif msg[0] == "close":
            conn.close()
            return


class BarVecEnv:
    """rsl-rl's VecEnv over worker processes of :class:`_Slot` environments."""

    def __init__(self, cfg: BarTrainConfig):
        import torch

        self.cfg = cfg
        self.num_envs = cfg.envs
        self.num_actions = br.ACTION.size
        self.max_episode_length = int(round(cfg.max_episode_s * CONTROL_HZ))
        self.device = "cpu"
        self.episode_length_buf = torch.zeros(cfg.envs, dtype=torch.long)
        self.d_max = cfg.d_start  # train() sets a resumed run's level
        self.recent: list[tuple[str, float]] = []  # (outcome, difficulty) of finished episodes, newest last
        self.finished = 0
        ctx = mp.get_context("spawn")
        seeds = np.array_split(np.arange(cfg.envs) + 1000 * cfg.seed, cfg.workers)
        self._conns, self._procs = [], []
        for part in seeds:
            parent, child = ctx.Pipe()
            p = ctx.Process(target=_worker, args=(child, cfg, [int(s) for s in part]), daemon=True)
            p.start()
            self._conns.append(parent)
            self._procs.append(p)
        self._split = np.cumsum([len(p) for p in seeds])[:-1]
        for c in self._conns:
            c.send(("reset", self.d_max))
        self._obs = torch.as_tensor(np.concatenate([c.recv() for c in self._conns]), dtype=torch.float32)

    def get_observations(self):
        from tensordict import TensorDict

        return TensorDict({"policy": self._obs}, batch_size=[self.num_envs])

    def step(self, actions):
        import torch

        acts = np.split(actions.detach().cpu().numpy().astype(float), self._split)
        for c, a in zip(self._conns, acts):
            c.send(("step", a, self.d_max))
        parts = [c.recv() for c in self._conns]
        self._obs = torch.as_tensor(np.concatenate([p[0] for p in parts]), dtype=torch.float32)
        rew = torch.as_tensor(np.concatenate([p[1] for p in parts]), dtype=torch.float32)
        done = np.concatenate([p[2] for p in parts])
        timeout = torch.as_tensor(np.concatenate([p[3] for p in parts]))
        self.episode_length_buf += 1
        self.episode_length_buf[torch.as_tensor(done)] = 0
        for p in parts:
            self.recent += p[4]
            self.finished += len(p[4])
        self._curriculum()
        return self.get_observations(), rew, torch.as_tensor(done, dtype=torch.long), {"time_outs": timeout}

    def _curriculum(self) -> None:
        c = self.cfg
        if len(self.recent) < c.window:
            return
        self.recent = self.recent[-c.window :]
        hard = [o for o, d in self.recent if d > self.d_max - self.cfg.spread / 2]
        if hard and sum(o == "crossed" for o in hard) / len(hard) >= c.promote and self.d_max < c.d_final:
            self.d_max = min(c.d_final, self.d_max + c.d_step)
            self.recent = []

    def rates(self) -> dict[str, float]:
        n = max(len(self.recent), 1)
        return {k: sum(o == k for o, _ in self.recent) / n for k in ("crossed", "touched", "fall", "stall", "timeout")}

    def close(self) -> None:
        for c in self._conns:
            with contextlib.suppress(BrokenPipeError, OSError):
                c.send(("close",))
        for p in self._procs:
            p.join(timeout=5)
            if p.is_alive():
                p.terminate()


def runner_config(cfg: BarTrainConfig) -> dict:
    """rsl-rl's OnPolicyRunner configuration for the residual."""
    return {
        "num_steps_per_env": cfg.steps_per_env,
        "save_interval": cfg.save_every,
        "obs_groups": {"actor": ["policy"], "critic": ["policy"]},
        "algorithm": {
            "class_name": "PPO",
            "num_learning_epochs": 5,
            "num_mini_batches": 4,
            "clip_param": 0.2,
            "gamma": 0.99,
            "lam": 0.95,
            "value_loss_coef": 1.0,
            "entropy_coef": cfg.entropy_coef,
            "learning_rate": cfg.learning_rate,
            "max_grad_norm": 1.0,
            "schedule": "adaptive",
            "desired_kl": 0.01,
        },
        "actor": {
            "class_name": "MLPModel",
            "hidden_dims": list(cfg.hidden),
            "activation": "elu",
            "obs_normalization": True,
            "distribution_cfg": {
                "class_name": "GaussianDistribution",
                "init_std": cfg.init_std,
                "std_type": "scalar",
                **({"std_range": (1e-6, cfg.std_max)} if cfg.std_max > 0 else {}),
            },
        },
        "critic": {"class_name": "MLPModel", "hidden_dims": list(cfg.hidden), "activation": "elu", "obs_normalization": True},
    }


def export_onnx(runner, path: Path) -> None:
    """The actor's mean (its observation normaliser included) as one self-contained ONNX file."""
    import onnx

    runner.export_policy_to_onnx(str(path.parent), path.name + ".tmp")
    tmp = path.parent / (path.name + ".tmp")
    model = onnx.load(str(tmp))  # pulls in the external weights file, if torch wrote one
    onnx.save(model, str(tmp), save_as_external_data=False)
    (path.parent / (path.name + ".tmp.data")).unlink(missing_ok=True)
    tmp.replace(path)


def _std_param(runner):
    """The actor's Gaussian and its scalar std parameter (None for another parametrisation)."""
    dist = getattr(runner.alg.get_policy(), "distribution", None)
    return dist, getattr(dist, "std_param", None)


def _cap_std(runner, cfg: BarTrainConfig) -> None:
    """Hold the std parameter itself at or below ``std_max``: above it the clamp passes no gradient, so
    a parameter left there (a network taken over, Adam's momentum) could never come back down."""
    import torch

    _, p = _std_param(runner)
    if cfg.std_max > 0 and p is not None:
        with torch.no_grad():
            p.clamp_(max=cfg.std_max)


def _policy_std(runner) -> float:
    """The mean std the actor samples with (its parameter clamped to the distribution's range)."""
    dist, p = _std_param(runner)
    return math.nan if p is None else float(p.detach().clamp(*dist.std_range).mean())


def train(cfg: BarTrainConfig, out: Path, resume: bool = False, progress=None, init_from: Path | None = None) -> dict:
    """Train (or continue) a residual in ``out``: ``model_<it>.pt`` checkpoints, ``last.pt``,
    ``metrics.jsonl`` (one line per iteration), ``residual.onnx`` (the last actor) and
    ``residual_<it>.onnx`` (each saved actor: the exploration levels of a teacher still in training,
    ``--policy teacher+OUT/residual_00100.onnx``). ``init_from``, another run's checkpoint, starts a
    new run from its networks, optimiser and curriculum level (held within this run's
    ``d_start..d_final``; fine-tuning on other scenes, rewards or levels); its iteration count starts
    again at 0."""
    import torch
    from rsl_rl.runners import OnPolicyRunner

    torch.manual_seed(cfg.seed)
    # One thread: on a small CPU the update's threads only fight the env workers for the cores.
    torch.set_num_threads(1)
    out.mkdir(parents=True, exist_ok=True)
    last = out / "last.pt"
    env = BarVecEnv(cfg)
    try:
        runner = OnPolicyRunner(env, runner_config(cfg), log_dir=None, device="cpu")
        if resume and last.exists():
            infos = runner.load(str(last)) or {}
            env.d_max = infos.get("d_max", env.d_max)  # the curriculum goes on where it was
        elif init_from is not None:
            try:
                load = {"actor": True, "critic": True, "optimizer": True, "iteration": False}
                infos = runner.load(str(init_from), load_cfg=load) or {}
            except (RuntimeError, KeyError, OSError, EOFError, pickle.UnpicklingError) as e:
                why = "its layer shapes differ (--hidden?)" if "size mismatch" in str(e) else type(e).__name__
                raise UsageError(f"--init-from {init_from}: not a checkpoint of this residual's networks: {why}") from None
            # The taken-over level within this run's own curriculum (e.g. --d-final 0: the default bar only).
            env.d_max = float(np.clip(infos.get("d_max", env.d_max), cfg.d_start, cfg.d_final))
        else:  # a residual starts as no change: the walking policy alone, exploring around it
            import torch

            head = runner.alg.actor.mlp.output_layer
            with torch.no_grad():
                head.weight.mul_(0.01)
                head.bias.zero_()
        _cap_std(runner, cfg)
        start = 0 if runner.current_learning_iteration is None else runner.current_learning_iteration + 1
        saved = asdict(cfg)
        if not resume:  # a resumed run keeps the record of where its first iteration came from
            saved["init_from"] = None if init_from is None else str(init_from)
        elif (out / "config.json").exists():
            saved["init_from"] = json.loads((out / "config.json").read_text()).get("init_from")
        (out / "config.json").write_text(json.dumps(saved, indent=1))
        log = out / "metrics.jsonl"
        if log.exists():  # rows past the checkpoint are redone: drop them
            kept = [ln for ln in log.read_text().splitlines() if ln and json.loads(ln)["iteration"] < start]
            log.write_text("".join(ln + "\n" for ln in kept))
        metrics = log.open("a")
        t0 = [time.perf_counter()]

        def after_iteration(r, it, loss, stats):
            _cap_std(r, cfg)
            now = time.perf_counter()
            row = {
                "iteration": it,
                "env_steps": (it + 1) * cfg.envs * cfg.steps_per_env,
                "d_max": env.d_max,
                "finished": env.finished,
                **env.rates(),
                "steps_per_s": cfg.envs * cfg.steps_per_env / max(now - t0[0], 1e-9),
                "std": _policy_std(r),
                **{f"loss_{k}": float(v) for k, v in loss.items()},
            }
            t0[0] = now
            metrics.write(json.dumps(row) + "\n")
            metrics.flush()
            if (it + 1) % cfg.save_every == 0 or it + 1 >= cfg.iterations:
                save(r, it)
            if progress is not None:
                progress(row)

        def save(r, it):
            # The actors first, then last.pt (the commit point: a kill before it leaves the previous
            # one), then its numbered copy: a model_N.pt always has its residual_N.onnx.
            export_onnx(r, out / "residual.onnx")
            shutil.copyfile(out / "residual.onnx", out / f"residual_{it + 1:05d}.onnx")  # a teacher in training
            tmp = out / "last.pt.tmp"
            r.save(str(tmp), infos={"d_max": env.d_max})
            tmp.replace(last)
            shutil.copyfile(last, out / f"model_{it + 1}.pt")

        runner.iteration_callbacks.append(after_iteration)
        runner.learn(cfg.iterations - start if resume else cfg.iterations)
        metrics.close()
    finally:
        env.close()
    return {"iterations": cfg.iterations, "d_max": env.d_max, **env.rates()}
