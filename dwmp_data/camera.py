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

import functools
import math
import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

from dwmp_data.errors import UsageError
from dwmp_data.spec import DEPTH_FAR

FAR_MM = int(round(DEPTH_FAR * 1000))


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


#: How a target ray's depth is taken from the four source pixels around it. Inverse depth is affine
#: in the pixel coordinates on a plane, so bilinear interpolation of it is exact there; on a curved
#: surface (a cylinder bar), across a crease (a wall's foot, where depth peaks between samples) or
#: a depth edge it is not, and its error is bounded by the second differences of inverse depth
#: along the rows and columns through those pixels (:func:`_kink_error`). A ray whose bound
#: exceeds ERR_MM is invalid (0), as a sensor's own holes; so is one whose corners spread more than
#: SPAN of their inverse depth (a surface seen edge-on). Sensor noise also makes second
#: differences: the part of each within NOISE_K sigmas of the image's own noise does not count. A
#: stereo sensor's noise grows with depth (relative noise s * z); s is estimated per image from the
#: median second difference (planes give 0, noise a half-normal).
ERR_MM, SPAN, NOISE_K = 4.0, 0.05, 4.0
BLIND = 1e9  # a second difference that cannot be read: larger than any bound allows
_SQRT6 = math.sqrt(6.0)  # a second difference of three independent samples has sqrt(6) sigmas


def _second_differences(inv: np.ndarray, axis: int) -> np.ndarray:
    """(inv[i-1] - 2 inv[i] + inv[i+1]) / inv[i] along ``axis`` of (N, H, W) inverse depth (0: a
    hole, -1: far-clipped); NaN where it cannot be taken (an image border, a hole among the three),
    BLIND where a surface meets the far clip (no curve can be read there)."""
    # slices along ``axis`` in place (a moved axis makes every pass strided: 2x slower)
    n = inv.shape[axis]
    cut = lambda a, b: (slice(None),) * axis + (slice(a, b),)
    three = lambda a: (a[cut(0, n - 2)], a[cut(1, n - 1)], a[cut(2, n)])  # i-1, i, i+1
    (lo, mid, hi), (p0, p1, p2), (n0, n1, n2) = three(inv), three(inv > 0), three(inv < 0)
    ok = p0 & p1 & p2
    mixed = (n0 | n1 | n2) & (p0 | p1 | p2)
    d = np.full(inv.shape, np.nan, dtype=inv.dtype)
    with np.errstate(divide="ignore", invalid="ignore"):
        blind, nan = np.asarray(BLIND, inv.dtype), np.asarray(np.nan, inv.dtype)  # no float64 pass
        d[cut(1, n - 1)] = np.where(ok, (lo - 2 * mid + hi) / mid, np.where(mixed, blind, nan))
    return d


def _kink_error(a: np.ndarray, b: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Bound on linear interpolation's relative error at ``t`` in [0, 1] between two samples whose
    (signed) second differences are ``a`` and ``b``. A kink of size k at s between them gives a =
    k (1 - s), b = k s (one sign) and an error k min(t (1 - s), s (1 - t)) <= min(a b / k, k t,
    k (1 - t)); a smooth curve (a = b) is bounded 4x over. A step of size h between them gives a = h,
    b = -h (opposite signs) and an error up to h. One bent, the other not: the kink lies on a
    sample, and the segment between them is straight."""
    step = a * b < 0
    a, b = np.abs(a), np.abs(b)
    k = a + b
    kink = np.minimum(a * b / np.maximum(k, 1e-30), k * np.minimum(t, 1 - t))
    return np.where(step, np.maximum(a, b), kink)


def depth_noise_scale(depth_mm: np.ndarray, far_mm: int = FAR_MM) -> np.ndarray:
    """Per image of (N, H, W) millimetres, the relative depth noise per metre ``s`` (noise = s * z):
    from the median second difference along rows, which planes leave at 0 and noise makes half-normal."""
    img = depth_mm.astype(np.float32)
    surf = (img > 0) & (img < far_mm)
    with np.errstate(divide="ignore"):
        return _noise_scale(_second_differences(np.where(surf, 1 / img, 0), 2), img)


def _noise_scale(d2_rows: np.ndarray, img: np.ndarray) -> np.ndarray:
    n = len(img)
    taken = np.isfinite(d2_rows) & (d2_rows < BLIND)
    r = np.where(taken, np.abs(d2_rows) / np.maximum(img * np.float32(1e-3), np.float32(1e-3)), np.inf).reshape(n, -1)
    r.sort(axis=1)  # one vectorised sort instead of a median per image; unreadable ones (inf) last
    k = taken.reshape(n, -1).sum(1)
    med = r[np.arange(n), np.maximum(k - 1, 0) // 2]
    return np.where(k > 0, med / (0.6745 * _SQRT6), 0.0)


@functools.lru_cache(maxsize=8)
def _footprint(src: Pinhole, dst: Pinhole):
    """Per target pixel: inside the source view, the four source pixels (flat indices) around its
    ray and its fractional position (du, dv) between them. A corner that carries no weight (a ray
    through a pixel column or row) repeats its neighbour, so it cannot spoil the result."""
    u, v = src.project(dst.rays())
    inside = (u >= 0) & (u <= src.width - 1) & (v >= 0) & (v <= src.height - 1)
    u0 = np.clip(np.floor(u), 0, max(src.width - 2, 0)).astype(np.int64)
    v0 = np.clip(np.floor(v), 0, max(src.height - 2, 0)).astype(np.int64)
    du, dv = np.clip(u - u0, 0.0, 1.0), np.clip(v - v0, 0.0, 1.0)
    u1 = np.where(du > 1e-9, np.minimum(u0 + 1, src.width - 1), u0)
    v1 = np.where(dv > 1e-9, np.minimum(v0 + 1, src.height - 1), v0)
    u0, v0 = np.where(du < 1 - 1e-9, u0, u1), np.where(dv < 1 - 1e-9, v0, v1)
    w = src.width
    corners = (v0 * w + u0, v0 * w + u1, v1 * w + u0, v1 * w + u1)
    return inside, corners, du, dv


#: Images reprojected at once: the working arrays of a batch stay in the CPU's cache (a whole log
#: at once is 3x slower per image).
BATCH = 16


def reproject_depth(depth_mm: np.ndarray, src: Pinhole, dst: Pinhole, far_mm: int = FAR_MM) -> np.ndarray:
    """uint16 millimetre depth (..., src.height, src.width) seen through ``src`` -> the same scene
    through ``dst`` (same optical centre and axes): inverse depth interpolated bilinearly where that
    is within ERR_MM; 0 where the target ray leaves the source image, lands next to an invalid (0)
    source pixel, or falls across an edge or a crease. Far-clipped pixels (``far_mm``: nothing in
    range) give the far clip between them; next to a surface (where it leaves the range is unknown)
    nothing, unless the sensor's noise exceeds the corners' spread anyway."""
    assert depth_mm.dtype == np.uint16 and depth_mm.shape[-2:] == (src.height, src.width), (depth_mm.shape, src)
    if src == dst:
        return depth_mm.copy()
    lead = depth_mm.shape[:-2]
    flat = depth_mm.reshape(-1, src.height, src.width)
    batches = [flat[i : i + BATCH] for i in range(0, max(len(flat), 1), BATCH)]
    if len(batches) > 1 and (os.cpu_count() or 1) > 1:  # numpy releases the GIL in its loops
        with ThreadPoolExecutor(min(len(batches), os.cpu_count() or 1)) as pool:
            out = list(pool.map(lambda b: _reproject(b, src, dst, far_mm), batches))
    else:
        out = [_reproject(b, src, dst, far_mm) for b in batches]
    return np.concatenate(out).reshape(*lead, dst.height, dst.width)


def _reproject(depth_mm: np.ndarray, src: Pinhole, dst: Pinhole, far_mm: int) -> np.ndarray:
    img = depth_mm.astype(np.float32)  # 1e-7 relative: ample for millimetres
    n = len(img)
    surf_img = (img > 0) & (img < far_mm)
    with np.errstate(divide="ignore"):
        inv_img = np.where(surf_img, np.float32(1) / img, np.where(img > 0, np.float32(-1), np.float32(0)))
    d2_v, d2_u = _second_differences(inv_img, 1), _second_differences(inv_img, 2)
    # second differences beyond NOISE_K sigmas of this image's noise at each pixel's depth
    rel_noise = _noise_scale(d2_u, img).astype(np.float32)[:, None, None] * img * np.float32(1e-3)  # sigma / z
    noise = np.float32(NOISE_K * _SQRT6) * rel_noise
    # a hole or the border among the three: nothing to check (holes are not grown)
    shrink = lambda d: np.nan_to_num(np.sign(d) * np.maximum(np.abs(d) - noise, 0)).reshape(n, -1)
    bend_v, bend_u = shrink(d2_v), shrink(d2_u)  # along each column, along each row

    inside, idx, du, dv = _footprint(src, dst)
    du, dv = du.astype(np.float32), dv.astype(np.float32)
    flat = img.reshape(n, -1)
    c = [flat[:, i] for i in idx]  # corners (v0, u0), (v0, u1), (v1, u0), (v1, u1): (N, HW) each
    with np.errstate(divide="ignore"):
        inv = [np.where(x > 0, np.float32(1) / x, np.float32(0)) for x in c]
    lo_mm, hi_mm = (
        np.minimum(np.minimum(c[0], c[1]), np.minimum(c[2], c[3])),
        np.maximum(np.maximum(c[0], c[1]), np.maximum(c[2], c[3])),
    )
    valid = lo_mm > 0
    all_far = lo_mm >= far_mm
    on_surface = hi_mm < far_mm
    lo, hi = (
        np.minimum(np.minimum(inv[0], inv[1]), np.minimum(inv[2], inv[3])),
        np.maximum(np.maximum(inv[0], inv[1]), np.maximum(inv[2], inv[3])),
    )
    inv_out = ((1 - du) * inv[0] + du * inv[1]) * (1 - dv) + ((1 - du) * inv[2] + du * inv[3]) * dv
    bv, bu = [bend_v[:, i] for i in idx], [bend_u[:, i] for i in idx]
    bound = np.maximum(_kink_error(bv[0], bv[2], dv), _kink_error(bv[1], bv[3], dv))
    bound += np.maximum(_kink_error(bu[0], bu[1], du), _kink_error(bu[2], bu[3], du))
    with np.errstate(divide="ignore"):
        depth = 1.0 / np.where(valid, inv_out, 1.0)
    rn = rel_noise.reshape(n, -1)
    allow = np.float32(NOISE_K) * np.maximum(np.maximum(rn[:, idx[0]], rn[:, idx[1]]), np.maximum(rn[:, idx[2]], rn[:, idx[3]]))
    # allow: the spread the sensor's own noise puts between the corners
    edge_on = hi - lo > (SPAN + allow) * (inv[0] + inv[1] + inv[2] + inv[3]) / 4
    # between a surface and the far clip the surface's exit from the range is unknown: the corners'
    # spread bounds the error, accepted where the noise is larger anyway
    mixed_ok = ~on_surface & (hi_mm - lo_mm <= ERR_MM + allow * depth)
    ok = inside & valid & ~edge_on & (all_far | mixed_ok | (on_surface & (bound * depth <= ERR_MM)))
    out = np.where(ok, np.minimum(np.rint(depth), far_mm), 0.0)
    return out.astype(np.uint16).reshape(n, dst.height, dst.width)
