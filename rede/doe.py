"""Differentiable outlier elimination (DOE): the pure, batched pose core of REDE.

REDE (Hua et al., RA-L 2021) predicts, for every scene point of an object and each of its K
model keypoints, an offset (a vote ``point + offset``) and a confidence.  This module turns
those predictions into a pose, differentiably, in four batched steps:

1. :func:`aggregate_keypoints` - keypoints = confidence-weighted mean of the votes;
2. :func:`solver_bank` - a bank of minimal solvers: one Kabsch fit per 3-keypoint subset,
   ``C = C(K, 3)`` candidates (84 for K = 9); optionally also the fits on larger subsets
   (``sizes``: e.g. all K-1 and K keypoints, so the one-SVD pose is a candidate too);
3. :func:`candidate_residuals` - each candidate's score: mean distance from the scene points
   to the nearest model point under that candidate pose;
4. :func:`aggregate_poses` - weights ``softmax(-residual / temperature)``; translation =
   weighted mean, rotation = weighted, sign-invariant quaternion mean.

:func:`estimate_pose` chains them and carries the ablation switches (plain mean keypoints, one
SVD over all keypoints instead of the bank, a RANSAC baseline).

Conventions: torch only; points are row vectors ``(..., N, 3)`` in metres; a pose ``(R, t)``
maps model points to the scene, ``s = R m + t``; all functions are batched over a leading B
(no B = 1 special case) and work on CPU/CUDA in float32/float64.
"""
from __future__ import annotations

import functools
import itertools
import math
from dataclasses import dataclass

import roma
import torch
from torch import Tensor

from rede.core.errors import UserError
from rede.geometry import (
    CHUNK_ELEMENTS,
    inverse_transform_points,
    nearest_neighbors,
    safe_norm,
    transform_points,
)

#: Default softmax temperature of the pose weights, in metres (see :func:`pose_weights`): the
#: training loss's, where the weights must stay smooth enough to pass gradients.
DEFAULT_TEMPERATURE = 0.002
#: The temperature inference uses by default (:class:`rede.api.EstimatorSettings`): close to a
#: hard arg-min, since the best-explaining minimal solution should win and averaging in the
#: next best (built on a poorer keypoint) only costs accuracy.  How it was picked:
#: docs/measurements.md.
INFERENCE_TEMPERATURE = 0.0001
METHODS = ("doe", "svd", "ransac")
#: The paper's bank: the minimal (3-keypoint) solvers only.
MINIMAL_BANK = (3,)
#: How many keypoints fewer than K the larger fits of the inference bank leave out
#: (:func:`inference_bank`).
INFERENCE_BANK_DROPS = (2, 1, 0)


def inference_bank(K: int) -> tuple[int, ...]:
    """The bank inference uses by default (:class:`rede.api.EstimatorSettings`): the minimal
    fits and every fit on K-2, K-1 and all K keypoints - for K = 9 the sizes (3, 7, 8, 9),
    84 + 36 + 9 + 1 = 130 fits.  The larger fits average more keypoints' noise where none is
    an outlier, and with the one-SVD pose among the candidates the residual can only pick a
    pose that explains the points better.  Why: docs/learning.md, "A larger solver bank"."""
    return tuple(sorted({3, *(K - j for j in INFERENCE_BANK_DROPS if K - j > 3)}))

#: Damping of the rotation's gradient where the fit is ill-conditioned (roma's
#: ``gradient_eps``), relative to the largest singular value of the correlation matrix.
POLAR_GRAD_REL_EPS = 1e-4
#: Added to the correlation matrix's norm before scaling it (metres^2; typical norms are
#: 1e-4 to 1e-2): bounds the gradient where the keypoints collapse.
POLAR_GRAD_ABS_SCALE = 1e-8


class PoseEstimationError(UserError):
    """An invalid option for the pose solver (method, temperature, sizes); names the value."""


# --------------------------------------------------------------------------------------------
# Kabsch with safe gradients
# --------------------------------------------------------------------------------------------

def nearest_rotation(H: Tensor) -> Tensor:
    """The rotation closest to H: ``argmax_{R in SO(3)} <H, R>``, for H (..., 3, 3).

    ``roma.special_procrustes`` (SVD with the reflection fix), whose backward involves only
    sums of singular values, never the differences that make the generic SVD backward blow
    up on repeated singular values; the sums vanish only for rank <= 1 inputs (coincident or
    collinear points, whose rotation about the line is undetermined), where roma damps
    ``1 / x`` to ``x / (x^2 + eps^2)`` so gradients stay finite. H is first divided by its
    (detached) Frobenius norm plus :data:`POLAR_GRAD_ABS_SCALE`: the rotation does not
    change, ``eps`` = :data:`POLAR_GRAD_REL_EPS` becomes relative to the input's scale, and
    for a vanishing H (keypoints that collapse onto a point) the gradient stays bounded by
    about ``1 / (2 eps POLAR_GRAD_ABS_SCALE)`` instead of growing as ``1 / |H|``.
    """
    scale = H.detach().flatten(-2).norm(dim=-1) + POLAR_GRAD_ABS_SCALE
    return roma.special_procrustes(H / scale[..., None, None], gradient_eps=POLAR_GRAD_REL_EPS,
                                   method="svd")


def kabsch(A: Tensor, B: Tensor, weights: Tensor | None = None) -> tuple[Tensor, Tensor]:
    """Weighted least-squares rigid fit ``R A + t ~ B`` (Kabsch / Umeyama without scale).

    A, B (..., M, 3) corresponding points, weights (..., M) non-negative or None (equal)
    -> R (..., 3, 3) with det +1, t (..., 3).

    Minimises ``sum_m w_m |R a_m + t - b_m|^2``.  Degenerate inputs give finite values and
    finite gradients: coincident or collinear points (an arbitrary but finite rotation in the
    undetermined directions, see :func:`nearest_rotation`), and all-zero weights (a row of
    weights summing to 0 falls back to equal weights).  Cost: one batched 3x3 SVD.
    """
    if A.shape != B.shape or A.shape[-1] != 3:
        raise ValueError(f"kabsch wants two (..., M, 3) tensors of one shape, "
                         f"got {tuple(A.shape)} and {tuple(B.shape)}")
    if weights is None:
        w = torch.ones(A.shape[:-1], dtype=A.dtype, device=A.device)
    else:
        w = weights.to(A.dtype).expand(A.shape[:-1])
        w = torch.where(w.sum(-1, keepdim=True) > 0, w, torch.ones_like(w))
    w = w / w.sum(-1, keepdim=True)
    ca = (w.unsqueeze(-1) * A).sum(-2)
    cb = (w.unsqueeze(-1) * B).sum(-2)
    H = torch.einsum("...mi,...m,...mj->...ij", B - cb.unsqueeze(-2), w, A - ca.unsqueeze(-2))
    R = nearest_rotation(H)
    t = cb - (R @ ca.unsqueeze(-1)).squeeze(-1)
    return R, t


# --------------------------------------------------------------------------------------------
# DOE steps
# --------------------------------------------------------------------------------------------

def aggregate_keypoints(points: Tensor, offsets: Tensor, conf: Tensor | None = None,
                        weighted: bool = True) -> Tensor:
    """Keypoints from per-point votes.

    points (B, N, 3), offsets (B, N, K, 3), conf (B, N, K) -> keypoints (B, K, 3); with
    leading dimensions on offsets and conf (an ensemble's (E, B, N, K, 3), (E, B, N, K)) the
    keypoints carry them too: (E, B, K, 3).

    ``weighted``: ``sum_n conf * (point + offset) / sum_n conf`` (the network already
    normalises conf over the points; dividing again is for safety; a keypoint whose
    confidences sum to 0 gets the plain mean).  ``weighted=False`` (or ``conf=None``): the
    plain mean of the votes (the "DOE for keypoints off" ablation).
    """
    votes = points.unsqueeze(-2) + offsets
    if not weighted or conf is None:
        return votes.mean(-3)
    w = conf.to(votes.dtype)
    w = torch.where(w.sum(-2, keepdim=True) > 0, w, torch.ones_like(w))
    return (w.unsqueeze(-1) * votes).sum(-3) / w.sum(-2).unsqueeze(-1)


@functools.lru_cache(maxsize=None)
def subset_index(K: int, device: torch.device | str = "cpu", size: int = 3) -> Tensor:
    """(C(K, size), size) int64 keypoint indices of all subsets of ``size`` keypoints, in
    itertools.combinations order."""
    if K < 3:
        raise PoseEstimationError(f"the solver bank needs at least 3 keypoints, got K={K}")
    if not 3 <= size <= K:
        raise PoseEstimationError(f"solver bank subset size must be in 3..K={K}, got {size}")
    return torch.tensor(list(itertools.combinations(range(K), size)), dtype=torch.long,
                        device=device)


def check_bank_sizes(sizes, K: int | None = None) -> tuple[int, ...]:
    """``sizes`` as a tuple of distinct subset sizes, each >= 3 (and <= K when K is given);
    raises :class:`PoseEstimationError` naming the value otherwise."""
    try:
        out = tuple(int(s) for s in sizes)
    except (TypeError, ValueError):
        raise PoseEstimationError(f"bank sizes must be integers, got {sizes!r}") from None
    if not out or len(set(out)) != len(out) or min(out) < 3 or (K is not None and max(out) > K):
        raise PoseEstimationError(f"bank sizes must be distinct subset sizes in 3..K"
                                  f"{'' if K is None else f'={K}'}, got {sizes!r}")
    return out


def solver_bank(model_kps: Tensor, pred_kps: Tensor,
                sizes: tuple[int, ...] = MINIMAL_BANK) -> tuple[Tensor, Tensor]:
    """One Kabsch pose per keypoint subset of each size in ``sizes`` (the paper's bank: 3).

    model_kps (B, K, 3) in the model frame, pred_kps (B, K, 3) in the scene
    -> R (B, C, 3, 3), t (B, C, 3), C = sum over sizes of C(K, size), size by size in the
    order given, each in ``itertools.combinations(range(K), size)`` order.
    """
    K = model_kps.shape[-2]
    Rs, ts = [], []
    for size in check_bank_sizes(sizes, K):
        idx = subset_index(K, model_kps.device, size)
        R, t = kabsch(model_kps[:, idx], pred_kps[:, idx])
        Rs.append(R)
        ts.append(t)
    if len(Rs) == 1:
        return Rs[0], ts[0]
    return torch.cat(Rs, 1), torch.cat(ts, 1)


def candidate_residuals(R: Tensor, t: Tensor, model_points: Tensor, scene_points: Tensor,
                        chunk_elements: int = CHUNK_ELEMENTS, backend: str = "auto") -> Tensor:
    """Mean nearest-model-point distance of the scene points under each candidate pose.

    R (B, C, 3, 3), t (B, C, 3), model_points (B, M, 3), scene_points (B, N, 3)
    -> residuals (B, C), metres: ``mean_n min_m |R_c m + t_c - s_n|``.

    Computed as ``min_m |m - R_c^T (s_n - t_c)|``: the N scene points are moved into each
    candidate's model frame, so the model cloud stays fixed and B*C*N nearest-neighbour
    queries against B fixed clouds remain (:func:`rede.geometry.nearest_neighbors`):
    ``backend="cdist"`` brute force, B*C*N*M distances (C = 84, N = 500, M = 1000: 42 M per
    object) in chunks of at most ``chunk_elements``; ``"kdtree"`` one cKDTree per object,
    ~C*N*log M; ``"auto"``: kdtree on CPU, cdist on GPU.  Extra memory B*C*N*3 for the moved
    points.  Differentiable w.r.t. R, t and both clouds (the argmin is piecewise constant; the
    distance is recomputed exactly from the chosen pair).
    """
    return candidate_point_distances(R, t, model_points, scene_points, chunk_elements,
                                     backend).mean(-1)


def candidate_field_residuals(R: Tensor, t: Tensor, scene_points: Tensor,
                              field: tuple[Tensor, Tensor, Tensor]) -> Tensor:
    """:func:`candidate_residuals` read from each object's distance field instead of
    nearest-neighbour queries: R (B, C, 3, 3), t (B, C, 3), scene_points (B, N, 3), field
    ``(grid (B, D, H, W), lo (B, 3), hi (B, 3))`` of the model clouds
    (:class:`rede.distance_field.FieldTable`) -> residuals (B, C), metres."""
    from rede.distance_field import field_distances

    Bn, C = R.shape[:2]
    N = scene_points.shape[-2]
    local = inverse_transform_points(R, t, scene_points.unsqueeze(1))   # (B, C, N, 3)
    return field_distances(*field, local.reshape(Bn, C * N, 3)).view(Bn, C, N).mean(-1)


def candidate_point_distances(R: Tensor, t: Tensor, model_points: Tensor,
                              scene_points: Tensor, chunk_elements: int = CHUNK_ELEMENTS,
                              backend: str = "auto") -> Tensor:
    """Per scene point, the distance to the nearest model point under each candidate pose:
    R (B, C, 3, 3), t (B, C, 3), model_points (B, M, 3), scene_points (B, N, 3) -> (B, C, N)
    metres, whose mean over N is :func:`candidate_residuals` (same backends, same gradient);
    for other reductions of the same distances."""
    Bn, C = R.shape[:2]
    N = scene_points.shape[-2]
    local = inverse_transform_points(R, t, scene_points.unsqueeze(1))   # (B, C, N, 3)
    d, _ = nearest_neighbors(local.reshape(Bn, C * N, 3), model_points, chunk_elements, backend)
    return d.view(Bn, C, N)


def pose_weights(residuals: Tensor, temperature: float = DEFAULT_TEMPERATURE) -> Tensor:
    """``softmax(-residuals / temperature)`` over candidates: residuals (B, C) -> (B, C).

    The temperature is in metres, like the residuals.  Only residual *differences* matter:
    a candidate 1 cm worse than the best gets ``exp(-0.01 / T)`` of its weight (T = 2 mm:
    0.7 %).  Correct candidates score a few mm (sensor noise, model sampling density), those
    built on an outlier keypoint one to several cm, hence the default of 2 mm; raise it for
    smoother gradients over more candidates, lower it to approach a hard arg-min.
    """
    if not temperature > 0:
        raise PoseEstimationError(f"temperature must be > 0 (metres), got {temperature}")
    return torch.softmax(-residuals / temperature, dim=-1)


def quaternion_mean(q: Tensor, weights: Tensor, reference: Tensor | None = None) -> Tensor:
    """Weighted mean of unit quaternions, independent of each quaternion's sign.

    q (B, C, 4), weights (B, C) >= 0, reference (B,) index of the quaternion whose hemisphere
    the others are flipped into (default: the largest weight) -> (B, 4) unit quaternions.
    """
    if reference is None:
        reference = weights.argmax(-1)
    q_ref = q.gather(1, reference.view(-1, 1, 1).expand(-1, 1, 4))
    sign = torch.where((q * q_ref).sum(-1) < 0, -1.0, 1.0).to(q.dtype)
    mean = ((weights * sign).unsqueeze(-1) * q).sum(1)
    return mean / safe_norm(mean).clamp_min(torch.finfo(q.dtype).tiny).unsqueeze(-1)


def aggregate_poses(R: Tensor, t: Tensor, residuals: Tensor,
                    temperature: float = DEFAULT_TEMPERATURE) -> tuple[Tensor, Tensor]:
    """Soft-weighted pose of the candidates.

    R (B, C, 3, 3), t (B, C, 3), residuals (B, C) -> R (B, 3, 3), t (B, 3).

    ``w = softmax(-residuals / temperature)`` (:func:`pose_weights`); ``t = sum_c w_c t_c``;
    rotation = normalised ``sum_c w_c q_c`` with every quaternion first flipped into the
    hemisphere of the lowest-residual candidate, so the result does not depend on quaternion
    signs.  Differentiable (the flips are piecewise constant).
    """
    w = pose_weights(residuals, temperature)
    return _aggregate(R, t, residuals, w)


def _aggregate(R: Tensor, t: Tensor, residuals: Tensor, w: Tensor) -> tuple[Tensor, Tensor]:
    q = roma.rotmat_to_unitquat(R)
    q = quaternion_mean(q, w, reference=residuals.argmin(-1))
    return roma.unitquat_to_rotmat(q), (w.unsqueeze(-1) * t).sum(-2)


def ransac_pose(model_kps: Tensor, pred_kps: Tensor, *, iterations: int = 128,
                threshold: float = 0.02,
                generator: torch.Generator | None = None) -> tuple[Tensor, Tensor, Tensor]:
    """Batched RANSAC 3D-3D baseline over K keypoint correspondences.

    model_kps (B, K, 3), pred_kps (B, K, 3) -> R (B, 3, 3), t (B, 3), inliers (B, K) bool.

    ``iterations`` random 3-subsets per object (drawn with ``generator``), Kabsch on each; a
    keypoint is an inlier when the hypothesis maps it within ``threshold`` metres of its
    prediction; the hypothesis with most inliers wins (ties: lower mean inlier error) and the
    pose is refit by Kabsch on its inliers (on all keypoints when it has fewer than 3).
    Differentiable w.r.t. the keypoints through the refit (the inlier set is constant).
    """
    Bn, K, _ = model_kps.shape
    if K < 3:
        raise PoseEstimationError(f"RANSAC needs at least 3 keypoints, got K={K}")
    if iterations < 1 or not threshold > 0:
        raise PoseEstimationError(f"RANSAC needs iterations >= 1 and threshold > 0, "
                                  f"got {iterations} and {threshold}")
    dev = generator.device if generator is not None else model_kps.device
    pick = torch.rand(Bn, iterations, K, generator=generator, device=dev).argsort(-1)[..., :3]
    pick = pick.to(model_kps.device).unsqueeze(-1).expand(Bn, iterations, 3, 3)
    A = model_kps.unsqueeze(1).expand(Bn, iterations, K, 3).gather(2, pick)
    P = pred_kps.unsqueeze(1).expand(Bn, iterations, K, 3).gather(2, pick)
    with torch.no_grad():
        Rh, th = kabsch(A.detach(), P.detach())
        err = safe_norm(transform_points(Rh, th, model_kps.detach().unsqueeze(1))
                        - pred_kps.detach().unsqueeze(1))                  # (B, H, K)
        inl = err < threshold
        count = inl.sum(-1)
        score = count.to(err.dtype) - (err * inl).sum(-1) / (threshold * K)
        best = score.argmax(-1)
        inliers = inl.gather(1, best.view(Bn, 1, 1).expand(Bn, 1, K))[:, 0]
        inliers = torch.where(inliers.sum(-1, keepdim=True) >= 3, inliers,
                              torch.ones_like(inliers))
    R, t = kabsch(model_kps, pred_kps, weights=inliers.to(model_kps.dtype))
    return R, t, inliers


# --------------------------------------------------------------------------------------------
# The whole estimator
# --------------------------------------------------------------------------------------------

@dataclass
class PoseEstimate:
    """Output of :func:`estimate_pose` (also readable as ``est["R"]``)."""

    R: Tensor                           # (B, 3, 3) model -> scene rotation
    t: Tensor                           # (B, 3) translation, metres
    keypoints: Tensor                   # (B, K, 3) aggregated keypoints in the scene
    candidates_R: Tensor | None = None  # (B, C, 3, 3) solver-bank poses (method "doe")
    candidates_t: Tensor | None = None  # (B, C, 3)
    residuals: Tensor | None = None     # (B, C) metres
    weights: Tensor | None = None       # (B, C) softmax weights, sum to 1
    inliers: Tensor | None = None       # (B, K) bool keypoint inliers (method "ransac")

    def __getitem__(self, key: str):
        return getattr(self, key)


def random_subset(points: Tensor, n: int | None,
                  generator: torch.Generator | None = None) -> Tensor:
    """A random subset of ``n`` points per batch element (all points when n is None or >= N).

    points (B, N, 3) -> (B, min(n, N), 3); without replacement, drawn with ``generator``.
    """
    Bn, N, _ = points.shape
    if n is None or n >= N:
        return points
    if n < 1:
        raise PoseEstimationError(f"point subset size must be >= 1, got {n}")
    dev = generator.device if generator is not None else points.device
    idx = torch.rand(Bn, N, generator=generator, device=dev).argsort(-1)[:, :n]
    return points.gather(1, idx.to(points.device).unsqueeze(-1).expand(Bn, n, 3))


def estimate_pose(points: Tensor, offsets: Tensor, conf: Tensor, model_kps: Tensor,
                  model_points: Tensor, *, temperature: float = DEFAULT_TEMPERATURE,
                  doe_keypoints: bool = True, doe_pose: bool = True, method: str = "doe",
                  n_residual_points: int | None = None, n_model_points: int | None = None,
                  ransac_iterations: int = 128, ransac_threshold: float = 0.02,
                  residual_backend: str = "auto", residual_grad: bool = True,
                  bank_sizes: tuple[int, ...] = MINIMAL_BANK,
                  residual_field: tuple[Tensor, Tensor, Tensor] | None = None,
                  generator: torch.Generator | None = None) -> PoseEstimate:
    """REDE pose from per-point keypoint votes.

    points (B, N, 3) the object's scene points, offsets (B, N, K, 3), conf (B, N, K),
    model_kps (B, K, 3) and model_points (B, M, 3) in the model frame -> :class:`PoseEstimate`.

    An ensemble of E networks passes offsets (E, B, N, K, 3) and conf (E, B, N, K): each
    member's keypoints are aggregated on their own, and the DOE bank holds every member's
    fits (E times the candidates, scored on the same scene points), so the residual picks
    among the members' hypotheses as among one network's; ``keypoints`` and the ``"svd"`` /
    ``"ransac"`` methods use the members' mean keypoints.

    - ``doe_keypoints``: confidence-weighted keypoints (False: plain mean of the votes).
    - ``method``: ``"doe"`` solver bank + residual-weighted aggregation (``temperature`` in
      metres, :func:`pose_weights`); ``"svd"`` one Kabsch over all K keypoints;
      ``"ransac"`` :func:`ransac_pose` (``ransac_iterations``, ``ransac_threshold`` metres).
      ``doe_pose=False`` turns ``"doe"`` into ``"svd"`` (the "DOE for pose off" ablation).
    - ``bank_sizes``: the keypoint subset sizes of the bank (:func:`solver_bank`); the
      paper's minimal bank is ``(3,)``.
    - ``n_residual_points`` / ``n_model_points``: score the candidates on a random subset of
      that many scene / model points (drawn with ``generator``; None = all) - the residual
      step costs B * C(K,3) * N nearest-neighbour queries among M points, so this is the
      speed knob; ``residual_backend`` picks how they are found (see
      :func:`candidate_residuals`).
    - ``residual_field``: ``(grid, lo, hi)`` of the model clouds' distance fields
      (:class:`rede.distance_field.FieldTable`): the residuals are read from them
      (:func:`candidate_field_residuals`, all model points; ``n_model_points`` must then be
      None) instead of found by nearest-neighbour queries.
    - ``residual_grad``: False computes the residuals without gradient (the weights are
      then constants of the backward pass, as in the published REDE code): the pose's
      gradient reaches the keypoints through the candidate poses only.  Residuals on a few
      hundred random points are noisy (resampling moves them by about a millimetre, about
      the gap between the best candidates), so their gradient is mostly noise.
    """
    if method not in METHODS:
        raise PoseEstimationError(f"unknown pose method {method!r}; choose one of {METHODS}")
    if method == "doe" and not doe_pose:
        method = "svd"
    if points.ndim != 3 or offsets.ndim not in (4, 5) \
            or offsets.shape[-4:-2] != points.shape[:2]:
        raise ValueError(f"estimate_pose wants points (B, N, 3) and offsets (B, N, K, 3) or "
                         f"(E, B, N, K, 3), got {tuple(points.shape)} and "
                         f"{tuple(offsets.shape)}")
    members = aggregate_keypoints(points, offsets, conf, weighted=doe_keypoints)
    if members.ndim == 3:                                  # one network: (B, K, 3)
        members = members.unsqueeze(0)
    kps = members.mean(0)                                  # (B, K, 3)
    model_kps = model_kps.to(kps.dtype)
    if method == "svd":
        R, t = kabsch(model_kps, kps)
        return PoseEstimate(R, t, kps)
    if method == "ransac":
        R, t, inliers = ransac_pose(model_kps, kps, iterations=ransac_iterations,
                                    threshold=ransac_threshold, generator=generator)
        return PoseEstimate(R, t, kps, inliers=inliers)
    if residual_field is not None and n_model_points is not None:
        raise ValueError("estimate_pose: a residual_field scores on all model points; "
                         "n_model_points must be None")
    banks = [solver_bank(model_kps, m, bank_sizes) for m in members]
    Rc, tc = (banks[0] if len(banks) == 1 else
              (torch.cat([b[0] for b in banks], 1), torch.cat([b[1] for b in banks], 1)))
    scene = random_subset(points, n_residual_points, generator)
    with torch.set_grad_enabled(residual_grad and torch.is_grad_enabled()):
        if residual_field is not None:
            res = candidate_field_residuals(Rc, tc, scene, residual_field)
        else:
            model = random_subset(model_points.to(kps.dtype), n_model_points, generator)
            res = candidate_residuals(Rc, tc, model, scene, backend=residual_backend)
    w = pose_weights(res, temperature)
    R, t = _aggregate(Rc, tc, res, w)
    return PoseEstimate(R, t, kps, Rc, tc, res, w)


def n_candidates(K: int, sizes: tuple[int, ...] = MINIMAL_BANK) -> int:
    """The size of the solver bank: C(K, 3), or the sum of C(K, size) over ``sizes``."""
    return sum(math.comb(K, s) for s in check_bank_sizes(sizes, K))
