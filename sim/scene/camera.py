"""Pinhole cameras: intrinsics, viewpoint sampling around the clutter, projection helpers.

Conventions (as in BOP / OpenCV): camera frame x right, y down, z forward; poses are
``T_world_cam`` (camera frame -> world); pixel ``(u, v)`` = (column, row) with the centre of
pixel ``(0, 0)`` at ``(0, 0)``.  OpenGL cameras (pyrender) look down -z with y up: convert with
:func:`opencv_to_opengl`.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from rede.core.errors import UserError


class CameraConfigError(UserError):
    """A camera configuration value is out of range; the message names it."""


@dataclass(frozen=True)
class CameraIntrinsics:
    """Pinhole intrinsics in pixels; defaults: the YCB-Video camera (640x480)."""
    fx: float = 1066.778
    fy: float = 1067.487
    cx: float = 312.9869
    cy: float = 241.3109
    width: int = 640
    height: int = 480

    @property
    def K(self) -> np.ndarray:
        """(3, 3) float64 camera matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def scaled(self, width: int, height: int) -> "CameraIntrinsics":
        """The same field of view at another image size (pixel centres at integer coordinates:
        ``c' = (c + 0.5) * s - 0.5``)."""
        sx, sy = width / self.width, height / self.height
        return CameraIntrinsics(self.fx * sx, self.fy * sy, (self.cx + 0.5) * sx - 0.5,
                                (self.cy + 0.5) * sy - 0.5, int(width), int(height))

    @classmethod
    def from_K(cls, K: np.ndarray, width: int, height: int) -> "CameraIntrinsics":
        """From a (3, 3) camera matrix (skew ignored) and an image size."""
        K = np.asarray(K, float)
        return cls(float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]),
                   int(width), int(height))

    def with_overrides(self, **values) -> "CameraIntrinsics":
        """A copy with the given non-``None`` fields replaced (fx, fy, cx, cy, width, height)."""
        return replace(self, **{k: v for k, v in values.items() if v is not None})


@dataclass
class CameraConfig:
    """Where viewpoints are sampled: a spherical shell around the clutter's centre."""
    distance_range: tuple[float, float] = field(
        default=(0.6, 1.1), metadata={"help": "camera-to-target distance range, metres"})
    elevation_range: tuple[float, float] = field(
        default=(35.0, 85.0), metadata={"help": "elevation above the support plane, degrees "
                                                "(90 = looking straight down)"})
    azimuth_range: tuple[float, float] = field(
        default=(0.0, 360.0), metadata={"help": "azimuth about the world z axis, degrees"})
    lookat_jitter: float = field(
        default=0.03, metadata={"help": "std of the look-at point around the target, metres"})
    roll_jitter: float = field(
        default=10.0, metadata={"help": "std of the in-plane rotation about the optical axis, "
                                        "degrees"})

    def __post_init__(self):
        for name in ("distance_range", "elevation_range", "azimuth_range"):
            lo, hi = getattr(self, name)
            if not lo <= hi:
                raise CameraConfigError(f"CameraConfig.{name}: expected min <= max, got "
                                        f"{(lo, hi)}")
        if self.distance_range[0] <= 0:
            raise CameraConfigError(f"CameraConfig.distance_range must be positive, got "
                                    f"{self.distance_range}")
        if not -90 <= self.elevation_range[0] <= self.elevation_range[1] <= 90:
            raise CameraConfigError(f"CameraConfig.elevation_range must lie in [-90, 90] "
                                    f"degrees, got {self.elevation_range}")
        if self.lookat_jitter < 0 or self.roll_jitter < 0:
            raise CameraConfigError("CameraConfig.lookat_jitter and roll_jitter must be >= 0")


def _normalize(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray = (0.0, 0.0, 1.0)) -> np.ndarray:
    """OpenCV camera poses at ``eye`` looking at ``target`` with image "up" towards ``up``.

    eye, target: (..., 3) world points (broadcast); up: (3,) world direction.
    Returns (..., 4, 4) float64 ``T_world_cam`` (z towards the target, y down).  Where the
    view direction is parallel to ``up`` another up vector is used.
    """
    eye, target = np.broadcast_arrays(np.asarray(eye, float), np.asarray(target, float))
    up = np.broadcast_to(np.asarray(up, float), eye.shape)
    z = _normalize(target - eye)
    x = np.cross(z, up)
    degenerate = np.linalg.norm(x, axis=-1) < 1e-9 * np.linalg.norm(up, axis=-1)
    if np.any(degenerate):
        alt = np.where(np.abs(z[..., :1]) < 0.9, [1.0, 0.0, 0.0], [0.0, 1.0, 0.0])
        x = np.where(degenerate[..., None], np.cross(z, alt), x)
    x = _normalize(x)
    y = np.cross(z, x)
    T = np.zeros(eye.shape[:-1] + (4, 4))
    T[..., :3, 0], T[..., :3, 1], T[..., :3, 2], T[..., :3, 3] = x, y, z, eye
    T[..., 3, 3] = 1.0
    return T


def sample_camera_poses(rng: np.random.Generator, n: int, target: np.ndarray,
                        cfg: CameraConfig | None = None) -> np.ndarray:
    """``n`` viewpoints on a spherical shell around ``target`` (3,), looking at it.

    Distance, elevation (above the world xy plane) and azimuth are uniform in their ranges
    (elevation uniform in sin, i.e. uniform over the sphere's area); the look-at point is
    jittered by an isotropic Gaussian and the image rolled about the optical axis.
    Returns (n, 4, 4) float64 ``T_world_cam`` (OpenCV convention).
    """
    cfg = cfg or CameraConfig()
    target = np.asarray(target, float).reshape(3)
    dist = rng.uniform(*cfg.distance_range, size=n)
    s_lo, s_hi = np.sin(np.deg2rad(cfg.elevation_range))
    elev = np.arcsin(rng.uniform(s_lo, s_hi, size=n))
    azim = np.deg2rad(rng.uniform(*cfg.azimuth_range, size=n))
    look = target + rng.normal(0.0, cfg.lookat_jitter, size=(n, 3))
    offset = np.stack([np.cos(elev) * np.cos(azim), np.cos(elev) * np.sin(azim), np.sin(elev)], -1)
    T = look_at(look + dist[:, None] * offset, look)
    roll = np.deg2rad(rng.normal(0.0, cfg.roll_jitter, size=n))
    c, s = np.cos(roll), np.sin(roll)
    R_roll = np.zeros((n, 3, 3))
    R_roll[:, 0, 0], R_roll[:, 0, 1], R_roll[:, 1, 0], R_roll[:, 1, 1] = c, -s, s, c
    R_roll[:, 2, 2] = 1.0
    T[:, :3, :3] = T[:, :3, :3] @ R_roll
    return T


_CV_TO_GL = np.diag([1.0, -1.0, -1.0, 1.0])


def opencv_to_opengl(T: np.ndarray) -> np.ndarray:
    """Camera poses (..., 4, 4) ``T_world_cam`` from the OpenCV convention (y down, z forward)
    to the OpenGL one (y up, looking down -z), or back (the map is its own inverse)."""
    return np.asarray(T, float) @ _CV_TO_GL
