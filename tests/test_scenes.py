import math

import numpy as np
import pytest

from dwmp_data.sim.scenes import FAMILIES, SceneError, SceneRecord, make_scene, parse_families
from dwmp_data.spec import MAX_PRIMITIVES


@pytest.mark.parametrize("family", FAMILIES)
def test_scene_is_a_deterministic_function_of_its_arguments(family):
    a, b = make_scene(family, "seen", 7), make_scene(family, "seen", 7)
    assert a == b and a.to_json() == b.to_json()
    assert make_scene(family, "seen", 8) != a
    assert SceneRecord.from_json(a.to_json()) == a
    assert a.primitive_table().shape == (MAX_PRIMITIVES, 9)


def test_component_counts_and_target_beyond_obstacles():
    expected = {"ceil": 1, "bar": 1, "narrow": 2, "mbar": 3, "mceilbar": 4}
    for fam, n in expected.items():
        for seed in range(5):
            s = make_scene(fam, "seen", seed)
            assert len(s.primitives) == n
            last = s.components[-1]
            beyond = float(last.normal @ (np.asarray(s.target[:2]) - np.asarray(last.center)))
            assert beyond > 0.9


def _features(s: SceneRecord):
    c0 = s.components[0]
    return abs(c0.yaw), float(np.hypot(*c0.center)), [c.kind for c in s.components]


def test_seen_and_unseen_layouts_are_disjoint():
    for fam in FAMILIES:
        seen = [_features(make_scene(fam, "seen", i)) for i in range(200)]
        unseen = [_features(make_scene(fam, "unseen", i)) for i in range(200)]
        assert max(y for y, _, _ in seen) <= math.radians(10) <= min(y for y, _, _ in unseen)
        if fam in ("mbar", "mceilbar"):
            assert {tuple(k) for _, _, k in seen}.isdisjoint({tuple(k) for _, _, k in unseen})


def test_difficulty_moves_obstacles_toward_hard():
    easy, hard = make_scene("ceil", "seen", 0, 0.0), make_scene("ceil", "seen", 0, 1.0)
    assert hard.components[0].params["underside"] < easy.components[0].params["underside"]
    slit_e = make_scene("narrow", "seen", 0, 0.0).components[0].params["slit"]
    slit_h = make_scene("narrow", "seen", 0, 1.0).components[0].params["slit"]
    assert 0.25 <= slit_h < slit_e
    bar_h = make_scene("bar", "seen", 0, 1.0).components[0].params
    assert bar_h["axis_z"] + bar_h["radius"] == pytest.approx(0.18)


def test_bad_arguments_are_clear_errors():
    with pytest.raises(SceneError, match="unknown scene family"):
        parse_families("ceil,stairs")
    with pytest.raises(SceneError, match="unknown split"):
        make_scene("ceil", "test", 0)
    with pytest.raises(SceneError, match="non-negative"):
        make_scene("ceil", "seen", -3)
    with pytest.raises(SceneError, match="difficulty"):
        make_scene("ceil", "seen", 0, 1.5)
    bad = make_scene("ceil", "seen", 0).to_dict() | {"version": 99}
    with pytest.raises(SceneError, match="version"):
        SceneRecord.from_dict(bad)
