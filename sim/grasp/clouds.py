"""Point clouds for planning: the observed scene from a depth image, box surfaces of bodies,
voxel down-sampling and mask dilation (pure numpy, plus PyBullet queries where named)."""
from __future__ import annotations

import numpy as np


def voxel_downsample(points: np.ndarray, voxel: float) -> np.ndarray:
    """One point (the first) per occupied ``voxel``-sized cell: (N, 3) -> (M, 3)."""
    points = np.asarray(points)
    if not len(points):
        return points.reshape(0, 3)
    keys = np.floor(points / voxel).astype(np.int64)
    _, first = np.unique(keys, axis=0, return_index=True)
    return points[np.sort(first)]


def scene_cloud(depth: np.ndarray, K: np.ndarray, T_world_cam: np.ndarray,
                exclude: np.ndarray | None = None, voxel: float = 0.004) -> np.ndarray:
    """World points (M, 3) of the valid depth pixels (H, W) outside the ``exclude`` mask
    (H, W) bool, thinned to one per ``voxel``."""
    from rede.core.transforms import backproject_depth
    keep = None if exclude is None else ~np.asarray(exclude, bool)
    pts = backproject_depth(np.asarray(depth), K, keep)
    pts = pts @ T_world_cam[:3, :3].T + T_world_cam[:3, 3]
    return voxel_downsample(pts, voxel)


def box_surface_points(half: np.ndarray, spacing: float) -> np.ndarray:
    """Points (M, 3) on the surface of a box of half sizes ``half`` (3,) centred on the
    origin, on a grid of about ``spacing`` m."""
    half = np.asarray(half, float)
    out = []
    for axis in range(3):
        u, v = [a for a in range(3) if a != axis]
        gu = np.linspace(-half[u], half[u], max(2, int(np.ceil(2 * half[u] / spacing)) + 1))
        gv = np.linspace(-half[v], half[v], max(2, int(np.ceil(2 * half[v] / spacing)) + 1))
        U, V = np.meshgrid(gu, gv, indexing="ij")
        for sign in (-1.0, 1.0):
            p = np.zeros((U.size, 3))
            p[:, u], p[:, v], p[:, axis] = U.ravel(), V.ravel(), sign * half[axis]
            out.append(p)
    return np.concatenate(out)


def body_box_points(client, body: int, spacing: float = 0.005) -> np.ndarray:
    """World points (M, 3) on the box collision shapes of a fixed ``body`` (the tray)."""
    import pybullet

    from sim.scene.bullet import pose_to_matrix
    T_body = pose_to_matrix(*client.getBasePositionAndOrientation(body))
    out = [np.zeros((0, 3))]
    for shape in client.getCollisionShapeData(body, -1):
        if shape[2] != pybullet.GEOM_BOX:
            continue
        T = T_body @ pose_to_matrix(shape[5], shape[6])
        p = box_surface_points(np.asarray(shape[3]) / 2, spacing)
        out.append(p @ T[:3, :3].T + T[:3, 3])
    return np.concatenate(out)


def dilate(mask: np.ndarray, pixels: int) -> np.ndarray:
    """(H, W) bool mask grown by ``pixels`` (square structuring element)."""
    if pixels <= 0:
        return np.asarray(mask, bool)
    import cv2
    k = np.ones((2 * pixels + 1, 2 * pixels + 1), np.uint8)
    return cv2.dilate(np.asarray(mask, np.uint8), k).astype(bool)
