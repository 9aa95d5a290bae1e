"""The student policy (paper §III-D): a representation of non-privileged observations and a Gaussian head.

    x_t = [z^prop_t, z^vis_t]                                   (Eq. policy_input, representation "dwmp")
    a_t ~ pi_theta(a_t | x_t) = N(mu_theta(x_t), sigma_theta(x_t))   (Eq. policy_output)

Representations (the rows of the paper's Table III) all see the same inputs: proprioception
``[observation.state, observation.target]`` z-scored with the world model's statistics, depth in
[0, 1] of the far clip (quantised to millimetres exactly as a dataset stores it, so online and
offline inputs are bit-identical), and for the Dreamer baseline the previous executed action.
Nothing privileged reaches any of them (``Observation.privileged`` and ``.scene`` are never read).

- ``dwmp``: the dual world model's features, ``dwmp-nokoopman``: the same with z^prop replaced by the
  normalised proprioception (the paper's Fig. 6-7 ablation), ``dreamer`` / ``vae``: the baselines'
  features, ``dreamer-prop``: the Dreamer baseline's [z, h] beside the normalised proprioception, as
  vae's and raw's inputs hold it (its [z, h] alone carry the joint state too coarsely for cloning:
  benchmarks/RESULTS.md, the Dreamer row). Their features are detached from the policy loss: the
  world model's encoders adapt by its own loss on student data (Algorithm 1, line 5); with
  ``StudentConfig.policy_trains_encoders`` the policy loss trains those encoders too.
- ``raw``: direct distillation, proprioception beside a conv depth embedding trained end to end by
  the policy loss, no world model.

Actions live in normalised units (z-scores of the joint targets); the robot gets
``mean * std + mean_a``: the policy's mean is executed (deterministic rollouts and evaluation).
"""

from __future__ import annotations

import abc
import contextlib
import math
from pathlib import Path

import numpy as np
import torch
from torch import nn

from dwmp_data.episodes import depth_to_mm
from dwmp_data.errors import UsageError
from dwmp_data.sim.env import Observation
from dwmp_data.sim.scenes import SceneRecord
from dwmp_data.spec import ACTION, DEPTH_SHAPE, STATE, wire_signature
from dwmp_models.batch import ACTION_DIM, NORM_CLIP, PROP_DIM, Batch, Normalizer, depth_unit
from dwmp_models.checkpoint import CheckpointError, read_checkpoint
from dwmp_models.config import ENGINES, NLL_BETA_PER, PROP_BESIDE, StudentConfig, WorldModelConfig, check_choice
from dwmp_models.factory import build_world_model
from dwmp_models.layers import ConvEncoder, gaussian_params, masked_mean, mlp
from dwmp_models.world_model import State, WorldModel

LOG_2PI = math.log(2 * math.pi)


class Representation(nn.Module, abc.ABC):
    """x_t from (normalised) observations, step by step online and over windows offline."""

    #: True when the policy loss trains this representation (raw); False when a world model's own loss does.
    trained_by_policy_loss: bool = False

    @property
    @abc.abstractmethod
    def feature_dim(self) -> int: ...

    @abc.abstractmethod
    def initial_state(self, batch: int, device=None) -> State: ...

    def step(self, state: State, prop, depth, prev_action) -> tuple[torch.Tensor, State]:
        """(B, P), (B, H, W), (B, A) a_{t-1} -> x_t (B, F) and the new state."""
        return self.step_embedded(state, prop, self.embedding(depth), prev_action)

    @abc.abstractmethod
    def embedding(self, depth) -> torch.Tensor:
        """(B, H, W) -> (B, E): what a step reads of the image (computed once per camera frame in rollouts)."""

    @abc.abstractmethod
    def step_embedded(self, state: State, prop, embedding, prev_action) -> tuple[torch.Tensor, State]:
        """:meth:`step` from :meth:`embedding`'s output."""

    @abc.abstractmethod
    def windows(self, batch: Batch, burn_in: int = 0) -> torch.Tensor:
        """x_t at every step of windows (B, T, F), each started from the initial state; the first
        ``burn_in`` steps without gradient (only the later ones take the policy loss)."""

    @property
    def world_model(self) -> WorldModel | None:
        return None


class WorldModelFeatures(Representation):
    """A world model's policy input (its ``encode_step`` / ``window_features``); ``drop_koopman``: without
    the dual model's z^prop; ``prop_beside``: the normalised proprioception put in front."""

    def __init__(self, model: WorldModel, drop_koopman: bool = False, prop_beside: bool = False, policy_trains: bool = False):
        super().__init__()
        assert not drop_koopman or model.kind == "dwmp", "dwmp-nokoopman reads a dwmp world model"
        self.model = model
        self.trained_by_policy_loss = policy_trains  # StudentConfig.policy_trains_encoders
        self.prop_beside = prop_beside
        self._d_k = model.koopman.latent_dim if drop_koopman else 0

    @property
    def world_model(self) -> WorldModel:
        return self.model

    @property
    def feature_dim(self) -> int:
        return self.model.feature_dim - self._d_k + (PROP_DIM if self.prop_beside else 0)

    def initial_state(self, batch: int, device=None) -> State:
        return self.model.initial_state(batch, device)

    def _swap(self, x: torch.Tensor, prop: torch.Tensor) -> torch.Tensor:
        x = x[..., self._d_k :]
        return torch.cat([prop, x], -1) if self.prop_beside else x

    def embedding(self, depth):
        return self.model.depth_embedding(depth)

    def step_embedded(self, state, prop, embedding, prev_action):
        x, state = self.model.step_embedded(state, prop, embedding, prev_action)
        return self._swap(x, prop), state

    def windows(self, batch: Batch, burn_in: int = 0) -> torch.Tensor:
        if burn_in and torch.is_grad_enabled():
            return self._swap(self.model.window_features_after(batch, burn_in), batch.prop)
        return self._swap(self.model.window_features(batch), batch.prop)


class RawFeatures(Representation):
    """Direct distillation's input: [proprioception, Linear(ConvEncoder(depth))], no temporal state."""

    trained_by_policy_loss = True

    def __init__(self, cfg: StudentConfig, channels: tuple[int, ...], depth_shape: tuple[int, int] = DEPTH_SHAPE):
        super().__init__()
        self.encoder = ConvEncoder(channels, depth_shape)
        self.embed = nn.Sequential(nn.Linear(self.encoder.out_dim, cfg.raw_embed), nn.LayerNorm(cfg.raw_embed), nn.SiLU())
        self.depth_shape = tuple(depth_shape)
        self._dim = PROP_DIM + cfg.raw_embed

    @property
    def feature_dim(self) -> int:
        return self._dim

    def initial_state(self, batch: int, device=None) -> State:
        return {}

    def _x(self, prop, embedding):
        assert prop.shape[-1] == PROP_DIM, f"proprioception {tuple(prop.shape)}, expected last dim {PROP_DIM}"
        return torch.cat([prop, self.embed(embedding)], -1)

    def embedding(self, depth):
        return self.encoder(depth)

    def step_embedded(self, state, prop, embedding, prev_action):
        return self._x(prop, embedding), state

    def windows(self, batch: Batch, burn_in: int = 0) -> torch.Tensor:
        if not (burn_in and torch.is_grad_enabled()):
            return self._x(batch.prop, self.encoder(batch.depth))
        with torch.no_grad():  # no temporal state: the burn-in's steps cannot reach the later ones
            head = self._x(batch.prop[:, :burn_in], self.encoder(batch.depth[:, :burn_in]))
        return torch.cat([head, self._x(batch.prop[:, burn_in:], self.encoder(batch.depth[:, burn_in:]))], 1)


class Student(nn.Module):
    """Representation + the Gaussian policy head of Eq. (policy_output)."""

    def __init__(self, cfg: StudentConfig, representation: Representation):
        super().__init__()
        self.cfg = cfg
        self.representation = representation
        self.head = mlp(representation.feature_dim, 2 * ACTION_DIM, cfg.hidden, cfg.layers)

    @property
    def depth_shape(self) -> tuple[int, int]:
        rep = self.representation
        return rep.world_model.depth_shape if rep.world_model is not None else rep.depth_shape

    def policy(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(mean, std) of the Gaussian over normalised joint targets, any leading shape."""
        return gaussian_params(self.head(x), self.cfg.min_std)

    def features(self, batch: Batch, burn_in: int = 0) -> torch.Tensor:
        """x_t over windows; without a graph unless the policy loss trains the representation, and then
        none through the first ``burn_in`` steps (the loss reads the steps after them)."""
        if self.representation.trained_by_policy_loss:
            return self.representation.windows(batch, burn_in)
        with torch.no_grad():
            return self.representation.windows(batch)

    def step_nll(self, x: torch.Tensor, action: torch.Tensor, beta: float = 0.0, per: str = "joint") -> torch.Tensor:
        """-log pi(a | x) summed over the joints, per step (B, T).

        ``beta`` > 0 is beta-NLL (Seitzer et al. 2022): plain NLL lets the policy widen its std where
        the teacher is hard to fit (a turn in place before a slit) and so learn its mean there least.
        ``per="joint"`` weights each joint's term by its own std^(2 beta), held constant (beta 1 fits
        every mean as least squares does); ``per="step"`` weights a step's terms by the geometric mean
        of its stds^(2 beta), so that steps weigh alike while each joint keeps plain NLL's precision
        weighting within a step. The value is then a weighted NLL, not -log pi."""
        return self.bc_terms(x, action, None, beta, per)[0]

    def nll(self, x: torch.Tensor, action: torch.Tensor, mask: torch.Tensor, beta: float = 0.0, per: str = "joint"):
        """The BC term of Eq. student_loss: :meth:`step_nll`'s mean over valid (B, T) steps."""
        return self.bc_terms(x, action, mask, beta, per)[0]

    def bc_terms(self, x, action: torch.Tensor, mask: torch.Tensor | None, beta: float = 0.0, per: str = "joint") -> tuple:
        """(loss, plain NLL, squared error of the mean per joint) from one pass of the head: the loss as
        :meth:`step_nll` defines it, the other two detached, for the logs. Per step (B, T) when ``mask``
        is None, else their means over its valid steps."""
        assert action.shape == (*x.shape[:-1], ACTION_DIM), f"action {tuple(action.shape)} for features {tuple(x.shape)}"
        check_choice(per, NLL_BETA_PER, "nll_beta_per")
        mean, std = self.policy(x)
        per_joint = 0.5 * ((action - mean) / std).square() + std.log() + 0.5 * LOG_2PI
        weighted = per_joint
        if beta > 0:
            log_std = std.detach().log()
            log_std = log_std if per == "joint" else log_std.mean(-1, keepdim=True)
            weighted = per_joint * torch.exp(2 * beta * log_std)
        out = (weighted.sum(-1), per_joint.detach().sum(-1), (action - mean).detach().square().mean(-1))
        return out if mask is None else tuple(masked_mean(v, mask) for v in out)


# ---------------------------------------------------------------- observations -> network inputs
def network_inputs(obs: list[Observation], first: np.ndarray, norm: Normalizer, depth_shape: tuple[int, int]):
    """Normalised (prop, depth, prev_action) arrays (n, ...) from live observations, exactly as a dataset
    window gives them (depth through millimetres; a_{t-1} = 0 on an episode's first step, as in training)."""
    prop, prev = prop_inputs(obs, first, norm)
    return prop, depth_inputs(obs, depth_shape), prev


def prop_inputs(obs: list[Observation], first: np.ndarray, norm: Normalizer) -> tuple[np.ndarray, np.ndarray]:
    """:func:`network_inputs`' normalised proprioception and a_{t-1}."""
    state = np.stack([o.state for o in obs])
    target = np.stack([o.target for o in obs])
    assert state.shape[1] == STATE.size, f"state {state.shape}"
    prev = norm.action(STATE.get(state, "prev_action"))
    prev[np.asarray(first, bool)] = 0.0
    return norm.prop(state, target), prev.astype(np.float32)


def depth_inputs(obs: list[Observation], depth_shape: tuple[int, int]) -> np.ndarray:
    """:func:`network_inputs`' depth, (n, H, W) in [0, 1] through millimetres."""
    for o in obs:
        if o.depth is None or o.depth.shape != tuple(depth_shape):
            got = "no depth image (drop --no-depth)" if o.depth is None else f"depth {o.depth.shape}"
            raise UsageError(f"the student sees depth {tuple(depth_shape)}; the environment gives {got}")
    return depth_unit(depth_to_mm(np.stack([o.depth for o in obs])))


def to_joint_targets(mean: torch.Tensor, norm: Normalizer) -> np.ndarray:
    """Normalised policy means (n, A) -> absolute joint targets (n, 29) for the PD controllers."""
    a = (mean.detach().cpu().numpy() if torch.is_tensor(mean) else np.asarray(mean)).clip(-NORM_CLIP, NORM_CLIP)
    return (a * norm.action_std + norm.action_mean).astype(np.float64)


@contextlib.contextmanager
def torch_threads(n: int):
    """Torch's intra-op threads while lockstep envs run: its OpenMP workers spin after each call and
    take the cores the env threads step on (one thread measured 0.37 -> 0.49 of the sim-only rate)."""
    was = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(was)


class StudentBatchPolicy:
    """The student behind :class:`dwmp_data.vec_rollout.BatchPolicy`: one batched forward pass for
    every env slot that acts this step. The slots' recurrent states live in one tensor per state key
    (slot-major), gathered and written back by index: no per-slot work on the control-step path.
    ``engine="onnx"`` runs the step exported to onnxruntime (torch's per-op overhead dominates these
    small networks at a few slots), the image's part once per camera frame."""

    def __init__(
        self,
        student: Student,
        norm: Normalizer,
        slots: int,
        device: str = "cpu",
        explore_std: float = 0.0,
        engine: str = "torch",
    ):
        check_choice(engine, ENGINES, "engine")
        # onnxruntime runs on the CPU (a student trained on a GPU is exported from a CPU copy)
        self.student, self.norm, self.device = student.eval(), norm, torch.device("cpu" if engine == "onnx" else device)
        self.policy_id = f"student/{student.cfg.representation}"
        self._initial = student.representation.initial_state(1, self.device)
        self.state: State = {k: v.repeat(slots, *([1] * (v.dim() - 1))) for k, v in self._initial.items()}
        self.first = np.ones(slots, bool)
        #: Gaussian noise on the mean (normalised units) for training rollouts, from each episode's seed.
        self.explore_std = explore_std
        self.rngs: dict[int, np.random.Generator] = {}
        self.engine = engine
        if engine == "onnx":
            from dwmp_models.export import student_rollout_sessions

            self._embed_session, self._session = student_rollout_sessions(self.student)
            self._feeds = [i.name for i in self._session.get_inputs()]  # the inputs the graph uses
            self._outs = [o.name.removesuffix("_next") for o in self._session.get_outputs()[1:]]
            self._np_state = {k: v.numpy() for k, v in self.state.items()}  # views: reset() writes through
            # each slot's image embedding and the frame it was computed from: a camera frame lasts
            # several control steps (DepthConfig.every), its embedding is computed once
            self._frames: list[np.ndarray | None] = [None] * slots
            self._embedding: np.ndarray | None = None

    def reset(self, slot: int, scene: SceneRecord, seed: int) -> None:
        for k, v in self._initial.items():
            self.state[k][slot] = v[0]
        self.first[slot] = True
        self.rngs[slot] = np.random.default_rng([seed, 32452843])
        if self.engine == "onnx":
            self._frames[slot] = None

    @torch.inference_mode()
    def act(self, slots: list[int], obs: list[Observation]) -> np.ndarray:
        if self.engine == "onnx":
            prop, prev = prop_inputs(obs, self.first[slots], self.norm)
            idx = np.asarray(slots)
            ins = {"prop": prop, "embedding": self._embeddings(slots, obs), "prev_action": prev}
            ins.update({k: v[idx] for k, v in self._np_state.items()})
            mean, *new = self._session.run(None, {n: ins[n] for n in self._feeds})
            for k, v in zip(self._outs, new):
                self._np_state[k][idx] = v
        else:
            prop, depth, prev = network_inputs(obs, self.first[slots], self.norm, self.student.depth_shape)
            t = lambda x: torch.from_numpy(x).to(self.device)
            idx = torch.as_tensor(slots, device=self.device)
            x, state = self.student.representation.step({k: v[idx] for k, v in self.state.items()}, t(prop), t(depth), t(prev))
            for k, v in state.items():
                self.state[k][idx] = v
            mean, _ = self.student.policy(x)
        self.first[slots] = False
        if self.explore_std > 0:
            noise = np.stack([self.rngs[s].normal(0.0, self.explore_std, ACTION.size) for s in slots]).astype(np.float32)
            mean = mean + (torch.from_numpy(noise).to(mean.device) if torch.is_tensor(mean) else noise)
        return to_joint_targets(mean, self.norm)

    def _embeddings(self, slots: list[int], obs: list[Observation]) -> np.ndarray:
        """(len(slots), E): the slots' image embeddings, computed only for images not seen before."""
        new = [
            i
            for i, (s, o) in enumerate(zip(slots, obs))
            if self._frames[s] is None or not np.array_equal(self._frames[s], o.depth)
        ]
        if new:
            e = self._embed_session.run(None, {"depth": depth_inputs([obs[i] for i in new], self.student.depth_shape)})[0]
            if self._embedding is None:
                self._embedding = np.zeros((len(self._frames), e.shape[1]), np.float32)
            for i, row in zip(new, e):
                self._embedding[slots[i]] = row
                self._frames[slots[i]] = obs[i].depth.copy()
        return self._embedding[np.asarray(slots)]


class StudentPolicy:
    """The student as a :class:`dwmp_data.policy.Policy` (``dwmp eval``, ``dwmp collect``): one env."""

    def __init__(self, student: Student, norm: Normalizer, device: str = "cpu"):
        self._batch = StudentBatchPolicy(student, norm, 1, device)
        self.policy_id = self._batch.policy_id

    def reset(self, scene: SceneRecord, seed: int) -> None:
        self._batch.reset(0, scene, seed)

    def act(self, obs: Observation) -> np.ndarray:
        a = self._batch.act([0], [obs])[0]
        assert a.shape == (ACTION.size,)
        return a

    @property
    def gait_phase(self) -> None:
        return None  # the student carries the env's own clock, never a teacher's


def build_student(cfg: StudentConfig, model: WorldModel | None, channels: tuple[int, ...], depth_shape) -> Student:
    """The student of ``cfg.representation`` on ``model`` (None for raw)."""
    if cfg.model_kind is None:
        assert model is None, "the raw representation has no world model"
        return Student(cfg, RawFeatures(cfg, channels, depth_shape))
    assert model is not None and model.kind == cfg.model_kind, f"{cfg.representation} reads a {cfg.model_kind} model"
    rep = cfg.representation
    return Student(
        cfg,
        WorldModelFeatures(
            model, rep == "dwmp-nokoopman", prop_beside=rep in PROP_BESIDE, policy_trains=cfg.policy_trains_encoders
        ),
    )


STUDENT_FORMAT = "dwmp-student-v1"
BEST, LAST = "best.pt", "last.pt"


def student_file(path: Path | str, which: str = "best") -> Path:
    """A run directory's ``best.pt`` (falling back to ``last.pt`` before the first evaluation) or ``last.pt``."""
    path = Path(path)
    if not path.is_dir():
        return path
    assert which in ("best", "last"), which
    return path / BEST if which == "best" and (path / BEST).exists() else path / LAST


def load_student(path: Path | str, which: str = "best", device: str = "cpu") -> tuple[Student, Normalizer, dict]:
    """(student in eval mode, normaliser, checkpoint) from a ``dwmp finetune-student`` run (or a .pt file)."""
    f = student_file(path, which)
    ck = read_checkpoint(f, STUDENT_FORMAT, "dwmp student checkpoint", "train one with `dwmp finetune-student`")
    depth_shape = tuple(ck["depth_shape"])
    if ck.get("wire") != wire_signature(depth_shape):
        raise CheckpointError(f"{f} was trained on another observation wire format ({ck.get('wire')}); retrain it")
    cfg = StudentConfig(**ck["student_config"])
    wm = ck.get("world_model_config")
    model = build_world_model(WorldModelConfig.from_dict(wm)) if wm is not None else None
    student = build_student(cfg, model, tuple(ck["channels"]), depth_shape)
    try:
        student.load_state_dict(ck["student"])
    except RuntimeError as e:
        raise CheckpointError(f"{f}: weights do not match its config ({str(e).splitlines()[0][:200]})") from None
    return student.to(device).eval(), Normalizer.from_dict(ck["normalizer"]), ck
