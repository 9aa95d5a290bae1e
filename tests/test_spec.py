import numpy as np
import pytest

from dwmp_data.sim.robot import policy_gains, policy_metadata
from dwmp_data.spec import ACTION, DEFAULT_JOINT_POS, JOINT_NAMES, PRIVILEGED, STATE, TARGET


def test_layout_sizes_and_names():
    assert STATE.size == 29 * 3 + 3 * 3 + 4 == len(STATE.names)
    assert ACTION.size == 29 and TARGET.size == 3
    assert PRIVILEGED.size == 3 + 4 + 3 + 6 * 9
    assert len(set(STATE.names)) == STATE.size


def test_pack_get_roundtrip_and_errors():
    parts = {b.name: np.arange(b.size) + i * 100 for i, b in enumerate(STATE.blocks)}
    vec = STATE.pack(**parts)
    for name, v in parts.items():
        np.testing.assert_array_equal(STATE.get(vec, name), v)
    with pytest.raises(ValueError, match="missing blocks"):
        STATE.pack(joint_pos=np.zeros(29))
    with pytest.raises(ValueError, match="wrong block sizes"):
        STATE.pack(**dict(parts, gravity_b=np.zeros(2)))
    with pytest.raises(AssertionError):
        STATE.get(np.zeros(5), "joint_pos")


def test_joint_order_and_gains_match_the_walking_policy(g1_assets):
    for name in ("fastsac", "ppo"):
        meta = policy_metadata(name)
        assert tuple(meta["dof_names"]) == JOINT_NAMES
        g = policy_gains(name)
        assert g.kp.shape == g.kd.shape == (29,) and np.all(g.kp > 0)
    assert DEFAULT_JOINT_POS[JOINT_NAMES.index("left_knee_joint")] == pytest.approx(0.669)
