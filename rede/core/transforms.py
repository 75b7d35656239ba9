"""Rigid transforms and the pinhole camera, in numpy: one place for each.

Conventions: (4, 4) float64 rigid transforms ``T_a_b`` map frame-b coordinates to frame a;
cameras follow OpenCV / BOP (x right, y down, z forward; pixel centres at integer
coordinates); ``K`` is the (3, 3) intrinsic matrix; metres throughout.
"""
from __future__ import annotations

import numpy as np


def invert_rigid(T: np.ndarray) -> np.ndarray:
    """Inverse of a (4, 4) rigid transform (rotation transposed, no general matrix inverse)."""
    T = np.asarray(T, float)
    Ti = np.eye(4)
    Ti[:3, :3] = T[:3, :3].T
    Ti[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return Ti


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Points (..., 3) under the (4, 4) transform ``T`` -> (..., 3) float64."""
    T = np.asarray(T, np.float64)
    return np.asarray(points, np.float64) @ T[:3, :3].T + T[:3, 3]


def translate(T: np.ndarray, local=None, world=None) -> np.ndarray:
    """(4, 4) ``T`` moved by ``local`` (in its own frame) and/or ``world`` offsets (3,)."""
    out = np.array(T, float)
    if local is not None:
        out[:3, 3] += out[:3, :3] @ np.asarray(local, float)
    if world is not None:
        out[:3, 3] += np.asarray(world, float)
    return out


def project(points: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Camera-frame points (..., 3) -> pixel coordinates (..., 2) ``(u, v)`` under K (3, 3);
    points at z = 0 give inf / nan (no warning)."""
    uvw = np.asarray(points, np.float64) @ np.asarray(K, np.float64).T
    with np.errstate(divide="ignore", invalid="ignore"):
        return uvw[..., :2] / uvw[..., 2:3]


def backproject_pixels(u: np.ndarray, v: np.ndarray, z: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Pixels (N,) ``u`` (column), ``v`` (row) at depths ``z`` (N,) metres -> (N, 3) camera
    points (the inverse of :func:`project`, skew included).

    A pinhole K (upper triangular, last row ``0 0 1``) is inverted by back-substitution,
    ``y = (v - cy) / fy``, ``x = (u - cx - s y) / fx``: the same points as
    ``K^-1 (u, v, 1) z`` to float64 rounding, without ``np.linalg.inv``'s overhead, which
    cost half of the call on a training sample's 256 pixels.  Any other K is inverted."""
    K = np.asarray(K, np.float64)
    z = np.asarray(z, np.float64)
    if K[1, 0] == 0 and K[2, 0] == 0 and K[2, 1] == 0 and K[2, 2] == 1:
        out = np.empty((len(z), 3), np.float64)
        y = (np.asarray(v, np.float64) - K[1, 2]) / K[1, 1]
        out[:, 0] = (np.asarray(u, np.float64) - K[0, 2] - K[0, 1] * y) / K[0, 0] * z
        out[:, 1] = y * z
        out[:, 2] = z
        return out
    uv1 = np.stack([u, v, np.ones_like(u)], 1).astype(np.float64)
    return (uv1 @ np.linalg.inv(K).T) * z[:, None]


def backproject_depth(depth: np.ndarray, K: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
    """Camera-frame points (M, 3) of the pixels of ``depth`` (H, W) (z, metres) that are > 0
    and inside the optional boolean ``mask`` (H, W), in row-major pixel order."""
    valid = np.asarray(depth) > 0
    if mask is not None:
        valid &= np.asarray(mask).astype(bool)
    v, u = np.nonzero(valid)
    return backproject_pixels(u, v, np.asarray(depth)[v, u], K)
