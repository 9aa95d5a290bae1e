"""Obstacle scenes: deterministic functions of (family, split, seed, difficulty).

Geometry follows the HumanoidPF procedural generator (docs/g1_facts.md §6): walking direction +x,
each obstacle spans 2 m across the path. A scene is a list of *components* (one ceiling, bar or
slit wall each, in the order the robot meets them) expanded into MuJoCo *primitives* (boxes and
cylinders). The :class:`SceneRecord` is what every dataset episode stores.

Splits: ``seen`` and ``unseen`` draw from disjoint parameter bands (obstacle distance, yaw,
lateral offset, size jitter, spacing and, for multi-obstacle families, the order of the
components), so no seen seed can produce an unseen layout.
"""

from __future__ import annotations

import json
import math
from collections import Counter
from dataclasses import asdict, dataclass, field

import numpy as np

from dwmp_data.errors import SceneError
from dwmp_data.spec import MAX_PRIMITIVES, OBSTACLE_FIELDS, PRIVILEGED

FAMILIES = ("ceil", "bar", "narrow", "mbar", "mceilbar")
SPLITS = ("seen", "unseen")
PRIMITIVE_KINDS = ("box", "cylinder")
SCENE_VERSION = 1

#: Which components make up each family, in the seen order (the unseen split reverses it).
FAMILY_COMPONENTS: dict[str, tuple[str, ...]] = {
    "ceil": ("ceil",),
    "bar": ("bar",),
    "narrow": ("narrow",),
    "mbar": ("bar", "narrow"),
    "mceilbar": ("bar", "ceil", "narrow"),
}
#: The primitives each component kind expands into, in :meth:`Component.primitives`' order (a slit
#: is two walls: the right one, then the left one, looking along the obstacle's normal).
COMPONENT_PARTS: dict[str, tuple[str, ...]] = {"ceil": ("",), "bar": ("",), "narrow": ("wall_right", "wall_left")}
#: The slit of the multi-obstacle families is fixed at 0.9 m (HumanoidPF).
MULTI_SLIT = 0.9
SPAN_Y = 1.0  # half width of every obstacle across the path


def parse_families(text: str | list[str]) -> list[str]:
    names = [s.strip() for s in (text.split(",") if isinstance(text, str) else text) if s.strip()]
    if not names:
        raise SceneError(f"no scene family given; choose from {', '.join(FAMILIES)}")
    unknown = [n for n in names if n not in FAMILIES]
    if unknown:
        raise SceneError(f"unknown scene famil{'y' if len(unknown) == 1 else 'ies'} {unknown}; choose from {', '.join(FAMILIES)}")
    return names


def check_split(split: str) -> str:
    if split not in SPLITS:
        raise SceneError(f"unknown split {split!r}; choose from {', '.join(SPLITS)}")
    return split


@dataclass(frozen=True)
class Component:
    """One obstacle as the teacher reasons about it, in its own frame (x along its normal).

    ``center`` is the obstacle's centre on the floor, ``yaw`` the direction of its normal; params:
    ceil: ``underside``, ``depth`` (extent along the normal); bar: ``radius``, ``axis_z``;
    narrow: ``slit`` (width), ``slit_offset`` (along the wall), ``thickness``.
    """

    kind: str
    center: tuple[float, float]
    yaw: float
    params: dict[str, float]

    @property
    def normal(self) -> np.ndarray:
        return np.array([math.cos(self.yaw), math.sin(self.yaw)])

    @property
    def tangent(self) -> np.ndarray:
        return np.array([-math.sin(self.yaw), math.cos(self.yaw)])

    @property
    def gate(self) -> np.ndarray:
        """Where the passage is: the slit centre for a wall, the centre otherwise."""
        c = np.asarray(self.center)
        return c + self.tangent * self.params.get("slit_offset", 0.0)

    @property
    def half_depth(self) -> float:
        """Half extent along the normal (what the robot must clear)."""
        p = self.params
        return {"ceil": p.get("depth", 0.2) / 2, "bar": p.get("radius", 0.0), "narrow": p.get("thickness", 0.12) / 2}[self.kind]

    def primitives(self) -> list[dict]:
        cx, cy = self.center
        p, t = self.params, self.tangent
        if self.kind == "ceil":
            return [_prim("box", cx, cy, p["underside"] + 0.5, p["depth"] / 2, SPAN_Y, 0.5, self.yaw)]
        if self.kind == "bar":
            return [_prim("cylinder", cx, cy, p["axis_z"], p["radius"], SPAN_Y, 0.0, self.yaw)]
        if self.kind == "narrow":
            out = []
            half_slit, off = p["slit"] / 2, p["slit_offset"]
            for sign in (-1.0, 1.0):
                inner, outer = off + sign * half_slit, sign * (SPAN_Y + abs(off))
                mid, half = (inner + outer) / 2, abs(outer - inner) / 2
                out.append(_prim("box", cx + t[0] * mid, cy + t[1] * mid, 0.75, p["thickness"] / 2, half, 0.75, self.yaw))
            return out
        raise SceneError(f"unknown component kind {self.kind!r}")


def _prim(kind, cx, cy, cz, sx, sy, sz, yaw) -> dict:
    return {"kind": kind, "pos": [float(cx), float(cy), float(cz)], "size": [float(sx), float(sy), float(sz)], "yaw": float(yaw)}


@dataclass(frozen=True)
class SceneRecord:
    """Everything needed to rebuild a scene exactly; JSON-serialisable."""

    family: str
    split: str
    seed: int
    difficulty: float
    components: tuple[Component, ...]
    target: tuple[float, float, float]
    version: int = SCENE_VERSION
    primitives: tuple[dict, ...] = field(default=())

    def __post_init__(self):
        if not self.primitives:
            prims = tuple(p for c in self.components for p in c.primitives())
            object.__setattr__(self, "primitives", prims)
        if len(self.primitives) > MAX_PRIMITIVES:
            raise SceneError(f"scene has {len(self.primitives)} primitives; the wire format holds {MAX_PRIMITIVES}")

    def to_dict(self) -> dict:
        d = asdict(self)
        d["components"] = [asdict(c) for c in self.components]
        d["primitives"] = list(self.primitives)
        return d

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)

    @classmethod
    def from_dict(cls, d: dict) -> SceneRecord:
        if d.get("version") != SCENE_VERSION:
            raise SceneError(f"scene record version {d.get('version')} is not supported (expected {SCENE_VERSION})")
        comps = tuple(Component(c["kind"], tuple(c["center"]), c["yaw"], dict(c["params"])) for c in d["components"])
        return cls(
            d["family"],
            d["split"],
            int(d["seed"]),
            float(d["difficulty"]),
            comps,
            tuple(d["target"]),
            d["version"],
            tuple(d["primitives"]),
        )

    @classmethod
    def from_json(cls, text: str) -> SceneRecord:
        return cls.from_dict(json.loads(text))

    def obstacle_names(self) -> tuple[str, ...]:
        """A readable name per primitive, for contact reports: the component's kind, its index among
        the components of that kind, and the part of a two-wall slit (``bar0``, ``narrow0:wall_left``)."""
        names, count = [], Counter()
        for c in self.components:
            names += [f"{c.kind}{count[c.kind]}" + (f":{part}" if part else "") for part in COMPONENT_PARTS[c.kind]]
            count[c.kind] += 1
        if len(names) != len(self.primitives):  # primitives stored without the components they came from
            return tuple(f"obstacle{i}" for i in range(len(self.primitives)))
        return tuple(names)

    def primitive_table(self) -> np.ndarray:
        """(MAX_PRIMITIVES, len(OBSTACLE_FIELDS)) rows for the privileged observation."""
        out = np.zeros((MAX_PRIMITIVES, len(OBSTACLE_FIELDS)), dtype=np.float32)
        for i, p in enumerate(self.primitives):
            out[i] = [1.0, PRIMITIVE_KINDS.index(p["kind"]), *p["pos"], *p["size"], p["yaw"]]
        return out


def primitives_from_privileged(privileged: np.ndarray) -> list[dict]:
    """The obstacle primitives stored in one ``observation.privileged`` vector, as
    :attr:`SceneRecord.primitives` dicts (the inverse of :meth:`SceneRecord.primitive_table`)."""
    f = {name: i for i, name in enumerate(OBSTACLE_FIELDS)}
    out = []
    for i in range(MAX_PRIMITIVES):
        o = PRIVILEGED.get(np.asarray(privileged), f"obstacle{i}").astype(np.float64)
        if o[f["present"]] < 0.5:
            continue
        k = int(round(o[f["kind"]]))
        if not 0 <= k < len(PRIMITIVE_KINDS):
            raise SceneError(f"obstacle {i} has unknown primitive kind {k}")
        out.append(_prim(PRIMITIVE_KINDS[k], *o[[f["cx"], f["cy"], f["cz"], f["sx"], f["sy"], f["sz"], f["yaw"]]]))
    return out


def primitive_quat(p: dict) -> np.ndarray:
    """Orientation (w, x, y, z) of a primitive whose own axis is z: the yaw about the world z, and
    for a cylinder a further 90 degrees about x, which lays its axis along the obstacle's y."""
    cy, sy = math.cos(p["yaw"] / 2), math.sin(p["yaw"] / 2)
    if p["kind"] != "cylinder":
        return np.array([cy, 0.0, 0.0, sy])
    c = math.cos(math.pi / 4)  # (cy, 0, 0, sy) * (c, c, 0, 0), Hamilton product
    return np.array([cy * c, cy * c, sy * c, sy * c])


def _lerp(a: float, b: float, t: float) -> float:
    return a + (b - a) * t


def _band(rng: np.random.Generator, split: str, seen: tuple[float, float], unseen: tuple[float, float], signed=False) -> float:
    """Draw from the split's band; ``signed`` draws |value| from the band with a random sign."""
    lo, hi = seen if split == "seen" else unseen
    v = float(rng.uniform(lo, hi))
    return v * (1 if rng.random() < 0.5 else -1) if signed else v


def _component_params(kind: str, rng, split: str, difficulty: float, multi: bool) -> dict[str, float]:
    if kind == "ceil":
        return {
            "underside": _lerp(1.15, 1.0, difficulty) + _band(rng, split, (0.0, 0.05), (0.05, 0.10)),
            "depth": _band(rng, split, (0.2, 0.25), (0.3, 0.45)),
        }
    if kind == "bar":
        # Top of the bar 0.08 (easy) -> 0.13 (shin, 0.5) -> 0.18 (hard); unseen bars are thinner.
        top = _lerp(0.08, 0.18, difficulty)
        radius = _band(rng, split, (0.075, 0.09), (0.05, 0.065))
        return {"radius": radius, "axis_z": top - radius}
    if kind == "narrow":
        slit = MULTI_SLIT if multi else _lerp(0.4, 0.25, difficulty) + _band(rng, split, (0.0, 0.08), (0.08, 0.15))
        return {
            "slit": slit,
            "slit_offset": _band(rng, split, (0.0, 0.15), (0.15, 0.3), signed=True),
            "thickness": _band(rng, split, (0.10, 0.14), (0.18, 0.25)),
        }
    raise SceneError(kind)


def make_scene(family: str, split: str, seed: int, difficulty: float = 0.0) -> SceneRecord:
    """The scene for (family, split, seed, difficulty); same arguments, same scene."""
    parse_families([family])
    check_split(split)
    if not isinstance(seed, (int, np.integer)) or seed < 0:
        raise SceneError(f"seed must be a non-negative integer, got {seed!r}")
    if not 0.0 <= difficulty <= 1.0:
        raise SceneError(f"difficulty must lie in [0, 1], got {difficulty}")
    # Seed streams are separated by family and split so that layouts never coincide by accident.
    rng = np.random.default_rng([int(seed), FAMILIES.index(family), SPLITS.index(split), SCENE_VERSION])
    kinds = FAMILY_COMPONENTS[family]
    if split == "unseen" and len(kinds) > 1:
        kinds = tuple(reversed(kinds))
    multi = len(kinds) > 1
    yaw = _band(rng, split, (0.0, math.radians(10)), (math.radians(10), math.radians(20)), signed=True)
    heading = np.array([math.cos(yaw), math.sin(yaw)])
    lateral = np.array([-heading[1], heading[0]])
    s = _band(rng, split, (1.0, 1.4), (1.4, 1.8))
    y0 = _band(rng, split, (0.0, 0.1), (0.1, 0.2), signed=True)
    comps = []
    for i, kind in enumerate(kinds):
        if i:
            s += _band(rng, split, (1.3, 1.6), (1.6, 1.9))
        c = heading * s + lateral * y0
        comps.append(Component(kind, (float(c[0]), float(c[1])), yaw, _component_params(kind, rng, split, difficulty, multi)))
    s += _band(rng, split, (1.0, 1.4), (1.4, 1.8))
    t = heading * s + lateral * float(rng.uniform(-0.3, 0.3))
    return SceneRecord(family, split, int(seed), float(difficulty), tuple(comps), (float(t[0]), float(t[1]), 0.0))
