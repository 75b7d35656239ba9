"""Batched ICP of an object's model points onto its scene points (depth-only refinement).

:func:`icp` refines a pose ``(R, t)`` (model -> camera, ``s = R m + t``) of B objects at once.
Each iteration

1. matches every *scene* point to its nearest *model* point under the current pose (scene ->
   model: the scene is a partial view, so only the visible side of the model gets matched).
   The scene points are moved into the model frame, ``R^T (s - t)``, so the model cloud
   stays fixed and one index per object serves all iterations: a ``scipy.spatial.cKDTree``
   on CPU (queries bounded by the rejection distance), brute-force ``torch.cdist`` otherwise;
2. rejects outliers: correspondences farther than a threshold that shrinks geometrically
   from ``max_distance`` (first iteration) to ``min_distance`` (last), and optionally all
   but the closest ``trim`` fraction of the remaining ones;
3. solves for the pose: point-to-point, the weighted Kabsch fit of the matched model points
   onto the scene points (:func:`rede.doe.kabsch`, absolute pose); point-to-plane when scene
   ``normals`` are given, one Gauss-Newton step of ``sum ((R m + t - s) . n)^2`` (plus a
   small point-to-point term) linearised about the inliers' centroid, a damped 6x6 solve.

Point-to-point ICP converges linearly, slowly where the scene lets the model slide (a box
seen on two faces); a safeguarded extrapolation of aligned successive updates (Besl &
McKay's acceleration, with an energy test that undoes bad jumps) makes 20 iterations enough
from ~2 cm / 10 degrees.  Optional coarse-to-fine matching (early iterations on a growing
random subset of the scene) saves queries.  Point-to-plane converges in ~5-10 iterations but
needs normals (:func:`estimate_normals`, kNN PCA on the scene).

Objects with fewer than 3 inliers keep their pose for that iteration; objects whose update
falls below ``tolerance`` are frozen, and the loop stops when all are.  The query count
dominates the cost (~B * M * iterations cKDTree queries).

Accuracy is limited by the model's sampling density: with a spacing ``h`` between model
points the matches are off by up to ~``h / 2`` (biased where the scene samples a face
unevenly); pass a dense model sample (1000-2000 points for a YCB-sized object) and keep
``min_distance`` above ``h``.
"""
from __future__ import annotations

import math

import roma
import torch
from torch import Tensor

from rede.doe import kabsch
from rede.geometry import NeighbourIndex, inverse_transform_points, safe_norm, transform_points

#: Rotation changes count as the displacement of a point this far (metres) from the origin
#: in the convergence test.
TOLERANCE_RADIUS = 0.1
#: Damping of the point-to-plane normal equations, relative to their trace.
PLANE_DAMPING = 1e-6
#: Acceleration: successive updates must agree within 10 degrees; at most this many updates
#: are extrapolated in one jump.
MIN_ALIGNMENT = math.cos(math.radians(10.0))
MAX_EXTRAPOLATION = 8.0


class ICPError(ValueError):
    """Invalid ICP options or inputs (the message names the value)."""


def _trimmed(d: Tensor, threshold: float, trim: float) -> Tensor:
    """Inlier mask (B, M): ``d <= threshold`` and among the closest ``trim`` of those."""
    within = d <= threshold
    if trim >= 1.0:
        return within
    count = within.sum(-1, keepdim=True)
    keep = torch.ceil(count.to(d.dtype) * trim).long().clamp_min(1)
    order = torch.where(within, d, torch.full_like(d, math.inf)).argsort(-1)
    rank = torch.empty_like(order)
    rank.scatter_(-1, order, torch.arange(d.shape[-1], device=d.device).expand_as(order))
    return within & (rank < keep)


def _skew(v: Tensor) -> Tensor:
    """Cross-product matrices: v (..., 3) -> (..., 3, 3) with ``skew(v) x = v x x``."""
    z = torch.zeros_like(v[..., 0])
    x, y, w = v.unbind(-1)
    return torch.stack([z, -w, y, w, z, -x, -y, x, z], dim=-1).view(*v.shape, 3)


def _point_to_plane(R: Tensor, t: Tensor, matched: Tensor, scene: Tensor, normals: Tensor,
                    w: Tensor, point_weight: float) -> tuple[Tensor, Tensor]:
    """One Gauss-Newton step of the point-to-plane objective, about the inliers' centroid.

    R (B, 3, 3), t (B, 3), matched model points (B, M, 3), scene (B, M, 3), normals (B, M, 3),
    w (B, M) weights -> new (R, t).  Minimises, to first order in the increment (rotation
    vector ``r`` about the centroid ``c`` of the scene inliers, translation ``u``),
    ``sum w [((q' - s) . n)^2 + point_weight |q' - s|^2]`` with ``q' = q + r x (q - c) + u``:
    the small point-to-point term keeps the directions the planes leave free (a plane's
    in-plane sliding, a cylinder's roll) well conditioned instead of letting noise drive them.
    """
    q = transform_points(R, t, matched)
    wn = w / w.sum(-1, keepdim=True).clamp_min(torch.finfo(w.dtype).tiny)
    c = (wn.unsqueeze(-1) * scene).sum(-2)                                   # (B, 3)
    qc = q - c.unsqueeze(-2)
    diff = q - scene
    A = torch.cat([torch.cross(qc, normals, dim=-1), normals], dim=-1)       # (B, M, 6)
    r = (diff * normals).sum(-1)                                             # (B, M)
    H = torch.einsum("bmi,bm,bmj->bij", A, wn, A)
    g = torch.einsum("bmi,bm,bm->bi", A, wn, r)
    if point_weight > 0:
        eye = torch.eye(3, dtype=q.dtype, device=q.device).expand(*qc.shape[:-1], 3, 3)
        J = torch.cat([-_skew(qc), eye], dim=-1)                             # (B, M, 3, 6)
        H = H + point_weight * torch.einsum("bmki,bm,bmkj->bij", J, wn, J)
        g = g + point_weight * torch.einsum("bmki,bm,bmk->bi", J, wn, diff)
    lam = PLANE_DAMPING * H.diagonal(dim1=-2, dim2=-1).sum(-1) + 1e-12
    H = H + lam.view(-1, 1, 1) * torch.eye(6, dtype=H.dtype, device=H.device)
    x = -torch.linalg.solve(H, g.unsqueeze(-1)).squeeze(-1)
    dR = roma.rotvec_to_rotmat(x[:, :3])
    t_new = (dR @ (t - c).unsqueeze(-1)).squeeze(-1) + c + x[:, 3:]
    return dR @ R, t_new


def _small_rotvec(R: Tensor) -> Tensor:
    """``sin(angle) * axis`` of rotations (..., 3, 3) -> (..., 3): the rotation vector to
    first order, from the skew part (cheaper than a full log map; used for small updates)."""
    return 0.5 * torch.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0],
                              R[..., 1, 0] - R[..., 0, 1]], dim=-1)


def _energy(d: Tensor, threshold: float) -> Tensor:
    """Truncated quadratic ICP energy ``mean_m min(d_m, threshold)^2``: (B, M) -> (B,)."""
    return d.clamp(max=threshold).square().mean(-1)


def icp(R: Tensor, t: Tensor, model_points: Tensor, scene_points: Tensor,
        iterations: int = 20, max_distance: float = 0.02, min_distance: float = 0.005,
        trim: float = 1.0, normals: Tensor | None = None, point_weight: float = 0.1,
        accelerate: bool = True, coarse_points: int | None = None, fine_iterations: int = 4,
        tolerance: float = 1e-4, backend: str = "auto") -> tuple[Tensor, Tensor, dict]:
    """Refine poses by iterative closest points (see the module docstring).

    R (B, 3, 3), t (B, 3) initial model -> camera poses; model_points (B, N, 3) model frame
    (or shared (N, 3) / (1, N, 3)); scene_points (B, M, 3) camera frame, metres; normals
    (B, M, 3) unit scene normals (:func:`estimate_normals`) for point-to-plane, or None
    (point-to-point).

    - ``max_distance`` / ``min_distance``: rejection threshold at the first / last iteration
      (metres, geometric in between); ``trim`` in (0, 1]: fraction of the in-threshold
      matches kept (the closest; 1 = off: trimming also drops the far matches that pull a
      distant start in, so keep it for scenes with many near-surface outliers);
    - ``point_weight``: weight of the point-to-point term added to point-to-plane;
    - ``accelerate`` (point-to-point only): when two successive updates point the same way
      (within 10 degrees, shrinking by ``r < 1``), jump ahead by the rest of their geometric
      series, ``r / (1 - r)`` updates (at most :data:`MAX_EXTRAPOLATION`; Besl & McKay 1992);
      the jump is kept only if the next matching step finds a lower truncated energy
      ``mean min(d, threshold)^2`` than the plain update guaranteed, otherwise undone (the
      energy never increases at a fixed threshold, as in Zhang et al. 2021's safeguarded
      Anderson acceleration).  It saves most iterations where the scene lets the model slide;
    - ``coarse_points`` (point-to-point only): coarse to fine, the first iteration matches
      only this many scene points (a fixed random subset), the number growing geometrically
      to all of them over all but the last ``fine_iterations`` iterations (None: always
      all, the default).  The nearest-neighbour queries dominate the cost: 128 of M = 500
      points saves ~40 % of them, but a poorly converged coarse phase meets the shrunken
      threshold late, so give it more iterations (30 where 20 do at full resolution).
      Subsets are nested prefixes of one shuffle, so the acceleration's energy test stays
      valid.  Point-to-plane converges in few iterations anyway, and few points make its
      normal equations fragile (outliers' normals), so it always uses all;
    - ``tolerance``: an object whose update moved it less than this (metres, rotation
      counted at :data:`TOLERANCE_RADIUS`) is frozen, no more queries for it; the loop stops
      when all are.  ``backend``: ``auto`` / ``kdtree`` / ``cdist``.

    -> (R (B, 3, 3), t (B, 3), info) with info ``iterations`` (int, loop iterations run),
    ``object_iterations`` (B,) int64 (iterations each object took part in), ``converged``
    (B,) bool (its last update below tolerance), ``inlier_fraction`` (B,) of the scene points
    matched at its last iteration (all of them unless ``fine_iterations`` is 0), ``rmse``
    (B,) metres of those inliers' match distances (inf without inliers), ``threshold``
    (float, the last rejection distance), ``accelerated`` (int, extrapolations kept).
    Differentiable w.r.t. the scene points through the solve steps (correspondences are
    piecewise constant), but meant for inference.
    """
    if iterations < 0:
        raise ICPError(f"icp: iterations must be >= 0, got {iterations}")
    if not (0 < min_distance <= max_distance):
        raise ICPError(f"icp: need 0 < min_distance <= max_distance, got {min_distance} "
                       f"and {max_distance}")
    if not 0 < trim <= 1:
        raise ICPError(f"icp: trim must be in (0, 1], got {trim}")
    if (coarse_points is not None and coarse_points < 3) or fine_iterations < 0:
        raise ICPError(f"icp: need coarse_points >= 3 (or None) and fine_iterations >= 0, got "
                       f"{coarse_points} and {fine_iterations}")
    B = R.shape[0]
    if model_points.ndim == 2:
        model_points = model_points.unsqueeze(0)
    if model_points.ndim == 3 and model_points.shape[0] == 1:
        model_points = model_points.expand(B, -1, -1)
    if (R.shape != (B, 3, 3) or t.shape != (B, 3) or model_points.shape[0] != B
            or model_points.shape[-1] != 3 or scene_points.ndim != 3
            or scene_points.shape[0] != B or scene_points.shape[-1] != 3):
        raise ICPError(f"icp: want R (B, 3, 3), t (B, 3), model (B, N, 3), scene (B, M, 3), "
                       f"got {tuple(R.shape)}, {tuple(t.shape)}, {tuple(model_points.shape)}, "
                       f"{tuple(scene_points.shape)}")
    if model_points.shape[1] == 0:
        raise ICPError("icp: no model points")
    if normals is not None and normals.shape != scene_points.shape:
        raise ICPError(f"icp: normals {tuple(normals.shape)} must match the scene points "
                       f"{tuple(scene_points.shape)}")
    dtype, dev = R.dtype, R.device
    model, scene = model_points.to(dtype), scene_points.to(dtype)
    normals = None if normals is None else normals.to(dtype)
    accelerate = accelerate and normals is None
    if backend not in ("auto", "kdtree", "cdist"):
        raise ICPError(f"icp: unknown backend {backend!r}; choose auto, kdtree or cdist")
    index = NeighbourIndex(model, backend)
    M = scene.shape[1]
    centroid = model.mean(1)                                                 # (B, 3)
    radius = (model - centroid.unsqueeze(1)).square().sum(-1).mean(-1).sqrt()   # (B,)

    def schedule(i: int) -> float:
        frac = i / (iterations - 1) if iterations > 1 else 1.0
        return max_distance * (min_distance / max_distance) ** min(frac, 1.0)

    # coarse-to-fine: iteration i matches the first n_i points of a fixed shuffle of the scene,
    # n_i growing geometrically from coarse_points to M over the first iterations - fine
    # iterations; prefixes are nested, so energies of successive iterations stay comparable
    grow_end = 0
    if coarse_points is not None and coarse_points < M and normals is None:
        grow_end = max(0, iterations - fine_iterations)
        perm = torch.randperm(M, generator=torch.Generator().manual_seed(0)).to(dev)
        scene = scene[:, perm]
        normals = None if normals is None else normals[:, perm]

    def n_points(i: int) -> int:
        if i >= grow_end:
            return M
        return int(round(coarse_points * (M / coarse_points) ** (i / grow_end)))

    converged = torch.zeros(B, dtype=torch.bool, device=dev)
    jumped = torch.zeros(B, dtype=torch.bool, device=dev)       # R, t hold an extrapolation
    has_prev = torch.zeros(B, dtype=torch.bool, device=dev)     # dx_prev is a plain update
    bound = torch.full((B,), math.inf, dtype=dtype, device=dev)
    n_bound = M
    dx_prev = torch.zeros(B, 6, dtype=dtype, device=dev)
    R_plain, t_plain = R, t
    threshold, done, kept = max_distance, 0, 0
    inlier_fraction = torch.zeros(B, dtype=dtype, device=dev)
    rmse = torch.full((B,), math.inf, dtype=dtype, device=dev)
    object_iterations = torch.zeros(B, dtype=torch.long, device=dev)
    for it in range(iterations):
        threshold = schedule(it)
        n_pts = n_points(it)
        S = scene[:, :n_pts]
        Nrm = None if normals is None else normals[:, :n_pts]
        active = ~converged                                  # converged objects are frozen
        object_iterations += active
        if bool(active.all()):
            d, idx = index.query(inverse_transform_points(R, t, S), bound=threshold)
        else:
            rows = active.nonzero().squeeze(1)
            d_a, idx_a = index.query(inverse_transform_points(R[rows], t[rows], S[rows]),
                                     rows=rows, bound=threshold)
            d = torch.full((B, n_pts), math.inf, dtype=dtype, device=dev).index_put((rows,), d_a)
            idx = torch.zeros(B, n_pts, dtype=torch.long, device=dev).index_put((rows,), idx_a)
        if bool(jumped.any()):
            undo = jumped & (_energy(d[:, :n_bound], threshold) > bound)
            kept += int((jumped & ~undo).sum())
            if bool(undo.any()):
                rows = undo.nonzero().squeeze(1)
                R, t = torch.where(undo.view(B, 1, 1), R_plain, R), \
                    torch.where(undo.view(B, 1), t_plain, t)
                d_u, idx_u = index.query(inverse_transform_points(R[rows], t[rows], S[rows]),
                                         rows=rows, bound=threshold)
                d, idx = d.index_put((rows,), d_u), idx.index_put((rows,), idx_u)
                has_prev = has_prev & ~undo
        inl = _trimmed(d, threshold, trim)
        n_in = inl.sum(-1)
        inlier_fraction = torch.where(active, n_in.to(dtype) / max(n_pts, 1), inlier_fraction)
        sq = torch.where(inl, d, torch.zeros_like(d)).square().sum(-1)
        rmse = torch.where(active & (n_in > 0), (sq / n_in.clamp_min(1)).sqrt(),
                           torch.where(active, torch.full_like(rmse, math.inf), rmse))
        w = inl.to(dtype)
        matched = model.gather(1, idx.unsqueeze(-1).expand(B, n_pts, 3))
        if Nrm is None:
            R_new, t_new = kabsch(matched, S, w)
        else:
            R_new, t_new = _point_to_plane(R, t, matched, S, Nrm, w, point_weight)
        ok = n_in >= 3
        R_new = torch.where(ok.view(B, 1, 1), R_new, R)
        t_new = torch.where(ok.view(B, 1), t_new, t)
        # the update as a 6-vector in metres: model-frame rotation vector times the model's
        # RMS radius, and the displacement of the model centroid
        rot = _small_rotvec(R.transpose(-1, -2) @ R_new).detach()
        c_cur = (R @ centroid.unsqueeze(-1)).squeeze(-1) + t
        c_new = (R_new @ centroid.unsqueeze(-1)).squeeze(-1) + t_new
        dx = torch.cat([rot * radius.unsqueeze(-1), (c_new - c_cur).detach()], dim=-1)
        if n_pts == M:
            converged = converged | (ok & (safe_norm(dx[:, 3:]) + TOLERANCE_RADIUS *
                                           safe_norm(rot) < tolerance))
        R, t, done = R_new, t_new, done + 1
        jumped = torch.zeros_like(jumped)
        if accelerate and it + 1 < iterations:
            R_plain, t_plain = R_new, t_new
            thr_next = schedule(it + 1)
            res = torch.where(inl, safe_norm(transform_points(R_new, t_new, matched) - S),
                              torch.full_like(d, thr_next)).detach()
            bound, n_bound = _energy(res, thr_next), n_pts
            n_dx, n_prev = safe_norm(dx), safe_norm(dx_prev)
            cos = (dx * dx_prev).sum(-1) / (n_dx * n_prev).clamp_min(1e-30)
            ratio = n_dx / n_prev.clamp_min(1e-30)
            jumped = has_prev & ok & ~converged & (cos > MIN_ALIGNMENT) & (ratio < 1)
            if bool(jumped.any()):
                beta = (ratio / (1 - ratio).clamp_min(1e-6)).clamp(max=MAX_EXTRAPOLATION)
                R_acc = R_new @ roma.rotvec_to_rotmat(rot * beta.unsqueeze(-1))
                t_acc = c_new + beta.unsqueeze(-1) * dx[:, 3:] - \
                    (R_acc @ centroid.unsqueeze(-1)).squeeze(-1)
                R = torch.where(jumped.view(B, 1, 1), R_acc, R_new)
                t = torch.where(jumped.view(B, 1), t_acc, t_new)
            has_prev, dx_prev = ok & ~jumped, dx
        if bool(converged.all()):
            break
    info = {"iterations": done, "object_iterations": object_iterations,
            "converged": converged, "inlier_fraction": inlier_fraction, "rmse": rmse,
            "threshold": threshold, "accelerated": kept}
    return R, t, info


def plane_normals(cov: Tensor, iterations: int = 3) -> Tensor:
    """Unit eigenvectors of the smallest eigenvalue of symmetric PSD 3x3 matrices.

    cov (..., 3, 3) -> (..., 3), sign arbitrary.  The adjugate ``adj(C) = det(C) C^-1`` has
    the same eigenvectors with eigenvalues ``l2 l3, l1 l3, l1 l2`` (``l1 >= l2 >= l3``), so
    its largest row points along the wanted vector up to a relative error ``l3 / l2`` and
    each power iteration by ``adj(C)`` multiplies that by ``l3 / l2`` again: a handful of
    vectorised cross products instead of a batched ``eigh`` (~10x faster on CPU).  Rank <= 1
    inputs (collinear or coincident points) give the zero vector.
    """
    c = cov / cov.diagonal(dim1=-2, dim2=-1).sum(-1).clamp_min(1e-30)[..., None, None]
    r0, r1, r2 = c.unbind(-2)
    adj = torch.stack([torch.cross(r1, r2, dim=-1), torch.cross(r2, r0, dim=-1),
                       torch.cross(r0, r1, dim=-1)], dim=-2)
    norms = safe_norm(adj)                                                   # (..., 3)
    v = adj.gather(-2, norms.argmax(-1, keepdim=True).unsqueeze(-1).expand(*norms.shape[:-1],
                                                                            1, 3)).squeeze(-2)
    for _ in range(iterations):
        v = v / safe_norm(v).clamp_min(1e-30).unsqueeze(-1)
        v = (adj @ v.unsqueeze(-1)).squeeze(-1)
    n = safe_norm(v)
    return torch.where((n > 0).unsqueeze(-1), v / n.clamp_min(1e-30).unsqueeze(-1),
                       torch.zeros_like(v))


def estimate_normals(points: Tensor, k: int = 10, viewpoint: Tensor | None = None) -> Tensor:
    """Unit normals of a point cloud by PCA over the ``k`` nearest neighbours of each point.

    points (B, M, 3) -> (B, M, 3), oriented towards ``viewpoint`` (3,) or (B, 3) (default:
    the camera origin), i.e. ``n . (viewpoint - p) >= 0``.  Neighbours by
    :class:`rede.geometry.NeighbourIndex` (cKDTree on CPU, ``torch.cdist`` otherwise); the
    normal is the covariance's least eigenvector
    (:func:`plane_normals`).  A degenerate neighbourhood (collinear or coincident points)
    gets the unit vector towards the viewpoint.
    """
    B, M, _ = points.shape
    if M == 0:
        return points.detach().clone()
    k = max(1, min(k, M))
    p = points.detach()
    nn_idx = NeighbourIndex(p).query(p, k=k)[1].reshape(B, M, k)
    nb = p.gather(1, nn_idx.to(p.device).reshape(B, M * k, 1).expand(B, M * k, 3))
    nb = nb.view(B, M, k, 3)
    nb = nb - nb.mean(-2, keepdim=True)
    n = plane_normals(nb.transpose(-1, -2) @ nb)                             # (B, M, 3)
    view = torch.zeros(3, dtype=p.dtype, device=p.device) if viewpoint is None \
        else viewpoint.to(device=p.device, dtype=p.dtype)
    view = view.reshape(-1, 1, 3) if view.ndim == 2 else view.view(1, 1, 3)
    to_view = view - p
    dist = safe_norm(to_view)
    fallback = torch.where((dist > 0).unsqueeze(-1), to_view / dist.clamp_min(1e-30).unsqueeze(-1),
                           torch.zeros_like(p) + torch.tensor([0.0, 0.0, -1.0], dtype=p.dtype,
                                                              device=p.device))
    n = torch.where((safe_norm(n) > 0).unsqueeze(-1), n, fallback)
    sign = torch.where((to_view * n).sum(-1, keepdim=True) < 0, -1.0, 1.0).to(n.dtype)
    return n * sign
