"""What a dwmp dataset must look like, and the checks that refuse one of another schema.

The features themselves are defined in :mod:`dwmp_data.features`; this module compares a
dataset's ``meta/info.json`` against them.
"""

from __future__ import annotations

import json
from pathlib import Path

from dwmp_data.errors import DatasetError
from dwmp_data.features import (
    DEPTH_KEY,
    EPISODE_KEYS,
    LATER_META_COLUMNS,
    LEROBOT_COLUMNS,
    TEACHER_ACTION_KEY,
    dataset_features,
    has_teacher_action,
)
from dwmp_data.spec import CONTROL_HZ, DEPTH_SHAPE

ROBOT_TYPE = "unitree_g1_29dof"


def dataset_dir(root: Path | str, repo_id: str) -> Path:
    """ROOT/REPO_ID, for a repo id the Hugging Face Hub would accept (its own validator decides:
    letters, digits, ``-_.``, no ``--``/``..``, at most 96 characters a part), so that a dataset can
    always be pushed and never names a directory with spaces, newlines or shell characters."""
    from huggingface_hub.utils import HFValidationError, validate_repo_id

    if repo_id.count("/") != 1 or any(not p or p in (".", "..") for p in repo_id.split("/")):
        raise DatasetError(f"repo id must look like 'owner/name', got {repo_id!r}")
    try:
        validate_repo_id(repo_id)
    except HFValidationError:
        raise DatasetError(
            f"repo id {repo_id!r} is not one the Hugging Face Hub accepts: use letters, digits, '-', '_' or '.' "
            "in 'owner/name' (no '--' or '..', a part not starting or ending with '-' or '.', at most 96 characters)"
        ) from None
    return Path(root) / repo_id


def _schema_signature(features: dict) -> dict:
    """What must match for episodes to be appended: names, dtypes, shapes, slot labels."""
    keep = {}
    for k, v in features.items():
        if k in LEROBOT_COLUMNS:
            continue
        keep[k] = {"dtype": v["dtype"], "shape": list(v["shape"]), "names": v.get("names")}
    return keep


def read_info(path: Path) -> dict:
    info_path = Path(path) / "meta" / "info.json"
    if not info_path.exists():
        raise DatasetError(f"{path} is not a LeRobot dataset (no meta/info.json)")
    try:
        return json.loads(info_path.read_text())
    except json.JSONDecodeError as e:
        raise DatasetError(f"{info_path} is corrupt ({e})") from e


def check_schema(
    path: Path, depth_shape: tuple[int, int] = DEPTH_SHAPE, teacher_action: bool | None = None, appending: bool = False
) -> bool:
    """Raise DatasetError listing the differences if ``path`` is not a dwmp dataset of this schema.

    ``teacher_action``: whether the dataset must store the teacher's labels (``action.teacher``), or
    None for its own choice (a dataset is checked as labelled or not by what its features hold).
    ``appending``: episodes are to be added, so the dataset must hold every column this dwmp writes;
    to be read it may lack the :data:`~dwmp_data.features.LATER_META_COLUMNS`.
    Returns whether it stores them."""
    info = read_info(path)
    feats = info.get("features", {})
    if info.get("fps") != CONTROL_HZ:
        raise DatasetError(f"{path} is recorded at {info.get('fps')} fps, dwmp writes {CONTROL_HZ}")
    own = has_teacher_action(feats)
    if teacher_action is not None and teacher_action != own:
        kind = "a dataset with teacher labels" if own else "a dataset without teacher labels"
        raise DatasetError(
            f"{path} is {kind} ({TEACHER_ACTION_KEY} {'present' if own else 'absent'}); "
            f"episodes {'with' if teacher_action else 'without'} labels cannot be appended to it. "
            "Use another --root/--repo-id; nothing was changed."
        )
    have, want = _schema_signature(feats), _schema_signature(dataset_features(depth_shape, own))
    diffs = [k for k in sorted(set(have) | set(want)) if have.get(k) != want.get(k)]
    older = [k for k in diffs if k in LATER_META_COLUMNS and k not in have]
    if older and len(older) == len(diffs):
        if not appending:
            return own
        raise DatasetError(
            f"{path} was written before dwmp recorded {', '.join(older)}; it still reads and validates, "
            "but new episodes cannot be appended to it. Use another --root/--repo-id; nothing was changed."
        )
    if diffs:
        detail = "; ".join(f"{k}: have {have.get(k, 'missing')}, want {want.get(k, 'missing')}" for k in diffs[:3])
        todo = (
            "Use another --root/--repo-id; nothing was changed."
            if appending
            else "It was not written by this version of dwmp, or was edited; dwmp cannot read it."
        )
        raise DatasetError(f"{path} has a different schema ({len(diffs)} feature(s) differ: {detail}). {todo}")
    return own


def depth_shape_of(info: dict) -> tuple[int, int] | None:
    """(H, W) of a dataset's depth feature, or None when it has none."""
    feat = info.get("features", {}).get(DEPTH_KEY)
    return (int(feat["shape"][0]), int(feat["shape"][1])) if feat else None


def check_features(path: Path, keys: tuple[str, ...] = EPISODE_KEYS, depth_shape: tuple[int, int] | None = None) -> None:
    """Raise DatasetError if ``path`` lacks one of ``keys`` or stores one in another layout (dtype,
    shape, slot names) than this dwmp's wire format. ``depth_shape`` None accepts any depth size."""
    info = read_info(path)
    feats = info.get("features", {})
    missing = [k for k in keys if k not in feats]
    if missing:
        raise DatasetError(f"{path} lacks the feature(s) {missing}; it has {sorted(feats)}")
    have = _schema_signature({k: feats[k] for k in keys})
    want = _schema_signature(dataset_features(depth_shape or depth_shape_of(info) or DEPTH_SHAPE, teacher_action=True))
    diffs = [k for k in keys if have[k] != want[k]]
    if diffs:
        k = diffs[0]
        raise DatasetError(
            f"{path} stores {', '.join(diffs)} in another wire format than this dwmp ({k}: have {have[k]}, want {want[k]})"
        )
