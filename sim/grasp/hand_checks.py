"""Hand geometry checks of a grasp against points: approach angles, the hand's swept boxes,
collisions with the observed scene and the floor, the points between the open pads, the
local refinement of a grasp's offset, and the ranking of grasps (pure numpy)."""
from __future__ import annotations

import numpy as np

from sim.grasp.gripper import MAX_WIDTH, GripperGeometry, points_in_boxes


def approach_angles(T_world_grasp: np.ndarray) -> np.ndarray:
    """(G,) angle (rad) between each grasp's approach +z and world -z; T (G, 4, 4)."""
    return np.arccos(np.clip(-np.asarray(T_world_grasp)[..., 2, 2], -1.0, 1.0))


def swept_hand_boxes(gripper: GripperGeometry, width: float, approach: float
                     ) -> tuple[np.ndarray, np.ndarray]:
    """Centres (3, 3) and half sizes (3, 3) of the open hand's boxes (TCP frame) swept back
    along -z by ``approach`` m: the volume the hand passes through from the pre-grasp."""
    centers, halves = gripper.boxes(width)
    centers[:, 2] -= approach / 2
    halves[:, 2] += approach / 2
    return centers, halves


def hand_hits_points(T_world_grasp: np.ndarray, points: np.ndarray,
                     gripper: GripperGeometry | None = None, width=MAX_WIDTH,
                     approach: float = 0.1, margin: float = 0.003) -> np.ndarray:
    """Which grasps (G, 4, 4) would sweep the hand, fingers ``width`` apart (scalar or (G,)),
    through any of ``points`` (N, 3) (world frame): (G,) bool."""
    gripper = gripper or GripperGeometry()
    T = np.asarray(T_world_grasp, float).reshape(-1, 4, 4)
    widths = np.broadcast_to(np.asarray(width, float), (len(T),))
    pts = np.asarray(points, np.float32).reshape(-1, 3)
    hit = np.zeros(len(T), bool)
    if not len(pts):
        return hit
    for i in range(len(T)):
        centers, halves = swept_hand_boxes(gripper, widths[i], approach)
        reach = float(np.linalg.norm(np.abs(centers) + halves + margin, axis=1).max())
        d = pts - T[i, :3, 3].astype(np.float32)
        near = d[np.einsum("nk,nk->n", d, d) <= reach ** 2]
        hit[i] = points_in_boxes(near @ T[i, :3, :3].astype(np.float32), centers, halves,
                                 margin).any()
    return hit


def between_pads(T_world_grasp: np.ndarray, points: np.ndarray,
                 gripper: GripperGeometry | None = None, width: float = MAX_WIDTH,
                 margin: float = 0.0) -> np.ndarray:
    """Which of ``points`` (N, 3) (world frame) lie between the finger pads of one grasp
    (4, 4) opened ``width``: in the box spanned by the pads (TCP frame |x| <= width / 2,
    |y| <= pad half width, z over the pad's extent), grown by ``margin``.  (N,) bool."""
    gripper = gripper or GripperGeometry()
    T = np.asarray(T_world_grasp, float)
    z0, z1 = gripper.pad_z
    local = (np.asarray(points, float).reshape(-1, 3) - T[:3, 3]) @ T[:3, :3]
    return points_in_boxes(local, np.array([[0.0, 0.0, (z0 + z1) / 2]]),
                           np.array([[width / 2, gripper.pad_half_y, (z1 - z0) / 2]]), margin)


def points_between_pads(T_world_grasp: np.ndarray, points: np.ndarray,
                        gripper: GripperGeometry | None = None, width=MAX_WIDTH) -> np.ndarray:
    """How many of ``points`` (N, 3) (world frame) lie between the finger pads
    (:func:`between_pads`) of each grasp (G, 4, 4) opened ``width`` (scalar or (G,)).
    (G,) int."""
    T = np.asarray(T_world_grasp, float).reshape(-1, 4, 4)
    widths = np.broadcast_to(np.asarray(width, float), (len(T),))
    pts = np.asarray(points, float).reshape(-1, 3)
    if not len(pts):
        return np.zeros(len(T), int)
    return np.array([np.count_nonzero(between_pads(T[i], pts, gripper, widths[i]))
                     for i in range(len(T))], int).reshape(len(T))


def refine_grasp_offset(T_world_grasp: np.ndarray, observed: np.ndarray, surface: np.ndarray,
                        normals: np.ndarray, camera: np.ndarray,
                        gripper: GripperGeometry | None = None, width: float = MAX_WIDTH,
                        region: float = 0.01, pair_distance: float = 0.005,
                        max_shift: float = 0.006, min_points: int = 10,
                        iterations: int = 8) -> np.ndarray:
    """World translation (3,) that moves one grasp (4, 4) onto the target as it is observed.

    A pose estimate that is right within a millimetre or two on the whole object can still be
    a few millimetres off at a handle or a rim far from its centre, which is where a narrow
    pinch grasp lands.  This is a translation-only ICP restricted to the grasp: the target's
    observed points ``observed`` (N, 3) in the box spanned by the open pads (``width`` apart)
    grown by ``region``, paired with their nearest ``surface`` samples (S, 3) of the
    *estimated* model that face the ``camera`` (position (3,); ``normals`` (S, 3) outward)
    and lie in the same box grown by ``max_shift``; pairs farther apart than
    ``pair_distance`` are left out.  The offset's norm is capped at ``max_shift``; fewer than
    ``min_points`` observed points or pairs give zeros.  All in world coordinates, metres.
    """
    zero = np.zeros(3)
    if max_shift <= 0:
        return zero
    P = np.asarray(observed, float).reshape(-1, 3)
    P = P[between_pads(T_world_grasp, P, gripper, width, region)]
    if len(P) < min_points:
        return zero
    S = np.asarray(surface, float).reshape(-1, 3)
    facing = np.einsum("ij,ij->i", np.asarray(normals, float).reshape(-1, 3),
                       np.asarray(camera, float) - S) > 0
    S = S[facing & between_pads(T_world_grasp, S, gripper, width, region + max_shift)]
    if len(S) < min_points:
        return zero
    from scipy.spatial import cKDTree
    tree = cKDTree(S)
    delta = zero
    for _ in range(iterations):
        d, j = tree.query(P - delta, distance_upper_bound=pair_distance)
        ok = np.isfinite(d)
        if ok.sum() < min_points:
            break
        step = np.mean(P[ok] - delta - S[j[ok]], axis=0)
        delta = delta + step
        norm = float(np.linalg.norm(delta))
        if norm > max_shift:
            delta = delta * (max_shift / norm)
        if np.linalg.norm(step) < 1e-5:
            break
    return delta


def hand_below(T_world_grasp: np.ndarray, z_floor: float,
               gripper: GripperGeometry | None = None, width=MAX_WIDTH) -> np.ndarray:
    """Which grasps (G, 4, 4) put a corner of the hand's boxes, fingers ``width`` apart
    (scalar or (G,)), below ``z_floor``: (G,) bool."""
    gripper = gripper or GripperGeometry()
    T = np.asarray(T_world_grasp, float).reshape(-1, 4, 4)
    widths = np.broadcast_to(np.asarray(width, float), (len(T),))
    corners = np.stack([gripper.corners(w).reshape(-1, 3) for w in widths]) if len(T) \
        else np.zeros((0, 24, 3))                                           # (G, 24, 3)
    z = np.einsum("gk,gck->gc", T[:, 2, :3], corners) + T[:, 2, 3:4]
    return z.min(1) < z_floor


def rank_grasps(T_world_grasp: np.ndarray, scores: np.ndarray,
                supported: np.ndarray | None = None) -> np.ndarray:
    """Indices of the grasps, best first: supported by observed points (when ``supported``
    (G,) bool is given), then grasp-set score, then the most vertical approach."""
    keys = [approach_angles(T_world_grasp), -np.round(np.asarray(scores, float), 3)]
    if supported is not None:
        keys.append(~np.asarray(supported, bool))
    return np.lexsort(tuple(keys))

