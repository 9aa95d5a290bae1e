"""One dataset episode as a Rerun recording: what was observed, done and where (no model involved).

Two timelines: ``frame`` (the step index within the episode) and ``time`` (seconds at 50 Hz).
Everything per frame goes out column-wise (``send_columns``), one call per entity.

| entity                           | archetype        | content                                                          |
|----------------------------------|------------------|------------------------------------------------------------------|
| ``depth/truth``                  | DepthImage       | the stored uint16 millimetres, exact (meter 1000; 0 = invalid)    |
| ``proprio/<block>[/<group>]``    | Scalars          | ``observation.state`` / ``.target`` per wire-format block; joint   |
|                                  |                  | blocks split by ``spec.JOINT_GROUPS``, series named by joint      |
| ``action/joint_target/<group>``  | Scalars          | the PD position targets                                           |
| ``episode/reward``               | Scalars          | ``next.reward`` less the success bonus (its own scale)            |
| ``episode/return``               | Scalars          | the running sum of ``next.reward``, bonus included                |
| ``episode/done``, ``/success``   | Scalars (points) | a marker on the reward curve on each frame where the flag is set  |
| ``episode/events``               | TextLog          | the same frames in words (the outcome, the bonus)                 |
| ``episode/metadata``             | TextDocument     | the episode's metadata and scene record (markdown)                |
| ``world/floor``                  | Boxes3D          | a floor slab under everything (static)                            |
| ``world/obstacles/{boxes,cylinders}`` | Boxes3D / Cylinders3D | the primitives stored in ``observation.privileged`` (static), |
|                                  |                  | coloured by what they are (:func:`describe_obstacles`)            |
| ``world/obstacles/labels``       | Points3D         | one label per obstacle: "ceiling 1.17 m", "bar 0.08 m", "slit 0.40 m" |
| ``world/target``                 | Points3D         | ``target_w`` per frame                                            |
| ``world/base_trajectory``        | LineStrips3D     | the pelvis path of the whole episode (static)                     |
| ``world/robot``                  | LineStrips3D     | the G1's kinematic tree per frame (forward kinematics of the      |
|                                  |                  | recorded pelvis pose and joint angles)                            |
| ``world/camera``                 | Transform3D      | the depth camera's pose per frame (same forward kinematics)       |
| ``world/camera/image``           | Pinhole          | its intrinsics: the frustum (static)                              |
| ``world/depth_points``           | Points3D         | each new depth frame back-projected, world frame; invalid (0) and |
|                                  |                  | no-return pixels (within 5% of the far clip) left out             |

The depth camera's intrinsics are :class:`~dwmp_data.sim.depth.DepthConfig`'s (datasets do not
store a field of view; ``dwmp collect`` always uses the default). :func:`episode_blueprint` lays
the views out; :func:`record` writes the recording to an .rrd file, a spawned viewer or a served
web viewer.

What a user sees first (issue 15): the viewer opens following the recording to its last frame
(:data:`OPEN_PLAY_STATE`; Rerun's blueprint cannot place the time cursor), so every view is chosen
to hold data there; view titles fit a 1600 px screen (:data:`MAX_TITLE` in the depth grid);
plots show a legend only for 2 to :data:`LEGEND_MAX_SERIES` series (hovering names a curve);
truth is drawn as lines and predictions as markers in a tint of the truth's colour.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from urllib.parse import quote

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from dwmp_data.episodes import MM_PER_M, EpisodeData, depth_to_m
from dwmp_data.errors import UsageError
from dwmp_data.sim.depth import DepthConfig, pixel_rays
from dwmp_data.sim.rewards import RewardConfig
from dwmp_data.sim.robot import replay_kinematics
from dwmp_data.sim.scenes import FAMILIES, SceneError, make_scene, primitive_quat, primitives_from_privileged
from dwmp_data.spec import (
    ACTION,
    CONTROL_HZ,
    DEPTH_FAR,
    JOINT_GROUPS,
    JOINT_INDEX,
    JOINT_NAMES,
    MAX_PRIMITIVES,
    PRIVILEGED,
    STATE,
    TARGET,
    Layout,
    wire_signature,
)

APP_ID = "dwmp"
FRAME, TIME = "frame", "time"
DEPTH_TRUTH = "depth/truth"
PROPRIO, ACTIONS = "proprio", "action"
REWARD, RETURN, DONE, SUCCESS = "episode/reward", "episode/return", "episode/done", "episode/success"
EVENTS, METADATA = "episode/events", "episode/metadata"
WORLD = "world"
FLOOR, BOXES, CYLINDERS = "world/floor", "world/obstacles/boxes", "world/obstacles/cylinders"
LABELS = "world/obstacles/labels"
TARGET_POINT, TRAJECTORY, ROBOT = "world/target", "world/base_trajectory", "world/robot"
CAMERA, PINHOLE, DEPTH_POINTS = "world/camera", "world/camera/image", "world/depth_points"

FAR_MM = DEPTH_FAR * MM_PER_M
NO_RETURN = 0.95  # depth beyond this fraction of the far clip is "nothing hit" (plus noise)
#: Series colours (tab10): a joint keeps its colour in every plot, truth and prediction alike.
PALETTE = np.array(
    [
        [31, 119, 180],
        [255, 127, 14],
        [44, 160, 44],
        [214, 39, 40],
        [148, 103, 189],
        [140, 86, 75],
        [227, 119, 194],
        [127, 127, 127],
        [188, 189, 34],
        [23, 190, 207],
    ],
    np.uint8,
)
#: How a prediction differs from the truth it predicts, the same in every plot: truth is a line in
#: its series' colour, a prediction is markers (one shape per mode) in a lighter tint of that colour.
PREDICTION_MARKERS = {"rolling": "cross", "openloop": "circle"}
PREDICTION_TINT = 0.55  # share of white mixed into a predicted series' colour
#: A plot shows its legend (top right) for 2 up to this many series: beyond it the legend would
#: cover the curves (hovering a curve names it), and one series is named by the plot's title.
LEGEND_MAX_SERIES = 3
#: Longest view title that fits a depth-grid cell at 1600 px without being cut off.
MAX_TITLE = 14


# ---------------------------------------------------------------- column helpers
def time_columns(frames: np.ndarray, fps: int = CONTROL_HZ) -> list[rr.TimeColumn]:
    """Both timelines for the given frame indices."""
    frames = np.asarray(frames, np.int64)
    return [rr.TimeColumn(FRAME, sequence=frames), rr.TimeColumn(TIME, duration=frames / fps)]


def send_depth(
    rec: rr.RecordingStream,
    path: str,
    depth_mm: np.ndarray,
    frames: np.ndarray,
    depth_range: tuple[float, float] = (0.0, FAR_MM),
    colormap: str = "turbo",
) -> None:
    """uint16 millimetre images (n, H, W) as a DepthImage column: the pixels go out unchanged."""
    assert depth_mm.dtype == np.uint16 and depth_mm.ndim == 3 and len(depth_mm) == len(frames), (depth_mm.shape, len(frames))
    n, h, w = depth_mm.shape
    fmt = rr.components.ImageFormat(width=w, height=h, channel_datatype=rr.ChannelDatatype.U16)
    rec.log(path, rr.DepthImage.from_fields(format=fmt, meter=MM_PER_M, depth_range=depth_range, colormap=colormap), static=True)
    buf = np.ascontiguousarray(depth_mm, dtype="<u2").reshape(n, -1).view(np.uint8)
    rec.send_columns(path, indexes=time_columns(frames), columns=rr.DepthImage.columns(buffer=buf))


def tint(colors: np.ndarray, amount: float = PREDICTION_TINT) -> np.ndarray:
    """``colors`` mixed with white: a prediction's colour beside its truth's."""
    c = np.asarray(colors, np.float64)
    return np.round(c + (255.0 - c) * amount).astype(np.uint8)


def send_series(
    rec: rr.RecordingStream,
    path: str,
    values: np.ndarray,
    names: Sequence[str],
    frames: np.ndarray,
    width: float = 1.5,
    colors: np.ndarray | None = None,
    marker: str | None = None,
) -> None:
    """(n, k) values as k named series of one entity: lines, or with ``marker`` points of that
    shape (see :data:`PREDICTION_MARKERS`)."""
    values = np.asarray(values, np.float64).reshape(len(frames), -1)
    k = values.shape[1]
    assert len(names) == k, (path, names, values.shape)
    colors = PALETTE[np.arange(k) % len(PALETTE)] if colors is None else colors
    if marker is None:
        style = rr.SeriesLines(names=list(names), colors=colors, widths=[width] * k)
    else:
        style = rr.SeriesPoints(names=list(names), colors=colors, markers=[marker] * k, marker_sizes=[width] * k)
    rec.log(path, style, static=True)
    rec.send_columns(path, indexes=time_columns(frames), columns=rr.Scalars.columns(scalars=values))


def layout_series(root: str, layout: Layout, blocks: Sequence[str] | None = None) -> list[tuple[str, np.ndarray, list[str]]]:
    """(entity path, slot indices, series names) per plot of ``layout``: one per block, joint
    blocks split by joint group. Slot indices come from ``layout.slices``, never literals."""
    out = []
    for b in layout.blocks:
        if blocks is not None and b.name not in blocks:
            continue
        sl = layout.slices[b.name]
        if b.labels == JOINT_NAMES:
            for group, names in JOINT_GROUPS.items():
                cols = np.array([sl.start + JOINT_INDEX[n] for n in names])
                out.append((f"{root}/{b.name}/{group}", cols, [n.removesuffix("_joint") for n in names]))
        else:
            out.append((f"{root}/{b.name}", np.arange(sl.start, sl.stop), list(b.labels)))
    return out


def send_layout(
    rec: rr.RecordingStream,
    root: str,
    layout: Layout,
    values: np.ndarray,
    frames: np.ndarray,
    blocks: Sequence[str] | None = None,
    suffix: str = "",
    prediction: str | None = None,
) -> None:
    """A wire-format vector series (n, layout.size) as the plots of :func:`layout_series`; a
    ``prediction`` mode (a key of :data:`PREDICTION_MARKERS`) draws it as that mode's markers in
    the tint of the truth's colours."""
    assert values.shape == (len(frames), layout.size), (layout.name, values.shape, len(frames))
    for path, cols, names in layout_series(root, layout, blocks):
        colors = PALETTE[np.arange(len(cols)) % len(PALETTE)]
        if prediction is None:
            send_series(rec, path, values[:, cols], [n + suffix for n in names], frames, colors=colors)
        else:
            marker = PREDICTION_MARKERS[prediction]
            send_series(rec, path, values[:, cols], [n + suffix for n in names], frames, 2.0, tint(colors), marker)


# ---------------------------------------------------------------- the episode
def log_episode(rec: rr.RecordingStream, ep: EpisodeData, title: str, depth_cfg: DepthConfig | None = None) -> None:
    """Everything the dataset holds about ``ep``; ``title`` heads the metadata document."""
    frames = np.arange(len(ep))
    send_depth(rec, DEPTH_TRUTH, ep.depth_mm, frames)
    send_layout(rec, PROPRIO, STATE, ep.state, frames)
    send_layout(rec, PROPRIO, TARGET, ep.target, frames)
    send_layout(rec, ACTIONS, ACTION, ep.action, frames)
    _log_outcome(rec, ep, frames)
    cfg = depth_cfg or DepthConfig(height=ep.depth_mm.shape[1], width=ep.depth_mm.shape[2])
    _log_scene(rec, ep, frames, cfg)
    rec.log(METADATA, rr.TextDocument(metadata_markdown(ep, title, cfg), media_type=rr.MediaType.MARKDOWN), static=True)


def _log_outcome(rec: rr.RecordingStream, ep: EpisodeData, frames: np.ndarray) -> None:
    # The success bonus is ~100x a step's reward: left out of the per-step plot so that its terms
    # keep their scale (rewards.task_reward pays it on exactly the frames flagged next.success),
    # counted in the return and named in the events. The done / success markers sit on the curve.
    bonus = RewardConfig().w_success * ep.success.astype(np.float64)
    per_step = ep.reward.astype(np.float64) - bonus
    send_series(rec, REWARD, per_step, ["reward"], frames)
    send_series(rec, RETURN, np.cumsum(ep.reward.astype(np.float64)), ["return"], frames)
    events = []
    for path, flag, marker, color in ((DONE, ep.done, "diamond", (214, 39, 40)), (SUCCESS, ep.success, "circle", (44, 160, 44))):
        name = path.rsplit("/", 1)[1]
        rec.log(path, rr.SeriesPoints(names=name, markers=marker, marker_sizes=8.0, colors=color), static=True)
        at = frames[flag]
        if len(at):
            rec.send_columns(path, indexes=time_columns(at), columns=rr.Scalars.columns(scalars=per_step[at]))
        events += [(int(f), name) for f in at]
    if events:
        events.sort()
        outcome = ep.meta.outcome or "?"
        text = [
            f"frame {f}: {name} (outcome {outcome})"
            + (f", success bonus +{bonus[f]:g} in the return" if name == "success" else "")
            for f, name in events
        ]
        rec.send_columns(
            EVENTS,
            indexes=time_columns([f for f, _ in events]),
            columns=rr.TextLog.columns(text=text, level=["INFO"] * len(text)),
        )


def _log_scene(rec: rr.RecordingStream, ep: EpisodeData, frames: np.ndarray, cfg: DepthConfig) -> None:
    base_p = PRIVILEGED.get(ep.privileged, "base_pos_w").astype(np.float64)
    base_q = PRIVILEGED.get(ep.privileged, "base_quat_w").astype(np.float64)
    target_w = PRIVILEGED.get(ep.privileged, "target_w").astype(np.float64)
    prims = primitives_from_privileged(ep.privileged[0])

    xy = np.concatenate([base_p[:, :2], target_w[:, :2], np.array([p["pos"][:2] for p in prims]).reshape(-1, 2)])
    lo, hi = xy.min(0) - 1.0, xy.max(0) + 1.0
    rec.log(
        FLOOR,
        rr.Boxes3D(
            centers=[[*(lo + hi) / 2, -0.005]], half_sizes=[[*(hi - lo) / 2, 0.005]], colors=[(90, 102, 115)], fill_mode="solid"
        ),
        static=True,
    )
    kinds, labels = describe_obstacles(prims)
    if labels:
        rec.log(
            LABELS,
            rr.Points3D(
                [lb.at for lb in labels], radii=0.005, colors=[LABEL_COLOR], labels=[lb.text for lb in labels], show_labels=True
            ),
            static=True,
        )
    for path, kind in ((BOXES, "box"), (CYLINDERS, "cylinder")):
        idx = [i for i, p in enumerate(prims) if p["kind"] == kind]
        if not idx:
            continue
        ps = [prims[i] for i in idx]
        quats = [rr.Quaternion(xyzw=primitive_quat(p)[[1, 2, 3, 0]]) for p in ps]
        common = dict(
            centers=[p["pos"] for p in ps],
            quaternions=quats,
            colors=[OBSTACLE_COLORS[kinds[i]] for i in idx],
            fill_mode="solid",
        )
        if kind == "box":
            rec.log(path, rr.Boxes3D(half_sizes=[p["size"] for p in ps], **common), static=True)
        else:  # radius sx, half length sy
            rec.log(
                path,
                rr.Cylinders3D(radii=[p["size"][0] for p in ps], lengths=[2 * p["size"][1] for p in ps], **common),
                static=True,
            )
    rec.log(TRAJECTORY, rr.LineStrips3D([base_p], colors=[(66, 135, 245)], radii=0.01), static=True)
    rec.log(
        TARGET_POINT, rr.Points3D.from_fields(radii=0.08, colors=[TARGET_COLOR], labels=["target"], show_labels=True), static=True
    )
    rec.send_columns(TARGET_POINT, indexes=time_columns(frames), columns=rr.Points3D.columns(positions=target_w))

    kin = replay_kinematics(base_p, base_q, STATE.get(ep.state, "joint_pos").astype(np.float64))
    bones = kin.body_pos[:, kin.bones]  # (T, N, 2, 3): child and parent origin per bone
    rec.log(ROBOT, rr.LineStrips3D.from_fields(colors=[(230, 230, 230)], radii=0.015), static=True)
    rec.send_columns(
        ROBOT,
        indexes=time_columns(frames),
        columns=rr.LineStrips3D.columns(strips=bones.reshape(-1, 2, 3)).partition([len(kin.bones)] * len(frames)),
    )
    rec.send_columns(
        CAMERA, indexes=time_columns(frames), columns=rr.Transform3D.columns(translation=kin.camera_pos, mat3x3=kin.camera_mat)
    )
    rec.log(
        PINHOLE,
        rr.Pinhole(
            focal_length=list(cfg.focal_px),
            principal_point=[cfg.camera.cx + 0.5, cfg.camera.cy + 0.5],  # Rerun: from the pixel corner
            width=cfg.width,
            height=cfg.height,
            camera_xyz=rr.ViewCoordinates.RUB,
            image_plane_distance=0.3,
        ),
        static=True,
    )

    # Back-project each new camera frame (depth is held between 10 Hz frames) into the world.
    new = np.flatnonzero(np.r_[True, (ep.depth_mm[1:] != ep.depth_mm[:-1]).any((1, 2))])
    z = depth_to_m(ep.depth_mm[new]).reshape(len(new), -1)
    valid = (z > 0) & (z < NO_RETURN * cfg.far)
    cam = z[..., None] * pixel_rays(cfg)[None]  # (S, HW, 3) camera frame
    world = np.einsum("sij,skj->ski", kin.camera_mat[new], cam) + kin.camera_pos[new, None]
    rec.log(DEPTH_POINTS, rr.Points3D.from_fields(radii=0.012, colors=[(120, 200, 255)]), static=True)
    rec.send_columns(
        DEPTH_POINTS,
        indexes=time_columns(frames[new]),
        columns=rr.Points3D.columns(positions=world[valid].astype(np.float32)).partition(valid.sum(1)),
    )


#: Obstacle colours by what the obstacle is.
OBSTACLE_COLORS = {"ceiling": (70, 120, 200), "bar": (225, 90, 30), "slit": (150, 95, 50), "wall": (150, 95, 50)}
TARGET_COLOR = (25, 135, 60)
LABEL_COLOR = (20, 20, 20)  # labels are drawn in their entity's colour: near-black reads on both themes
WALL_TOP = 0.05  # a box whose underside is higher than this (m) is a ceiling, else a wall on the floor


@dataclass(frozen=True)
class ObstacleLabel:
    text: str  # "ceiling 1.17 m", "bar 0.08 m", "slit 0.40 m", "wall"
    at: tuple[float, float, float]  # where the label sits (world frame): beside, not inside, the obstacle


def describe_obstacles(prims: list[dict]) -> tuple[list[str], list[ObstacleLabel]]:
    """What each stored primitive is, from its geometry alone (imported or edited scenes get it
    too): its kind (a key of :data:`OBSTACLE_COLORS`) and one label per obstacle: a ceiling by its
    underside, a bar by its top, a pair of walls by the slit between them (along the walls)."""
    kinds: list[str] = [""] * len(prims)
    labels, walls = [], []
    for i, p in enumerate(prims):
        (x, y, z), size = p["pos"], p["size"]
        if p["kind"] == "cylinder":  # radius size[0], axis horizontal
            kinds[i] = "bar"
            labels.append(ObstacleLabel(f"bar {z + size[0]:.2f} m", (x, y, z + size[0] + 0.15)))
        elif z - size[2] > WALL_TOP:
            kinds[i] = "ceiling"
            labels.append(ObstacleLabel(f"ceiling {z - size[2]:.2f} m", (x, y, z - size[2] - 0.1)))
        else:
            walls.append(i)
    while walls:
        i = walls.pop(0)
        a = prims[i]
        normal = np.array([np.cos(a["yaw"]), np.sin(a["yaw"])])  # the box's local x: its thickness
        for j in walls:
            b = prims[j]
            d = np.subtract(b["pos"][:2], a["pos"][:2])
            if abs(np.sin(b["yaw"] - a["yaw"])) < 1e-3 and abs(d @ normal) < 1e-3:
                gap = np.linalg.norm(d) - a["size"][1] - b["size"][1]
                kinds[i] = kinds[j] = "slit"
                # in the gap's middle, at shoulder height
                mid = np.asarray(a["pos"][:2]) + d / np.linalg.norm(d) * (a["size"][1] + gap / 2)
                labels.append(ObstacleLabel(f"slit {gap:.2f} m", (mid[0], mid[1], 1.3)))
                walls.remove(j)
                break
        else:
            kinds[i] = "wall"
            labels.append(ObstacleLabel("wall", (a["pos"][0], a["pos"][1], 2 * a["size"][2] + 0.1)))
    return kinds, labels


def metadata_markdown(ep: EpisodeData, title: str, cfg: DepthConfig) -> str:
    m = ep.meta
    rows = [
        ("frames", f"{len(ep)} ({len(ep) / CONTROL_HZ:.2f} s at {CONTROL_HZ} Hz)"),
        ("outcome", m.outcome),
        ("return", f"{ep.reward.sum():.3f}"),
        ("family / split", f"{m.family} / {m.split}"),
        ("seed", m.seed),
        ("difficulty", m.difficulty),
        ("policy", m.policy_id),
        ("phase", m.phase),
        ("exploration level", m.exploration),
        ("obstacle contact steps", m.contact_steps),
        ("plan index", m.plan_index),
        (
            "depth",
            f"{cfg.height}x{cfg.width} uint16 mm, far {cfg.far} m, fov {'x'.join(f'{a:.0f}' for a in cfg.camera.fov_deg)} deg",
        ),
        ("wire format", wire_signature((cfg.height, cfg.width))),
    ]
    lines = [f"# {title}", "", "| field | value |", "|---|---|", *[f"| {k} | {v} |" for k, v in rows], "", "## Scene"]
    prims = primitives_from_privileged(ep.privileged[0])
    lines += [
        "",
        f"{len(prims)} obstacle primitive(s) stored in `observation.privileged`:",
        "",
        "| kind | centre (m) | half size (m) | yaw (rad) |",
        "|---|---|---|---|",
    ]
    lines += [f"| {p['kind']} | {_fmt(p['pos'])} | {_fmt(p['size'])} | {p['yaw']:.3f} |" for p in prims]
    lines += ["", _scene_record_text(ep, prims)]
    return "\n".join(lines)


def _fmt(v) -> str:
    return "(" + ", ".join(f"{x:.3f}" for x in v) + ")"


def _scene_record_text(ep: EpisodeData, prims: list[dict]) -> str:
    """The scene regenerated from the episode's (family, split, seed, difficulty), checked against
    the stored primitives."""
    m = ep.meta
    if m.family not in FAMILIES or m.seed is None or m.seed < 0 or m.difficulty is None:
        return "No scene record: the episode has no generator metadata (e.g. an imported real log)."
    try:
        scene = make_scene(m.family, m.split, int(m.seed), float(m.difficulty))
    except SceneError as e:
        return f"The scene record could not be regenerated: {e}"
    stored = np.stack([PRIVILEGED.get(ep.privileged[0], f"obstacle{i}") for i in range(MAX_PRIMITIVES)])
    same = np.allclose(scene.primitive_table(), stored, atol=1e-5)
    parts = [
        f"Scene record regenerated from ({m.family}, {m.split}, seed {m.seed}, difficulty {m.difficulty}): "
        + ("matches the stored primitives." if same else "**differs from the stored primitives** (another scene version?)."),
        "",
        "| component | centre (m) | yaw (rad) | parameters |",
        "|---|---|---|---|",
    ]
    parts += [
        f"| {c.kind} | {_fmt(c.center)} | {c.yaw:.3f} | " + ", ".join(f"{k} {v:.3f}" for k, v in c.params.items()) + " |"
        for c in scene.components
    ]
    parts += ["", f"target {_fmt(scene.target)}"]
    return "\n".join(parts)


# ---------------------------------------------------------------- blueprint
def scene_view(ep: EpisodeData) -> rrb.Spatial3DView:
    """The 3D scene from behind the start, above the robot's head and to one side, looking at the
    obstacles: the gap under a ceiling, a bar's height and a slit's width read in perspective
    (from straight behind, a ceiling is a wall floating in the air)."""
    base = PRIVILEGED.get(ep.privileged, "base_pos_w").astype(np.float64)
    target = PRIVILEGED.get(ep.privileged, "target_w")[0].astype(np.float64)
    prims = primitives_from_privileged(ep.privileged[0])
    start = base[0, :2]
    look = np.mean([p["pos"][:2] for p in prims], 0) if prims else (start + target[:2]) / 2
    along = target[:2] - start
    along /= max(np.linalg.norm(along), 1e-6)
    side = np.array([-along[1], along[0]])
    eye = look - 3.4 * along + 2.0 * side
    return rrb.Spatial3DView(
        origin=WORLD,
        name="scene",
        eye_controls=rrb.EyeControls3D(position=[eye[0], eye[1], 2.3], look_target=[look[0], look[1], 0.6]),
    )


def depth_view(path: str, name: str) -> rrb.Spatial2DView:
    assert len(name) <= MAX_TITLE, f"view title {name!r} is cut off in the depth grid; details go in the guide"
    return rrb.Spatial2DView(origin=path, name=name)


def legend(series: int) -> rrb.PlotLegend:
    """Shown for a few series; hidden for one (the title names it) and beyond
    :data:`LEGEND_MAX_SERIES` (it would cover the plot)."""
    return rrb.PlotLegend(corner=rrb.Corner2D.RightTop, visible=1 < series <= LEGEND_MAX_SERIES)


def plot_views(
    root: str, layout: Layout, block: str, label: str = "", extra: Callable[[str], list[str]] | None = None
) -> list[rrb.TimeSeriesView]:
    """One time-series view per plot of a block (per joint group for joint blocks), titled
    ``label [group]``; ``extra(path)`` names more entities to draw in the same view (predictions
    of the same series)."""
    views = []
    for path, _, names in layout_series(root, layout, [block]):
        group = path.removeprefix(f"{root}/{block}").strip("/")
        more = extra(path) if extra else []
        views.append(
            rrb.TimeSeriesView(
                origin="/",
                contents=[f"/{path}", *(f"/{p}" for p in more)],
                name=f"{label or block} {group}".strip(),
                plot_legend=legend(len(names) * (1 + len(more))),
            )
        )
    return views


def episode_tabs(
    extra: Callable[[str], list[str]] | None = None, more: dict[str, list[rrb.View]] | None = None
) -> list[rrb.Container]:
    """The raw episode's plots, one tab per kind; ``extra`` adds entities to the proprioception
    plots (see :func:`plot_views`), ``more`` appends views to the tab of that name."""

    def tab(name, views):
        return rrb.Vertical(*views, *(more or {}).get(name, []), name=name)

    base = [v for b in ("lin_vel_b", "ang_vel_b", "gravity_b", "gait_clock") for v in plot_views(PROPRIO, STATE, b, extra=extra)]
    return [
        tab("joint positions", plot_views(PROPRIO, STATE, "joint_pos", "q", extra)),
        tab("joint velocities", plot_views(PROPRIO, STATE, "joint_vel", "dq", extra)),
        tab("actions", plot_views(ACTIONS, ACTION, "joint_target", "q target")),
        tab("base", [*base, *plot_views(PROPRIO, TARGET, "target_h", "target (heading frame)", extra)]),
        tab(
            "episode",
            [
                rrb.TimeSeriesView(
                    origin="/",
                    contents=[f"/{REWARD}", f"/{DONE}", f"/{SUCCESS}"],
                    name="reward per step (success bonus: in the return), done, success",
                    plot_legend=legend(3),
                ),
                rrb.TimeSeriesView(origin=f"/{RETURN}", name="return (success bonus included)", plot_legend=legend(1)),
                rrb.TextLogView(origin=f"/{EVENTS}", name="events"),
            ],
        ),
    ]


def frame_range(first: int, last: int) -> rrb.components.AbsoluteTimeRange:
    """Frames [first, last] on the ``time`` timeline (nanoseconds at the control rate)."""
    ns = 1_000_000_000 // CONTROL_HZ
    return rrb.components.AbsoluteTimeRange(min=first * ns, max=last * ns)


#: How the viewer opens: following the recording to its last frame, where every panel holds data
#: (predictions hold their last value; see dwmp_models.inspect).
OPEN_PLAY_STATE = "following"


def episode_blueprint(
    ep: EpisodeData,
    depth_panel: rrb.Container | None = None,
    tabs_extra: Callable[[str], list[str]] | None = None,
    tabs_more: dict[str, list[rrb.View]] | None = None,
    last_tabs: Sequence[rrb.Container] = (),
    metadata_tab: bool = False,
    highlight: tuple[int, int] | None = None,
) -> rrb.Blueprint:
    """3D scene above the depth views on the left, tabs of plots on the right (joint positions
    open). Without a ``depth_panel`` the stored depth sits beside the metadata, else
    ``metadata_tab`` puts it in a tab; ``tabs_extra`` / ``tabs_more`` go to :func:`episode_tabs`;
    ``highlight`` (first, last frame) is selected on the time panel (e.g. the open-loop window)."""
    meta = rrb.TextDocumentView(origin=f"/{METADATA}", name="metadata")
    if depth_panel is None:
        depth_panel = rrb.Horizontal(depth_view(DEPTH_TRUTH, "depth (stored)"), meta)
    tabs = [*episode_tabs(tabs_extra, tabs_more), *last_tabs, *([rrb.Vertical(meta, name="metadata")] if metadata_tab else [])]
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(scene_view(ep), depth_panel, row_shares=[1, 1]), rrb.Tabs(*tabs, active_tab=0), column_shares=[3, 2]
        ),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(
            timeline=TIME,
            state="collapsed",
            play_state=OPEN_PLAY_STATE,
            time_selection=None if highlight is None else frame_range(*highlight),
        ),
        auto_views=False,
        auto_layout=False,
    )


# ---------------------------------------------------------------- where the recording goes
SINKS = ("save", "spawn", "serve")


#: Where a served viewer listens unless told otherwise: this machine only.
LOCALHOST = "127.0.0.1"


@dataclass(frozen=True)
class Sink:
    """``save`` to an .rrd file (headless), ``spawn`` the desktop viewer, or ``serve`` the web
    viewer (gRPC on ``grpc_port``, the viewer page on ``web_port``, both on ``bind``: localhost
    unless widened on purpose)."""

    mode: str = "save"
    path: Path | None = None
    web_port: int = 9090
    grpc_port: int = 9876
    bind: str = LOCALHOST

    def __post_init__(self):
        if self.mode not in SINKS:
            raise UsageError(f"unknown sink {self.mode!r}; choose one of {', '.join(SINKS)}")
        if self.mode == "save":
            if self.path is None:
                raise UsageError("saving needs a file name (--save out.rrd)")
            if Path(self.path).is_dir():
                raise UsageError(f"--save {self.path} is a directory; give a file name such as episode.rrd")
        try:
            socket.getaddrinfo(self.bind, None)
        except (socket.gaierror, UnicodeError):
            raise UsageError(f"--bind {self.bind!r} is not an address of this machine (e.g. 127.0.0.1, 0.0.0.0)") from None

    @property
    def public(self) -> bool:
        """Whether the server is reachable from other machines."""
        return self.bind not in (LOCALHOST, "localhost", "::1")


@dataclass
class Recording:
    stream: rr.RecordingStream  # keep it alive while a spawned viewer reads from it
    location: str  # the .rrd path, the web viewer's address or the spawned viewer's gRPC address
    server: subprocess.Popen | None = None  # the viewer process serving the recording (``serve``)
    scratch: Path | None = field(default=None, repr=False)  # the served .rrd's directory

    def close(self) -> None:
        """Stop serving and remove the served copy of the recording."""
        if self.server is not None and self.server.poll() is None:
            # Its own process group: the `rerun` entry point is a wrapper that runs the viewer binary.
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self.server.pid, signal.SIGTERM)
            try:
                self.server.wait(timeout=10)
            except subprocess.TimeoutExpired:
                os.killpg(self.server.pid, signal.SIGKILL)
                self.server.wait()
        if self.scratch is not None:
            shutil.rmtree(self.scratch, ignore_errors=True)


def _port_free(port: int, host: str = "0.0.0.0") -> bool:
    with socket.socket() as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host, port))
        except OSError:
            return False
    return True


def _viewer_executable() -> str | None:
    exe = Path(sys.executable).with_name("rerun")  # the viewer installed beside this Python
    return str(exe) if exe.exists() else None


def _viewer_binary() -> str | None:
    """The viewer binary itself, not the ``rerun`` entry point (a Python wrapper that runs it as a
    child): a server started as the binary can be tied to dwmp's lifetime (:func:`_die_with_parent`)."""
    import importlib.util

    spec = importlib.util.find_spec("rerun_cli")
    if spec is None or spec.origin is None:
        return None
    exe = Path(spec.origin).with_name("rerun")
    return str(exe) if exe.is_file() and os.access(exe, os.X_OK) else None


def _die_with_parent() -> None:
    """In the server's child process: the kernel sends it SIGTERM when dwmp dies, however it dies
    (a SIGKILLed ``inspect --serve`` left an orphaned server spinning a core)."""
    import ctypes

    ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG


def viewer_env() -> dict[str, str]:
    """The environment for a Rerun viewer dwmp starts: its analytics off, without touching the
    user's own Rerun settings (a dwmp-owned config directory, made once with Rerun's own
    ``rerun analytics disable``)."""
    home = Path(tempfile.gettempdir()) / f"dwmp-rerun-config-{os.getuid()}"
    env = dict(os.environ, XDG_CONFIG_HOME=str(home))
    exe = _viewer_executable()
    if exe is not None and not (home / "rerun" / "analytics.json").exists():
        subprocess.run([exe, "analytics", "disable"], env=env, capture_output=True, timeout=30, check=False)
    return env


def _serve(rrd: Path, sink: Sink, scratch: Path, stream: rr.RecordingStream) -> Recording:
    """Serve a finished .rrd with Rerun's own server, bound to ``sink.bind`` (the Python API binds every interface)."""
    exe = _viewer_executable()
    if exe is None:
        raise UsageError("the Rerun viewer executable is missing beside this Python; reinstall rerun-sdk")
    exe = _viewer_binary() or exe
    cmd = [exe, "--serve-web", "--bind", sink.bind, "--web-viewer-port", str(sink.web_port), "--port", str(sink.grpc_port)]
    log = scratch / "server.log"
    with log.open("wb") as fh:
        proc = subprocess.Popen(
            [*cmd, str(rrd)],
            env=viewer_env(),
            stdout=fh,
            stderr=subprocess.STDOUT,
            start_new_session=True,
            preexec_fn=_die_with_parent if sys.platform.startswith("linux") else None,
        )
    host = "localhost" if not sink.public else socket.gethostname()
    rec = Recording(stream, "", proc, scratch)
    deadline = time.monotonic() + 30
    probe = LOCALHOST if sink.bind in ("0.0.0.0", "::") else sink.bind
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            tail = log.read_text(errors="replace").strip().splitlines()[-3:]
            rec.close()
            raise UsageError(f"the Rerun server stopped at once: {' / '.join(tail) or 'no output'}")
        with contextlib.suppress(OSError), socket.create_connection((probe, sink.web_port), timeout=1):
            uri = f"rerun+http://{host}:{sink.grpc_port}/proxy"
            rec.location = f"http://{host}:{sink.web_port}/?url={quote(uri, safe='')}"
            return rec
        time.sleep(0.2)
    rec.close()
    raise UsageError(f"the Rerun server did not open port {sink.web_port} within 30 s")


def record(sink: Sink, blueprint: rrb.Blueprint, name: str, fill: Callable[[rr.RecordingStream], None]) -> Recording:
    """Open ``sink``, let ``fill`` log into it, and finish. A saved file appears only complete:
    it is written under a temporary name and renamed at the end (removed if ``fill`` fails). A served
    recording is written completely first, then served (call :meth:`Recording.close` to stop)."""
    rec = rr.RecordingStream(APP_ID)
    rec.send_recording_name(name)
    if sink.mode == "serve":
        for port, flag in ((sink.grpc_port, "--grpc-port"), (sink.web_port, "--web-port")):
            if not _port_free(port, sink.bind):
                raise UsageError(f"port {port} is in use; pass another {flag}")
        scratch = Path(tempfile.mkdtemp(prefix="dwmp-serve-"))
        try:
            served = record(Sink("save", scratch / "recording.rrd"), blueprint, name, fill)
            return _serve(Path(served.location), sink, scratch, served.stream)
        except BaseException:
            shutil.rmtree(scratch, ignore_errors=True)
            raise
    if sink.mode == "save":
        out = Path(sink.path)
        out.parent.mkdir(parents=True, exist_ok=True)
        tmp = out.with_name(f".{out.stem}.{os.getpid()}.part{out.suffix}")
        rec.save(tmp, default_blueprint=blueprint)
        try:
            try:
                fill(rec)
                rec.flush()
            finally:
                rec.disconnect()  # closes the file either way
            tmp.replace(out)
        finally:
            tmp.unlink(missing_ok=True)  # only left when something failed
        return Recording(rec, str(out))
    with _environ(viewer_env()):  # the spawned viewer inherits it: analytics off
        rr.spawn(port=sink.grpc_port, recording=rec, default_blueprint=blueprint, executable_path=_viewer_executable())
    fill(rec)
    rec.flush()
    return Recording(rec, f"rerun+http://127.0.0.1:{sink.grpc_port}/proxy")


@contextlib.contextmanager
def _environ(env: dict[str, str]):
    old = dict(os.environ)
    os.environ.update(env)
    try:
        yield
    finally:
        os.environ.clear()
        os.environ.update(old)


def inspect_episode(dataset: Path | str, episode: int, sink: Sink, log=None) -> Recording:
    """The raw episode (no model) into ``sink``, laid out by :func:`episode_blueprint`."""
    from dwmp_data.sampler import read_dataset_episode

    ep = read_dataset_episode(dataset, episode, log=log)
    title = f"{dataset} episode {episode}"
    return record(sink, episode_blueprint(ep), title, lambda rec: log_episode(rec, ep, title))
