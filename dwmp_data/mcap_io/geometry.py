"""Vectorised quaternion helpers for the MCAP bridge (dwmp convention: unit quaternions w, x, y, z).

ROS messages order quaternions x, y, z, w; the converters in this package reorder at the message
boundary so everything in between uses the wire format's ``base_quat_w`` order.
"""

from __future__ import annotations

import numpy as np

GRAVITY_W = np.array([0.0, 0.0, -1.0])


def normalize(q: np.ndarray) -> np.ndarray:
    q = np.asarray(q, np.float64)
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    return q / np.where(n > 0, n, 1.0)


def to_matrix(q: np.ndarray) -> np.ndarray:
    """(..., 4) wxyz -> (..., 3, 3) rotation matrices (body -> world)."""
    w, x, y, z = np.moveaxis(normalize(q), -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def to_body(q: np.ndarray, v_world: np.ndarray) -> np.ndarray:
    """Rᵀ v: a world-frame vector expressed in the body frame of orientation ``q``."""
    return np.einsum("...ji,...j->...i", to_matrix(q), np.broadcast_to(v_world, np.shape(q)[:-1] + (3,)))


def gravity_in_body(q: np.ndarray) -> np.ndarray:
    """The wire format's ``gravity_b``: Rᵀ (0, 0, -1)."""
    return to_body(q, GRAVITY_W)


def yaw(q: np.ndarray) -> np.ndarray:
    w, x, y, z = np.moveaxis(np.asarray(q, np.float64), -1, 0)
    return np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def from_axis_angle(axis, angle) -> np.ndarray:
    axis = np.asarray(axis, np.float64)
    half = np.asarray(angle, np.float64)[..., None] / 2
    return np.concatenate([np.cos(half), np.sin(half) * axis / np.linalg.norm(axis)], -1)


def multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product a ⊗ b (apply b first, then a)."""
    aw, ax, ay, az = np.moveaxis(np.asarray(a, np.float64), -1, 0)
    bw, bx, by, bz = np.moveaxis(np.asarray(b, np.float64), -1, 0)
    return np.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        -1,
    )


def slerp(q0: np.ndarray, q1: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Spherical interpolation per row, along the shorter arc (q and -q are the same rotation).
    At w = 0 or 1 the sample itself comes back unchanged (not renormalised)."""
    a0, a1 = np.asarray(q0, np.float64), np.asarray(q1, np.float64)
    q0, q1 = normalize(a0), normalize(a1)
    w = np.asarray(w, np.float64)[..., None]
    dot = np.sum(q0 * q1, -1, keepdims=True)
    q1 = np.where(dot < 0, -q1, q1)
    dot = np.clip(np.abs(dot), 0.0, 1.0)
    theta = np.arccos(dot)
    sin = np.sin(theta)
    close = sin < 1e-9  # nearly equal: linear interpolation is exact to rounding
    safe = np.where(close, 1.0, sin)
    a = np.where(close, 1 - w, np.sin((1 - w) * theta) / safe)
    b = np.where(close, w, np.sin(w * theta) / safe)
    out = normalize(a * q0 + b * q1)
    return np.where(w == 0, a0, np.where(w == 1, a1, out))
