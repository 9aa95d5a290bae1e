"""One episode as arrays: what the simulator produced, in the wire format, ready to be written.

Frame ``t`` holds the observation ``o_t``, the action ``a_t`` taken from it, and what followed
the action (``next.reward``, ``next.done``, ``next.success``), as LeRobot datasets do. Depth is
stored in millimetres as uint16 (0 = invalid pixel), lossless to 1 mm within the 3 m far clip.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field

import numpy as np

from dwmp_data.sim.env import Observation, StepInfo
from dwmp_data.spec import ACTION, PRIVILEGED, STATE, TARGET

PHASES = ("teacher", "student", "real")
MM_PER_M = 1000.0


def depth_to_mm(depth_m: np.ndarray) -> np.ndarray:
    return np.rint(np.asarray(depth_m, np.float64) * MM_PER_M).astype(np.uint16)


def depth_to_m(depth_mm: np.ndarray) -> np.ndarray:
    return np.asarray(depth_mm, np.float32) / np.float32(MM_PER_M)


@dataclass(frozen=True)
class EpisodeMeta:
    """Per-episode metadata; stored with every frame of the episode so that it survives
    ``lerobot-edit-dataset`` (delete, merge, split) and can be queried column-wise."""

    plan_index: int  # position in the collection plan (what --resume counts)
    family: str
    split: str
    seed: int
    difficulty: float
    scene: str  # SceneRecord JSON
    outcome: str
    length: int
    policy_id: str
    phase: str
    exploration: int  # -1 when the policy has no exploration level
    contact_steps: int
    episode_return: float
    #: Whether the first obstacle contact ended the episode (``EnvConfig.contact_terminates``);
    #: None in a dataset written before dwmp recorded it.
    contact_terminates: bool | None = False
    #: JSON list of :class:`~dwmp_data.sim.contacts.ContactEvent`: which robot body touched which
    #: obstacle, when; None in a dataset written before dwmp recorded them.
    contacts: str | None = "[]"
    #: JSON of every setting that changes the data (the env config, the exploration levels), what
    #: ``collect --resume`` compares (:func:`dwmp_data.collect.data_settings`); None in a dataset
    #: written before dwmp recorded it, "{}" where no simulator made the episode. An imported real
    #: episode records its import under ``"import"`` (:func:`import_record`).
    settings: str | None = "{}"

    def to_json(self) -> str:
        return json.dumps(asdict(self), sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> EpisodeMeta:
        return cls(**json.loads(text))


IMPORT_KEY = "import"


def import_record(settings: str | None) -> dict | None:
    """What ``import-mcap`` recorded in an episode's ``settings`` — the map, how each topic was found
    (``found_by``), the ``substitutions`` (slot -> what stands in for it) — or None: not imported,
    or imported before dwmp recorded it (older datasets stay readable)."""
    try:
        record = json.loads(settings or "{}").get(IMPORT_KEY)
    except (ValueError, AttributeError):
        return None
    return record if isinstance(record, dict) else None


@dataclass
class EpisodeData:
    state: np.ndarray  # (T, STATE.size) float32
    target: np.ndarray  # (T, TARGET.size) float32
    depth_mm: np.ndarray  # (T, H, W) uint16
    action: np.ndarray  # (T, ACTION.size) float32
    reward: np.ndarray  # (T,) float32
    done: np.ndarray  # (T,) bool
    success: np.ndarray  # (T,) bool
    privileged: np.ndarray  # (T, PRIVILEGED.size) float32
    meta: EpisodeMeta
    #: (T, ACTION.size) float32: the privileged teacher's label for each step's state (student
    #: episodes, DAgger); ``action`` is what was executed. None when unlabelled.
    teacher_action: np.ndarray | None = None

    def __post_init__(self):
        T = len(self.state)
        assert self.state.shape == (T, STATE.size), self.state.shape
        assert self.target.shape == (T, TARGET.size) and self.action.shape == (T, ACTION.size)
        assert self.depth_mm.ndim == 3 and len(self.depth_mm) == T and self.depth_mm.dtype == np.uint16
        assert self.reward.shape == self.done.shape == self.success.shape == (T,)
        assert self.privileged.shape == (T, PRIVILEGED.size)
        assert self.meta.length == T and T > 0
        if self.teacher_action is not None:
            ta = self.teacher_action
            assert ta.shape == (T, ACTION.size) and ta.dtype == np.float32, (ta.shape, ta.dtype)

    def __len__(self) -> int:
        return len(self.state)


@dataclass
class EpisodeRecorder:
    """Collects one episode step by step (``rollout.run_episode``'s ``on_step`` hook). A
    ``labelled`` recorder takes the teacher's label (``teacher_action``) with every step, another none."""

    rows: dict[str, list] = field(
        default_factory=lambda: {
            k: [] for k in ("state", "target", "depth_mm", "action", "reward", "done", "success", "privileged", "teacher_action")
        }
    )
    _last_depth: np.ndarray | None = None
    _last_depth_mm: np.ndarray | None = None
    labelled: bool = False

    def __call__(
        self, obs: Observation, action: np.ndarray, reward: float, info: StepInfo, teacher_action: np.ndarray | None = None
    ) -> None:
        assert (teacher_action is not None) == self.labelled, "a labelled recorder takes a label with every step, else none"
        r = self.rows
        if teacher_action is not None:
            teacher_action = np.asarray(teacher_action, np.float32)
            assert teacher_action.shape == (ACTION.size,), teacher_action.shape
            r["teacher_action"].append(teacher_action)
        r["state"].append(obs.state)
        r["target"].append(obs.target)
        if obs.depth is not self._last_depth:  # depth is held between camera frames: convert once
            self._last_depth, self._last_depth_mm = obs.depth, depth_to_mm(obs.depth)
        r["depth_mm"].append(self._last_depth_mm)
        r["action"].append(np.asarray(action, np.float32))
        r["reward"].append(reward)
        r["done"].append(info.outcome is not None)
        r["success"].append(info.success)
        r["privileged"].append(obs.privileged)

    def finish(self, meta: EpisodeMeta) -> EpisodeData:
        r = self.rows
        return EpisodeData(
            state=np.stack(r["state"]).astype(np.float32),
            target=np.stack(r["target"]).astype(np.float32),
            depth_mm=np.stack(r["depth_mm"]),
            action=np.stack(r["action"]),
            reward=np.asarray(r["reward"], np.float32),
            done=np.asarray(r["done"], bool),
            success=np.asarray(r["success"], bool),
            privileged=np.stack(r["privileged"]).astype(np.float32),
            meta=meta,
            teacher_action=np.stack(r["teacher_action"]) if self.labelled else None,
        )
