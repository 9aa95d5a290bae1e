"""Which robot body touched which obstacle, and when: the contact events of one episode.

A foot clipping a bar and a shoulder hitting a slit wall are different failures; the env's
``contact_steps`` count cannot tell them apart. :class:`ContactLog` keeps, per (robot body,
obstacle primitive) pair, the first and last control step in contact and the number of steps in
contact. Steps are frame indices: frame ``t``'s action led into the contact (what the frame's
``next.*`` columns record). Obstacles are named by :meth:`SceneRecord.obstacle_names` (``bar0``,
``narrow0:wall_left``), bodies by the G1's own link names (``left_ankle_roll_link``).

The step loop only pays when an obstacle contact exists: ids are kept as they are, and names
(cached at reset) are looked up once, when the events are read.
"""

from __future__ import annotations

import json
import re
from collections import defaultdict
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass

import mujoco
import numpy as np

from dwmp_data.sim.robot import OBSTACLE_PREFIX


@dataclass(frozen=True)
class ContactEvent:
    body: str  # robot link, e.g. left_ankle_roll_link
    obstacle: str  # obstacle primitive, e.g. bar0, narrow0:wall_left
    first_step: int
    last_step: int
    steps: int  # steps in contact, first_step..last_step (at most last_step - first_step + 1)

    @property
    def obstacle_type(self) -> str:
        """The obstacle without its index: ``bar``, ``narrow:wall_left``."""
        return re.sub(r"\d+(?=:|$)", "", self.obstacle, count=1)


def events_to_json(events: Iterable[ContactEvent]) -> str:
    """The compact JSON stored in a dataset's ``episode.contacts`` column."""
    return json.dumps([asdict(e) for e in events], separators=(",", ":"))


def events_from_json(text: str | None) -> tuple[ContactEvent, ...]:
    """The inverse of :func:`events_to_json`; None (a dataset written before contacts were recorded) is none."""
    return tuple(ContactEvent(**e) for e in json.loads(text)) if text else ()


class ContactLog:
    """The contact events of the current episode in one compiled model (rebuilt at every reset)."""

    def __init__(self, m: mujoco.MjModel, obstacle_geoms: np.ndarray, obstacle_names: Sequence[str]):
        self._body_of = m.geom_bodyid.copy()
        self._body_name = [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, b) or f"body{b}" for b in range(m.nbody)]
        self._obstacle_name = {}
        for g in obstacle_geoms:
            i = int(mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, int(g)).removeprefix(OBSTACLE_PREFIX))
            self._obstacle_name[int(g)] = obstacle_names[i] if i < len(obstacle_names) else f"obstacle{i}"
        self._spans: dict[tuple[int, int], list[int]] = {}  # (robot body, obstacle geom) -> first, last, steps

    def record(self, step: int, geoms: np.ndarray, is_obstacle: np.ndarray) -> None:
        """Note this step's obstacle contacts: ``geoms`` (k, 2) geom pairs, each with one obstacle geom."""
        spans = self._spans
        for a, b in geoms.tolist():
            obstacle, robot = (a, b) if is_obstacle[a] else (b, a)
            key = (int(self._body_of[robot]), obstacle)
            span = spans.get(key)
            if span is None:
                spans[key] = [step, step, 1]
            elif span[1] != step:  # several contact points of one pair in a step count once
                span[1] = step
                span[2] += 1

    def events(self) -> tuple[ContactEvent, ...]:
        out = [
            ContactEvent(self._body_name[body], self._obstacle_name[geom], first, last, steps)
            for (body, geom), (first, last, steps) in self._spans.items()
        ]
        return tuple(sorted(out, key=lambda e: (e.first_step, e.body, e.obstacle)))


def contact_breakdown(episodes: Iterable[Sequence[ContactEvent]]) -> list[dict]:
    """Which robot bodies touched which obstacles over several episodes: one row per (obstacle type,
    body) with the episodes it happened in and its steps in contact summed over them, most episodes first."""
    rows: dict[tuple[str, str], dict] = defaultdict(lambda: {"episodes": 0, "steps": 0})
    for events in episodes:
        for key in {(e.obstacle_type, e.body) for e in events}:
            rows[key]["episodes"] += 1
        for e in events:
            rows[(e.obstacle_type, e.body)]["steps"] += e.steps
    out = [{"obstacle": o, "body": b, **v} for (o, b), v in rows.items()]
    return sorted(out, key=lambda r: (-r["episodes"], -r["steps"], r["obstacle"], r["body"]))
