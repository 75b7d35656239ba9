"""Geometric estimate of an object's symmetries, in the form of BOP's ``models_info.json``.

For objects flagged symmetric (ADD-S), :func:`bop_symmetries` finds the rotations that map
the surface onto itself. Candidate axes: the principal axes, the axes of the minimum-volume
oriented bounding box and the coordinate axes; candidate centres: the centroid and the
centres of the two bounding boxes. An axis is a *continuous* symmetry when rotations by
several unrelated angles keep the surface within ``tol`` (95th percentile of
nearest-neighbour distances, scipy cKDTree); otherwise the 90 and 180 degree rotations that
come close are refined by a few ICP steps (the best rotation of that angle about a nearby
axis) and those within ``tol`` are the *discrete* symmetries, closed under composition.

BOP conventions (bop_toolkit ``misc.get_symmetry_transformations``): ``symmetries_continuous``
is a list of ``{"axis": [x, y, z], "offset": [x, y, z]}`` (offset: a point on the axis, mm);
``symmetries_discrete`` a list of 16 floats, a row-major 4x4 ``[R t; 0 1]`` with t in mm,
identity excluded.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

CONTINUOUS_ANGLES_DEG = (29.0, 73.0, 137.0, 199.0, 283.0)   # no multiple of 45: boxes fail
DISCRETE_ANGLES_DEG = (90.0, 180.0)
DEFAULT_TOL = 0.015          # x diameter
PERCENTILE = 95.0
REFINE_FROM = 2.0            # refine discrete candidates below this x the loosest tol
SNAP_DEG = 3.0               # report a coordinate axis instead when this close and as good
AXIS_DEDUP_DEG = 1.0


def rotation_about(axis: np.ndarray, angle: float) -> np.ndarray:
    """(3, 3) rotation by ``angle`` radians about the ``(3,)`` axis (scipy's rotation vector)."""
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    return Rotation.from_rotvec(a * float(angle)).as_matrix()


def rotation_about_point(axis: np.ndarray, angle: float, center: np.ndarray) -> np.ndarray:
    """(4, 4) rigid transform: rotation by ``angle`` about the axis through ``center``."""
    T = np.eye(4)
    T[:3, :3] = rotation_about(axis, angle)
    T[:3, 3] = center - T[:3, :3] @ center
    return T


def symmetry_residual(tree, query: np.ndarray, T: np.ndarray, bound: float = np.inf) -> float:
    """95th-percentile distance from the ``(N, 3)`` query points moved by the (4, 4) ``T``
    to the nearest reference point in ``tree`` (same units as the points); distances past
    ``bound`` count as ``bound`` (a faster search when only small residuals matter)."""
    d, _ = tree.query(query @ T[:3, :3].T + T[:3, 3], k=1, distance_upper_bound=bound)
    return float(np.percentile(np.minimum(d, bound), PERCENTILE))


def bop_symmetries(vertices_mm: np.ndarray, symmetric: bool, tol_mm: float | None = None, *,
                   faces: np.ndarray | None = None, relax: tuple[float, ...] = (1.0, 2.0, 3.0),
                   max_points: int = 1000, n_surface: int = 20000, seed: int = 0) -> dict:
    """BOP symmetry entries of a model with ``(V, 3)`` vertices in mm; ``{}`` if not symmetric.

    ``tol_mm``: largest 95th-percentile surface deviation of a symmetry (default 1.5 % of
    the diameter). The object is flagged symmetric, so when nothing fits within ``tol`` the
    search is repeated with ``tol`` times each factor of ``relax`` (scanned models are not
    exactly symmetric): the first level at which something fits wins. With ``faces``
    ``(F, 3)`` the reference also holds ``n_surface`` area-uniform surface samples (better for
    coarse meshes), else it is the vertices; ``max_points`` of those (seeded subsample) are
    moved and tested. Returns ``{"symmetries_continuous": [...]}`` (plus a
    ``"symmetries_discrete"`` flip when one fits), ``{"symmetries_discrete": [...]}``, or
    ``{}`` when nothing fits even at the loosest level.
    """
    from scipy.spatial import cKDTree

    if not symmetric:
        return {}
    verts = np.asarray(vertices_mm, dtype=np.float64).reshape(-1, 3)
    rng = np.random.default_rng(seed)
    ref = verts
    if faces is not None:
        import trimesh
        samples, _ = trimesh.sample.sample_surface(
            trimesh.Trimesh(verts, faces, process=False), n_surface, seed=seed)
        ref = np.concatenate([np.asarray(samples), verts])
    query = ref[rng.choice(len(ref), max_points, replace=False)] \
        if len(ref) > max_points else ref
    tree = cKDTree(ref)

    from rede.core.bop import mesh_diameter
    tol = float(tol_mm) if tol_mm is not None else DEFAULT_TOL * mesh_diameter(verts)
    loosest = tol * max(relax)
    centroid = verts.mean(0)
    centers, axes = _candidates(verts)

    def fit(T):
        return symmetry_residual(tree, query, T, bound=REFINE_FROM * loosest)

    # continuous candidates: the worst residual over several angles (early exit)
    continuous = []
    for c in centers:
        for a in axes:
            score = 0.0
            for t in CONTINUOUS_ANGLES_DEG:
                score = max(score, fit(rotation_about_point(a, np.deg2rad(t), c)))
                if score >= loosest:
                    break
            else:
                pref = 0.9 if np.isclose(np.abs(a).max(), 1.0) else 1.0  # coordinate axes
                continuous.append((score * pref, score, a, c))
    continuous.sort(key=lambda x: x[0])

    # discrete candidates: 90/180 degree rotations that come close, refined by ICP
    discrete: list[tuple[float, np.ndarray]] = []
    for a in axes:
        for t in DISCRETE_ANGLES_DEG:
            r0, T0 = min(((fit(T), T) for T in (rotation_about_point(a, np.deg2rad(t), c)
                                                 for c in centers)), key=lambda x: x[0])
            if r0 >= REFINE_FROM * loosest or any(
                    _angle_between(T0[:3, :3], T[:3, :3]) < np.deg2rad(5) for _, T in discrete):
                continue
            T = _refine(tree, ref, query, T0, np.deg2rad(t), centroid)
            snapped = _snapped(T)
            if snapped is not None and fit(snapped) <= 1.05 * fit(T):
                T = snapped
            r = fit(T)
            if r0 < r:                       # ICP minimises a mean, not the percentile
                T, r = T0, r0
            if r < loosest:
                discrete.append((r, T))
    discrete.sort(key=lambda x: x[0])

    for level in sorted(relax):
        lim = tol * level
        if continuous and continuous[0][1] < lim:
            _, _, axis, c = continuous[0]
            out = {"symmetries_continuous": [{"axis": _round(axis), "offset": _round(c)}]}
            for a in axes:                                  # a flip perpendicular to the axis
                if abs(a @ axis) < 0.05 and fit(rotation_about_point(a, np.pi, c)) < lim:
                    out["symmetries_discrete"] = [_round(rotation_about_point(a, np.pi, c)
                                                         .ravel())]
                    break
            return out
        group = _discrete_group([T for r, T in discrete if r < lim], fit, lim, centroid)
        if group:
            return {"symmetries_discrete": [_round(T.ravel()) for T in group]}
    return {}


def _discrete_group(fits: list[np.ndarray], fit, lim: float, centroid: np.ndarray
                    ) -> list[np.ndarray]:
    """Non-identity elements of the rotation group generated by ``fits`` (each (4, 4)),
    all about one common centre (the least-squares meeting point of their axes), that
    keep the surface within ``lim``."""
    if not fits:
        return []
    lines = []
    for T in fits:
        rotvec = Rotation.from_matrix(T[:3, :3]).as_rotvec()
        d = rotvec / np.linalg.norm(rotvec)
        p, *_ = np.linalg.lstsq(np.eye(3) - T[:3, :3], T[:3, 3], rcond=None)
        lines.append((p, d))
    A, b = 1e-3 * np.eye(3), 1e-3 * centroid     # a pull to the centroid for parallel axes
    for p, d in lines:
        P = np.eye(3) - np.outer(d, d)
        A, b = A + P, b + P @ p
    center = np.linalg.solve(A, b)

    def about_center(R):
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, center - R @ center
        return T

    gens = [T[:3, :3] for T in fits if fit(about_center(T[:3, :3])) < lim]
    group = [np.eye(3)]
    frontier = list(gens)
    while frontier and len(group) < 48:
        R = frontier.pop()
        if any(_angle_between(R, G) < np.deg2rad(5) for G in group):
            continue
        group.append(R)
        frontier.extend(R @ g for g in gens)
    return [about_center(R) for R in group[1:] if fit(about_center(R)) < lim]


def _angle_between(R1: np.ndarray, R2: np.ndarray) -> float:
    """Geodesic distance (radians) between two (3, 3) rotations."""
    return float(Rotation.from_matrix(R1.T @ R2).magnitude())


def _candidates(points: np.ndarray) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Centres (centroid, axis-aligned and oriented bounding-box centres) and unit axes
    (principal, oriented-bounding-box and coordinate axes, near-duplicates dropped)."""
    import trimesh
    centroid = points.mean(0)
    _, pca = np.linalg.eigh(np.cov((points - centroid).T))
    T_obb, _ = trimesh.bounds.oriented_bounds(points)    # T_obb: points -> box frame
    T_box = np.linalg.inv(T_obb)
    axes: list[np.ndarray] = []
    for a in [*np.eye(3), *pca.T, *T_box[:3, :3].T]:
        a = a / np.linalg.norm(a)
        a = a * np.sign(a[np.argmax(np.abs(a))])         # largest component positive
        if all(abs(a @ b) < np.cos(np.deg2rad(AXIS_DEDUP_DEG)) for b in axes):
            axes.append(a)
    centers: list[np.ndarray] = []
    for c in (centroid, (points.min(0) + points.max(0)) / 2, T_box[:3, 3]):
        if all(np.linalg.norm(c - d) > 1e-6 for d in centers):
            centers.append(c)
    return centers, axes


def _refine(tree, ref, query, T0, angle, centroid, iters: int = 10, trim: float = 0.9):
    """ICP from ``T0``, then the exact rotation by ``angle`` about the refined axis, through
    the point of that axis nearest the ``centroid``. Returns (4, 4)."""
    T = T0.copy()
    for _ in range(iters):
        moved = query @ T[:3, :3].T + T[:3, 3]
        d, idx = tree.query(moved, k=1)
        keep = d <= np.partition(d, int(trim * (len(d) - 1)))[int(trim * (len(d) - 1))]
        T_new = _kabsch(query[keep], ref[idx[keep]])
        done = np.abs(T_new - T).max() < 1e-5 * (1 + np.abs(T[:3, 3]).max())
        T = T_new
        if done:
            break
    rotvec = Rotation.from_matrix(T[:3, :3]).as_rotvec()
    if np.linalg.norm(rotvec) < 1e-6:
        return T0
    axis = rotvec / np.linalg.norm(rotvec)             # its sense gives a +angle rotation
    c, *_ = np.linalg.lstsq(np.eye(3) - T[:3, :3], T[:3, 3], rcond=None)
    c = c + ((centroid - c) @ axis) * axis
    return rotation_about_point(axis, angle, c)


def _kabsch(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """(4, 4) least-squares rigid transform mapping ``(N, 3)`` src onto dst (the rotation by
    scipy's ``Rotation.align_vectors``, Kabsch)."""
    ms, md = src.mean(0), dst.mean(0)
    R = Rotation.align_vectors(dst - md, src - ms)[0].as_matrix()
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, md - R @ ms
    return T


def _snapped(T: np.ndarray) -> np.ndarray | None:
    """``T`` with its axis replaced by the coordinate axis within ``SNAP_DEG``, or None."""
    rotvec = Rotation.from_matrix(T[:3, :3]).as_rotvec()
    angle = np.linalg.norm(rotvec)
    if angle < 1e-6:
        return None
    axis = rotvec / angle
    k = int(np.argmax(np.abs(axis)))
    if np.degrees(np.arccos(min(1.0, abs(axis[k])))) >= SNAP_DEG:
        return None
    c, *_ = np.linalg.lstsq(np.eye(3) - T[:3, :3], T[:3, 3], rcond=None)
    return rotation_about_point(np.eye(3)[k] * np.sign(axis[k]), angle, c)


def _round(x) -> list[float]:
    return [float(v) + 0.0 for v in np.round(np.asarray(x, float), 6)]
