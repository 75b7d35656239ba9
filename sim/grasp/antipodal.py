"""Antipodal grasp candidates of a mesh and the hand's collision filter: rays cast through
the mesh (PyBullet's batched ray test), contact pairs within the fingers' width and friction
cone, grasp frames about the closing axis, and the candidates whose swept hand (or cup)
boxes stay clear of the mesh."""
from __future__ import annotations

import numpy as np

from sim.grasp.gripper import MAX_WIDTH, GripperGeometry, points_in_boxes
from sim.scene.quiet import import_pybullet

pybullet = import_pybullet()  # without its banner on stderr


def cast_rays(mesh, origins: np.ndarray, directions: np.ndarray, max_distance: float
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """First hit of each ray with the triangles of ``mesh`` (front or back faces).

    origins, directions (R, 3) (directions unit) -> hit (R,) bool, points (R, 3),
    normals (R, 3) of the hit triangles oriented along the ray direction.  Uses PyBullet's
    BVH ray test on a static concave mesh in a private client (trimesh's ray module would
    need rtree or embree).
    """
    from sim.scene.bullet import connect
    origins = np.asarray(origins, float).reshape(-1, 3)
    directions = np.asarray(directions, float).reshape(-1, 3)
    c = connect()
    try:
        shape = c.createCollisionShape(pybullet.GEOM_MESH, vertices=np.asarray(mesh.vertices).tolist(),
                                       indices=np.asarray(mesh.faces).ravel().tolist(),
                                       flags=pybullet.GEOM_FORCE_CONCAVE_TRIMESH)
        c.createMultiBody(0, shape)
        ends = origins + max_distance * directions
        out = []
        batch = pybullet.MAX_RAY_INTERSECTION_BATCH_SIZE
        for i in range(0, len(origins), batch):
            out += c.rayTestBatch(origins[i:i + batch].tolist(), ends[i:i + batch].tolist())
    finally:
        c.disconnect()
    hit = np.array([r[0] >= 0 for r in out], bool)
    points = np.array([r[3] for r in out], float).reshape(-1, 3)
    normals = np.array([r[4] for r in out], float).reshape(-1, 3)
    normals *= np.where(np.sum(normals * directions, 1) < 0, -1.0, 1.0)[:, None]
    return hit, points, normals


def _perpendicular(x: np.ndarray) -> np.ndarray:
    """(N, 3) unit vectors perpendicular to the unit vectors ``x`` (N, 3)."""
    ref = np.where(np.abs(x[:, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
    u = np.cross(x, ref)
    return u / np.linalg.norm(u, axis=1, keepdims=True)


def grasp_frames(centers: np.ndarray, axes: np.ndarray, angles: np.ndarray) -> np.ndarray:
    """Grasp poses (N, A, 4, 4) at ``centers`` (N, 3), closing along the unit ``axes`` (N, 3),
    approach z rotated by ``angles`` (N, A) radians about the axis from a reference
    perpendicular."""
    u = _perpendicular(axes)
    v = np.cross(axes, u)
    cos, sin = np.cos(angles)[..., None], np.sin(angles)[..., None]
    z = cos * u[:, None] + sin * v[:, None]                      # (N, A, 3)
    x = np.broadcast_to(axes[:, None], z.shape)
    y = np.cross(z, x)
    T = np.zeros(z.shape[:2] + (4, 4))
    T[..., :3, 0], T[..., :3, 1], T[..., :3, 2] = x, y, z
    T[..., :3, 3] = centers[:, None]
    T[..., 3, 3] = 1.0
    return T


def sample_antipodal_grasps(mesh, n_candidates: int, rng: np.random.Generator,
                            max_width: float = MAX_WIDTH, friction_coef: float = 0.5,
                            n_approaches: int = 8, min_width: float = 0.005
                            ) -> tuple[np.ndarray, np.ndarray]:
    """Antipodal grasps on ``mesh`` (trimesh, metres): poses (G, 4, 4) and widths (G,).

    For each of ``n_candidates`` area-uniform surface points p1 (outward normal n1), a closing
    direction d is drawn uniformly in the friction cone about -n1 and a ray is cast from p1
    along d to the opposite surface p2 (outward normal n2).  The pair is kept when
    ``min_width <= |p2 - p1| <= max_width`` and both n1 and n2 are within the friction cone
    (half angle ``atan(friction_coef)``) of the closing line.  Each pair gives
    ``n_approaches`` grasps at its midpoint, x along d, approach z evenly spaced about x
    (random phase).  Grasps are in the mesh frame; every grasp has its two contacts at
    ``T[:3, 3] -/+ width / 2 * T[:3, 0]``.
    """
    import trimesh
    n_candidates = int(n_candidates)
    half_angle = np.arctan(friction_coef)
    seed = int(rng.integers(2**31))
    p1, face = trimesh.sample.sample_surface(mesh, n_candidates, seed=seed)
    n1 = np.asarray(mesh.face_normals)[face]
    # closing direction: uniform in the cone (solid angle) about -n1
    cos_t = 1 - rng.random(n_candidates) * (1 - np.cos(half_angle))
    phi = rng.random(n_candidates) * 2 * np.pi
    u = _perpendicular(-n1)
    v = np.cross(-n1, u)
    sin_t = np.sqrt(1 - cos_t ** 2)[:, None]
    d = cos_t[:, None] * -n1 + sin_t * (np.cos(phi)[:, None] * u + np.sin(phi)[:, None] * v)
    start = p1 - 1e-4 * n1                                       # just inside the surface
    hit, p2, n2 = cast_rays(mesh, start, d, max_width + 1e-3)
    width = np.linalg.norm(p2 - p1, axis=1)
    cos_lim = np.cos(half_angle) - 1e-9
    ok = hit & (width >= min_width) & (width <= max_width)
    ok &= (np.sum(-n1 * d, 1) >= cos_lim) & (np.sum(n2 * d, 1) >= cos_lim)
    p1, p2, d = p1[ok], p2[ok], d[ok]
    axes = (p2 - p1) / np.linalg.norm(p2 - p1, axis=1, keepdims=True)
    angles = (rng.random(len(axes))[:, None] + np.arange(n_approaches)) * (2 * np.pi / n_approaches)
    T = grasp_frames((p1 + p2) / 2, axes, angles).reshape(-1, 4, 4)
    widths = np.repeat(np.linalg.norm(p2 - p1, axis=1), n_approaches)
    return T, widths


def filter_collision(grasps: np.ndarray, mesh, gripper: GripperGeometry | None = None,
                     width: float = MAX_WIDTH, approach: float = 0.1, margin: float = 0.002,
                     n_points: int = 3000, seed: int = 0, chunk: int = 64) -> np.ndarray:
    """Which grasps (G, 4, 4) leave the opened hand clear of ``mesh``: (G,) bool.

    The palm and finger boxes of ``gripper`` (fingers ``width`` apart), grown by ``margin``
    and extended back along -z by ``approach`` (the path from the pre-grasp), must contain
    none of ``n_points`` area-uniform samples of the mesh surface.
    """
    import trimesh
    gripper = gripper or GripperGeometry()
    grasps = np.asarray(grasps, float).reshape(-1, 4, 4)
    pts, _ = trimesh.sample.sample_surface(mesh, int(n_points), seed=seed)
    pts = np.asarray(pts, np.float32)
    centers, halves = gripper.boxes(width)
    centers[:, 2] -= approach / 2                                # sweep back along -z
    halves[:, 2] += approach / 2
    free = np.ones(len(grasps), bool)
    for i in range(0, len(grasps), chunk):
        T = grasps[i:i + chunk].astype(np.float32)
        local = (pts[None] - T[:, None, :3, 3]) @ T[:, :3, :3]     # (g, N, 3) in grasp frames
        free[i:i + chunk] = ~points_in_boxes(local, centers, halves, margin).any(-1)
    return free
