"""Pose overlays: an object model's silhouette under a pose, outlined on the RGB image.

The silhouette is rasterised from the model's triangles (each projected triangle filled with
``cv2.fillConvexPoly``, 1/16 px precision), so it is exact for any mesh, convex or not; its
outer contour (``cv2.findContours``) is drawn with ``cv2.polylines``.  Drawing the outline under
the true pose (green) and under the estimate (red) shows at a glance how far off an estimate is.

    img = pose_overlay(rgb, K, {obj_id: (vertices, faces)}, true_poses, est_poses, labels)

Poses are ``T_cam_model (4, 4)`` (``x_cam = R x_model + t``, metres), ``K (3, 3)`` pinhole
intrinsics, images ``(H, W, 3) uint8`` RGB.
"""
from __future__ import annotations

from collections.abc import Mapping

import cv2
import numpy as np

from rede.core.transforms import project as project_points
from rede.core.transforms import transform_points

TRUE_COLOUR = (0, 200, 0)        # RGB
EST_COLOUR = (230, 20, 20)
_SHIFT = 4                       # fractional bits of the vertex coordinates given to OpenCV
NEAR = 1e-3                      # metres: triangles with a vertex closer than this are dropped


def project(points: np.ndarray, T: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Model points (N, 3) under pose T (4, 4) through K (3, 3) -> (pixels (N, 2) float64,
    camera depths z (N,)); pixel = (u, v), u to the right, v down."""
    p = transform_points(T, points)
    return project_points(p, K), p[:, 2]


def silhouette(vertices: np.ndarray, faces: np.ndarray, T: np.ndarray, K: np.ndarray,
               shape: tuple[int, int]) -> np.ndarray:
    """The image region covered by a triangle mesh (vertices (V, 3) metres, faces (F, 3) int)
    under pose T (4, 4) -> (H, W) bool mask of ``shape`` (H, W).

    Triangles with a vertex behind (or within :data:`NEAR` of) the camera are left out.
    """
    H, W = shape
    mask = np.zeros((H, W), np.uint8)
    uv, z = project(vertices, T, K)
    faces = np.asarray(faces, np.int64)
    tri_ok = (z[faces] > NEAR).all(1)
    tris = uv[faces[tri_ok]]                                  # (F', 3, 2)
    if not len(tris):
        return mask.astype(bool)
    lo, hi = tris.min(1), tris.max(1)
    inside = (hi[:, 0] >= 0) & (lo[:, 0] < W) & (hi[:, 1] >= 0) & (lo[:, 1] < H)
    tris = tris[inside]
    # keep the coordinates well inside OpenCV's int range for far off-screen vertices
    lim = 4.0 * max(H, W)
    fixed = np.round(np.clip(tris, -lim, lim) * (1 << _SHIFT)).astype(np.int32)
    for tri in fixed:
        cv2.fillConvexPoly(mask, tri, 1, lineType=cv2.LINE_8, shift=_SHIFT)
    return mask.astype(bool)


def outline(image: np.ndarray, mask: np.ndarray, colour: tuple[int, int, int],
            thickness: int = 2) -> np.ndarray:
    """Draw the outer contours of ``mask`` (H, W) bool on ``image`` (H, W, 3) uint8, in place
    -> image."""
    contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL,
                                   cv2.CHAIN_APPROX_SIMPLE)
    cv2.polylines(image, contours, True, tuple(int(c) for c in colour), thickness,
                  cv2.LINE_AA)
    return image


def _label(image: np.ndarray, text: str, mask: np.ndarray, colour) -> None:
    ys, xs = np.nonzero(mask)
    if not len(xs):
        return
    H, W = image.shape[:2]
    scale = max(0.35, min(0.5, W / 1300))
    (tw, th), _ = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)
    x = int(np.clip(xs.mean() - tw / 2, 2, max(2, W - tw - 2)))
    y = int(np.clip(ys.min() - 4, th + 2, H - 2))
    cv2.putText(image, text, (x, y), cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), 3, cv2.LINE_AA)
    cv2.putText(image, text, (x, y), cv2.FONT_HERSHEY_SIMPLEX, scale, colour, 1, cv2.LINE_AA)


def pose_overlay(rgb: np.ndarray, K: np.ndarray,
                 models: Mapping[int, tuple[np.ndarray, np.ndarray]],
                 true_poses: Mapping[int, np.ndarray], est_poses: Mapping[int, np.ndarray],
                 labels: Mapping[int, str] | None = None, thickness: int = 2) -> np.ndarray:
    """RGB image (H, W, 3) uint8 with each object's silhouette outline under its true pose
    (green, :data:`TRUE_COLOUR`) and its estimated pose (red, :data:`EST_COLOUR`) -> a new
    (H, W, 3) uint8 image.

    ``models`` {obj_id: (vertices (V, 3) metres, faces (F, 3))} in the poses' model frame;
    ``true_poses`` / ``est_poses`` {obj_id: (4, 4) T_cam_model} (an object may lack an
    estimate); ``labels`` {obj_id: text} written above the true silhouette.
    """
    img = np.ascontiguousarray(np.asarray(rgb, np.uint8)).copy()
    shape = img.shape[:2]
    labels = labels or {}
    for oid, T in true_poses.items():
        if oid not in models:
            continue
        v, f = models[oid]
        truth = silhouette(v, f, T, K, shape)
        outline(img, truth, TRUE_COLOUR, thickness)
        if oid in est_poses and np.isfinite(est_poses[oid]).all():
            outline(img, silhouette(v, f, est_poses[oid], K, shape), EST_COLOUR, thickness)
        if oid in labels:
            _label(img, labels[oid], truth, (255, 255, 255))
    return img


def legend(image: np.ndarray) -> np.ndarray:
    """Write the colour key ("truth" green, "estimate" red) into the top-left corner, in place
    -> image."""
    y = 16
    for text, col in (("truth", TRUE_COLOUR), ("estimate", EST_COLOUR)):
        cv2.line(image, (6, y - 4), (24, y - 4), col, 2, cv2.LINE_AA)
        cv2.putText(image, text, (30, y), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 3,
                    cv2.LINE_AA)
        cv2.putText(image, text, (30, y), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1,
                    cv2.LINE_AA)
        y += 18
    return image
