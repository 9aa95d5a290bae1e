"""The columns of a dwmp LeRobot dataset, defined once beside the wire format (:mod:`dwmp_data.spec`).

Every list of dataset keys the code uses (what the writer stores, what one episode is read with,
what the frame cache decodes, what validation checks for NaN/inf, what the world models read) is
derived from :data:`FEATURES`, so adding or renaming a column is one edit here.

Key names are lerobot's own where it has one (``lerobot.utils.constants``: ``OBS_PREFIX``,
``OBS_STATE``, ``ACTION``, ``REWARD``, ``DONE``, ``SUCCESS``, ``DEFAULT_FEATURES``). They are spelled
here rather than imported because importing that module imports torch (~1.5 s added to every
``dwmp`` command); tests/test_lerobot_patches.py fails if they ever differ from lerobot's.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dwmp_data.spec import ACTION, DEPTH_SHAPE, PRIVILEGED, STATE, TARGET, Layout

OBS_PREFIX = "observation."  # lerobot OBS_PREFIX
STATE_KEY = OBS_PREFIX + "state"  # lerobot OBS_STATE
TARGET_KEY = OBS_PREFIX + "target"
DEPTH_KEY = OBS_PREFIX + "depth"
PRIVILEGED_KEY = OBS_PREFIX + "privileged"
ACTION_KEY = "action"  # lerobot ACTION
REWARD_KEY = "next.reward"  # lerobot REWARD
DONE_KEY = "next.done"  # lerobot DONE
SUCCESS_KEY = "next.success"  # lerobot SUCCESS

#: The columns lerobot adds to every dataset itself (the keys of lerobot's ``DEFAULT_FEATURES``).
LEROBOT_COLUMNS: tuple[str, ...] = ("timestamp", "frame_index", "episode_index", "index", "task_index")


@dataclass(frozen=True)
class Feature:
    """One per-frame dataset column and the :class:`~dwmp_data.episodes.EpisodeData` array it holds."""

    key: str
    field: str  # the EpisodeData attribute, (T, ...)
    dtype: str  # LeRobot dtype: "float32", "bool", or "image" (the uint16 millimetre depth map)
    layout: Layout | None = None  # vectors: size and slot names from the wire format
    model_input: bool = False  # read by the world models (dwmp_models.batch)

    @property
    def scalar(self) -> bool:
        """One value per frame, stored with shape (1,)."""
        return self.layout is None and self.dtype != "image"

    def spec(self, depth_shape: tuple[int, int] = DEPTH_SHAPE) -> dict:
        """This column's entry in LeRobot's ``features`` dict (``info.json``)."""
        if self.dtype == "image":
            h, w = depth_shape
            return {
                "dtype": "image",
                "shape": (h, w, 1),
                "names": ["height", "width", "channels"],
                "info": {"is_depth_map": True, "depth_unit": "mm"},
            }
        if self.layout is not None:
            return {"dtype": self.dtype, "shape": (self.layout.size,), "names": self.layout.names}
        return {"dtype": self.dtype, "shape": (1,), "names": None}

    def frames(self, ep) -> np.ndarray:
        """``ep``'s array as lerobot's ``add_frame`` takes it, one row per frame: (T, *spec shape)."""
        x = getattr(ep, self.field)
        if self.layout is not None:
            assert x.shape == (len(ep), self.layout.size), f"{self.key}: {x.shape} for {len(ep)} frames"
            return x
        assert x.ndim == (3 if self.dtype == "image" else 1) and len(x) == len(ep), f"{self.key}: {x.shape}"
        return x[..., None]

    def from_store(self, x: np.ndarray) -> np.ndarray:
        """A (T, ...) column as the frame cache holds it -> the EpisodeData array (a writable copy)."""
        return np.array(x, np.dtype(self.dtype)).reshape(-1) if self.scalar else np.array(x)


#: Every per-frame column dwmp writes besides the ``episode.*`` metadata, in the dataset's order.
FEATURES: tuple[Feature, ...] = (
    Feature(STATE_KEY, "state", "float32", STATE, model_input=True),
    Feature(TARGET_KEY, "target", "float32", TARGET, model_input=True),
    Feature(DEPTH_KEY, "depth_mm", "image", model_input=True),
    Feature(PRIVILEGED_KEY, "privileged", "float32", PRIVILEGED),
    Feature(ACTION_KEY, "action", "float32", ACTION, model_input=True),
    Feature(REWARD_KEY, "reward", "float32", model_input=True),
    Feature(DONE_KEY, "done", "bool"),
    Feature(SUCCESS_KEY, "success", "bool"),
)

TEACHER_ACTION_KEY = ACTION_KEY + ".teacher"
#: The privileged teacher's label for each executed step (DAgger), beside ``action``, the joint
#: targets executed: in student datasets, and in teacher datasets collected with ``--label`` (the
#: exploration-free expert's action where an exploring teacher executed a perturbed one).
#: Written after ``action``.
TEACHER_ACTION = Feature(TEACHER_ACTION_KEY, "teacher_action", "float32", ACTION)
#: Columns a dataset may or may not have; which ones it has is its schema (a labelled dataset
#: resumes as a labelled one).
OPTIONAL_FEATURES: tuple[Feature, ...] = (TEACHER_ACTION,)
FEATURE: dict[str, Feature] = {f.key: f for f in FEATURES + OPTIONAL_FEATURES}

#: The features one episode is read with (``sampler.read_dataset_episode``): all of them.
EPISODE_KEYS: tuple[str, ...] = tuple(f.key for f in FEATURES)
#: What the frame cache decodes column by column, those of them a dataset has (depth images are
#: decoded separately).
NUMERIC_KEYS: tuple[str, ...] = tuple(f.key for f in FEATURES + OPTIONAL_FEATURES if f.dtype != "image")
#: What validation checks for NaN / inf, those of them a dataset has.
FLOAT_KEYS: tuple[str, ...] = tuple(f.key for f in FEATURES + OPTIONAL_FEATURES if f.dtype == "float32")
#: What the world models read (``dwmp_models.batch.WINDOW_KEYS``).
MODEL_KEYS: tuple[str, ...] = tuple(f.key for f in FEATURES if f.model_input)

#: Per-frame episode metadata columns: name -> (dtype, EpisodeMeta field).
META_COLUMNS: dict[str, tuple[str, str]] = {
    "episode.plan_index": ("int64", "plan_index"),
    "episode.family": ("string", "family"),
    "episode.split": ("string", "split"),
    "episode.seed": ("int64", "seed"),
    "episode.difficulty": ("float32", "difficulty"),
    "episode.scene_version": ("int64", "scene_version"),
    "episode.outcome": ("string", "outcome"),
    "episode.policy_id": ("string", "policy_id"),
    "episode.phase": ("string", "phase"),
    "episode.exploration": ("int64", "exploration"),
    "episode.contact_steps": ("int64", "contact_steps"),
    "episode.contact_terminates": ("bool", "contact_terminates"),
    "episode.contacts": ("string", "contacts"),  # JSON: which robot body touched which obstacle, when
    "episode.settings": ("string", "settings"),  # JSON: every setting that changes the data (resume compares it)
}
#: Metadata columns added after the first datasets were written. A dataset without them still
#: reads and validates (their values are then unknown, None), but takes no new episodes: resuming it
#: would mix episodes that record them with episodes that do not.
LATER_META_COLUMNS: tuple[str, ...] = ("episode.contact_terminates", "episode.contacts", "episode.settings")


def dataset_columns(teacher_action: bool = False) -> tuple[Feature, ...]:
    """The per-frame columns of a dataset, in order: :data:`FEATURES`, with ``action.teacher`` after
    ``action`` in a dataset that stores the teacher's labels."""
    if not teacher_action:
        return FEATURES
    at = [f.key for f in FEATURES].index(ACTION_KEY) + 1
    return FEATURES[:at] + (TEACHER_ACTION,) + FEATURES[at:]


def has_teacher_action(features: dict) -> bool:
    """Whether a dataset's ``features`` (``info.json``) include the teacher's labels."""
    return TEACHER_ACTION_KEY in features


def dataset_features(depth_shape: tuple[int, int] = DEPTH_SHAPE, teacher_action: bool = False) -> dict:
    """The LeRobot feature spec of a dwmp dataset: :func:`dataset_columns`, then :data:`META_COLUMNS`."""
    feats = {f.key: f.spec(depth_shape) for f in dataset_columns(teacher_action)}
    for name, (dtype, _) in META_COLUMNS.items():
        feats[name] = {"dtype": dtype, "shape": (1,), "names": None}
    return feats
