"""The depth camera's geometry, defined once: what the simulator renders and what real depth is
reprojected into, so that "the same wire format" also means the same rays.

:class:`Pinhole` uses the ROS / OpenCV conventions of ``sensor_msgs/CameraInfo``: the optical frame
has x right, y down, z forward; pixel ``(u, v)`` (column, row) has its centre at integer
coordinates, so an image centred on the axis has ``cx = (width - 1) / 2``. Depth images hold
z-depth (distance along the optical axis), which a change of intrinsics alone leaves unchanged.

:func:`reproject_depth` maps a depth image taken through one pinhole (a real D435's 106x60, say)
into another with the same optical centre and axes (the dataset's 64x64 at 90 degrees): each
target pixel's ray is followed into the source image and its depth interpolated there. Target
pixels whose ray leaves the source's field of view, or falls between source pixels that disagree
(a depth edge: no honest value lies between two surfaces), are invalid (0), like the sensor's own
holes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from dwmp_data.errors import UsageError


@dataclass(frozen=True)
class Pinhole:
    """Image size and intrinsics in pixels (ROS ``CameraInfo.k`` without distortion)."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    def __post_init__(self):
        if self.width < 1 or self.height < 1:
            raise UsageError(f"camera image must be at least 1x1, got {self.width}x{self.height}")
        if not (self.fx > 0 and self.fy > 0 and math.isfinite(self.fx) and math.isfinite(self.fy)):
            raise UsageError(f"camera focal lengths must be positive and finite, got fx={self.fx}, fy={self.fy}")
        if not (math.isfinite(self.cx) and math.isfinite(self.cy)):
            raise UsageError(f"camera principal point must be finite, got ({self.cx}, {self.cy})")

    @classmethod
    def centred(cls, width: int, height: int, hfov_deg: float, vfov_deg: float | None = None) -> Pinhole:
        """A camera looking through the image centre; ``vfov_deg`` None: square pixels."""
        fx = width / 2 / math.tan(math.radians(hfov_deg) / 2)
        fy = fx if vfov_deg is None else height / 2 / math.tan(math.radians(vfov_deg) / 2)
        return cls(width, height, fx, fy, (width - 1) / 2, (height - 1) / 2)

    @classmethod
    def from_k(cls, width: int, height: int, k) -> Pinhole:
        """From a row-major 3x3 camera matrix (``CameraInfo.k``)."""
        k = np.asarray(k, np.float64).reshape(3, 3)
        return cls(int(width), int(height), float(k[0, 0]), float(k[1, 1]), float(k[0, 2]), float(k[1, 2]))

    @property
    def k(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def fov_deg(self) -> tuple[float, float]:
        """Horizontal and vertical field of view (through the pixel edges)."""
        return (
            math.degrees(math.atan((self.cx + 0.5) / self.fx) + math.atan((self.width - 0.5 - self.cx) / self.fx)),
            math.degrees(math.atan((self.cy + 0.5) / self.fy) + math.atan((self.height - 0.5 - self.cy) / self.fy)),
        )

    def rays(self) -> np.ndarray:
        """(height * width, 3) optical-frame directions through the pixel centres, row-major, z = 1:
        z-depth d of pixel i is the point d * rays[i]."""
        u, v = np.meshgrid(np.arange(self.width, dtype=np.float64), np.arange(self.height, dtype=np.float64))
        return np.stack([(u - self.cx) / self.fx, (v - self.cy) / self.fy, np.ones_like(u)], -1).reshape(-1, 3)

    def project(self, rays: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pixel coordinates (u, v) of optical-frame directions (..., 3) with z > 0."""
        return self.fx * rays[..., 0] / rays[..., 2] + self.cx, self.fy * rays[..., 1] / rays[..., 2] + self.cy


#: The source pixels around a target ray are taken for one surface when their inverse depths are
#: affine (a plane's inverse depth is affine in the pixel coordinates, so bilinear interpolation
#: of it is exact there) to within PLANE_TOL of their mean, and span less than SPAN of it (an edge
#: along a pixel row is affine too: two corners per surface). SPAN also passes a stereo sensor's
#: noise (~1-2 % at 2 m). What neither catches is a crease between two planes (a wall's foot):
#: depth peaks there between the samples and interpolation cuts the peak, by up to ~12 mm at 2 m
#: between the D435's 106x60 and the dataset's 64x64 (tests/test_camera.py).
PLANE_TOL, SPAN = 0.005, 0.05


def reproject_depth(depth_mm: np.ndarray, src: Pinhole, dst: Pinhole) -> np.ndarray:
    """uint16 millimetre depth (..., src.height, src.width) seen through ``src`` -> the same scene
    through ``dst`` (same optical centre and axes): inverse depth interpolated bilinearly within a
    surface; 0 where the target ray leaves the source image, lands next to an invalid (0) source
    pixel or straddles a depth edge."""
    assert depth_mm.dtype == np.uint16 and depth_mm.shape[-2:] == (src.height, src.width), (depth_mm.shape, src)
    lead = depth_mm.shape[:-2]
    img = depth_mm.reshape(-1, src.height, src.width).astype(np.float64)
    u, v = src.project(dst.rays())
    inside = (u >= 0) & (u <= src.width - 1) & (v >= 0) & (v <= src.height - 1)
    u0 = np.clip(np.floor(u), 0, max(src.width - 2, 0)).astype(np.int64)
    v0 = np.clip(np.floor(v), 0, max(src.height - 2, 0)).astype(np.int64)
    du, dv = np.clip(u - u0, 0.0, 1.0), np.clip(v - v0, 0.0, 1.0)
    u1, v1 = np.minimum(u0 + 1, src.width - 1), np.minimum(v0 + 1, src.height - 1)
    corners = np.stack([img[:, v0, u0], img[:, v0, u1], img[:, v1, u0], img[:, v1, u1]], -1)  # (N, HW, 4)
    weights = np.stack([(1 - du) * (1 - dv), du * (1 - dv), (1 - du) * dv, du * dv], -1)  # (HW, 4)
    used = weights > 1e-9  # a corner with no weight (a ray through a pixel row or column) cannot spoil it
    valid = np.where(used, corners > 0, True).all(-1)
    with np.errstate(divide="ignore"):
        inv = np.where(corners > 0, 1.0 / corners, 0.0)
    mean = np.maximum((inv * used).sum(-1) / used.sum(-1), 1e-12)
    lo = np.where(used, inv, np.inf).min(-1)
    hi = np.where(used, inv, -np.inf).max(-1)
    cross = np.abs(inv[..., 0] + inv[..., 3] - inv[..., 1] - inv[..., 2])  # 0 for a plane
    cross = np.where(used.all(-1), cross, 0.0)  # fewer than 4 corners: a line, affine by itself
    one_surface = (cross <= PLANE_TOL * mean) & (hi - lo <= SPAN * mean)
    ok = inside & valid & one_surface
    inv_out = (inv * weights).sum(-1)
    with np.errstate(divide="ignore"):
        out = np.where(ok, np.rint(1.0 / np.where(ok, inv_out, 1.0)), 0.0)
    return out.astype(np.uint16).reshape(*lead, dst.height, dst.width)
