"""The head depth camera: one ray per pixel with ``mj_multiRay`` (no GL needed), plus a noise model.

Depth is z-depth in metres (distance along the optical axis, as a real D435 reports), clipped to
``far``; rays that hit nothing read ``far``. Rays are cast against a static model that holds
only the floor and the obstacles, so the robot never sees itself. Noise mimics a stereo sensor: Gaussian noise growing with z²,
dropout holes (single pixels and small blobs, read as 0 = invalid) and an optional one-frame
latency. The camera renders at ``rate_hz`` and the frame is held between updates.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from dwmp_data.camera import Pinhole
from dwmp_data.errors import UsageError
from dwmp_data.sim.robot import WORLD_GROUP
from dwmp_data.spec import CONTROL_HZ, DEPTH_FAR, DEPTH_SHAPE


@dataclass(frozen=True)
class DepthNoise:
    enabled: bool = True
    sigma: float = 0.005  # m, at 1 m; scales with z^2 like stereo depth
    pixel_dropout: float = 0.01
    holes_per_frame: float = 1.0  # Poisson mean of small rectangular holes
    max_hole: int = 6  # px
    latency_frames: int = 0  # 0 or 1: the policy sees the previous camera frame


@dataclass(frozen=True)
class DepthConfig:
    height: int = DEPTH_SHAPE[0]
    width: int = DEPTH_SHAPE[1]
    fov_deg: float = 90.0  # horizontal and vertical (square pixels for a square image)
    far: float = DEPTH_FAR
    rate_hz: float = 10.0
    noise: DepthNoise = DepthNoise()
    #: Explicit intrinsics (e.g. a real D435's, to render what it would see); None: ``fov_deg``
    #: through the image centre. Its size must be (width, height).
    intrinsics: Pinhole | None = None

    def __post_init__(self):
        if self.height < 4 or self.width < 4:
            raise UsageError(f"depth image must be at least 4x4, got {self.height}x{self.width}")
        if not 10.0 <= self.fov_deg < 170.0:
            raise UsageError(f"fov_deg must be in [10, 170), got {self.fov_deg}")
        if CONTROL_HZ % self.rate_hz:
            raise UsageError(f"depth rate {self.rate_hz} Hz must divide the {CONTROL_HZ} Hz control rate")
        if self.intrinsics is not None and (self.intrinsics.width, self.intrinsics.height) != (self.width, self.height):
            raise UsageError(
                f"intrinsics are for {self.intrinsics.width}x{self.intrinsics.height}, the image is {self.width}x{self.height}"
            )

    @property
    def camera(self) -> Pinhole:
        """The camera this config renders (see dwmp_data.camera)."""
        if self.intrinsics is not None:
            return self.intrinsics
        return Pinhole.centred(self.width, self.height, self.fov_deg, self.fov_deg)

    @property
    def every(self) -> int:
        """Control steps between camera frames."""
        return int(CONTROL_HZ // self.rate_hz)

    @property
    def focal_px(self) -> tuple[float, float]:
        """Pinhole focal lengths (fx, fy) in pixels."""
        return self.camera.fx, self.camera.fy


class DepthCamera:
    """Ray-cast depth against the static ``world`` model (floor + obstacles, see
    ``robot.build_world_model``) from the pose of camera ``cam_id`` in the simulation."""

    def __init__(self, world: mujoco.MjModel, cam_id: int, cfg: DepthConfig):
        self.world, self.cam_id, self.cfg = world, cam_id, cfg
        self._world_data = mujoco.MjData(world)
        mujoco.mj_forward(world, self._world_data)
        # Camera-frame directions with unit z-component: mj_multiRay returns distances in units
        # of |vec|, so along these it returns z-depth directly.
        self._dirs_cam = pixel_rays(cfg)
        self._vec = np.empty(self._dirs_cam.size)
        self._dist = np.empty(len(self._dirs_cam))
        self._geom = np.empty(len(self._dirs_cam), dtype=np.int32)
        self._groups = np.zeros(6, dtype=np.uint8)
        self._groups[WORLD_GROUP] = 1
        self._cutoff = cfg.far * float(np.linalg.norm(self._dirs_cam, axis=1).max())

    def render(self, d: mujoco.MjData) -> np.ndarray:
        """Clean z-depth (H, W) float32 in metres, from the camera pose in simulation data ``d``."""
        xmat = d.cam_xmat[self.cam_id].reshape(3, 3)
        np.matmul(self._dirs_cam, xmat.T, out=self._vec.reshape(-1, 3))
        mujoco.mj_multiRay(
            self.world,
            self._world_data,
            d.cam_xpos[self.cam_id],
            self._vec,
            self._groups,
            1,
            -1,
            self._geom,
            self._dist,
            None,
            len(self._dist),
            self._cutoff,
        )
        depth = np.where(self._geom >= 0, self._dist, self.cfg.far)
        return np.minimum(depth, self.cfg.far).astype(np.float32).reshape(self.cfg.height, self.cfg.width)

    def last_hits(self) -> np.ndarray:
        """(H, W) id in the world model of the geom each pixel's ray hit in the last :meth:`render`
        (-1: none within range): which obstacle is in view, for benchmarks."""
        return self._geom.reshape(self.cfg.height, self.cfg.width).copy()

    def pixel_rays(self) -> np.ndarray:
        """(H*W, 3) camera-frame directions with z = -1, for back-projecting depth to points."""
        return self._dirs_cam.copy()


def pixel_rays(cfg: DepthConfig) -> np.ndarray:
    """(H*W, 3) directions through the pixel centres in the MuJoCo camera frame (x right, y up,
    looking along -z; row 0 is the top of the image), scaled to z = -1: z-depth d maps pixel i to
    d * ray i. The optical frame of :meth:`Pinhole.rays` with y and z flipped."""
    return cfg.camera.rays() * np.array([1.0, -1.0, -1.0])


def apply_noise(depth: np.ndarray, noise: DepthNoise, far: float, rng: np.random.Generator) -> np.ndarray:
    """Sensor noise on a clean frame: Gaussian ~ z², pixel dropout and hole blobs (0 = invalid)."""
    if not noise.enabled:
        return depth
    out = depth + rng.standard_normal(depth.shape, dtype=np.float32) * (np.float32(noise.sigma) * depth * depth)
    out = np.clip(out, 0.0, far)
    out[rng.random(depth.shape, dtype=np.float32) < noise.pixel_dropout] = 0.0
    h, w = depth.shape
    for _ in range(rng.poisson(noise.holes_per_frame)):
        hh, ww = rng.integers(1, noise.max_hole + 1, size=2)
        r, c = rng.integers(0, h), rng.integers(0, w)
        out[r : r + hh, c : c + ww] = 0.0
    return out.astype(np.float32)
