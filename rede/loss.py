"""REDE's training loss: keypoint-offset regression plus a pose loss through the DOE.

``total = offset + beta * mean_b(trans_b + alpha * rot_b)`` (Hua et al., RA-L 2021; the
published code trains on ``10 * mean(0.5 d^2) + (trans + 0.01 rot)``, which weighs the pose
term far more: the recipe keeps ``beta = 0.1`` with a smooth-L1 offset loss and computes the
DOE residuals without gradient, see docs/learning.md for the runs):

- ``offset``: smooth-L1 between predicted and target point -> keypoint offsets, a plain mean
  over batch, points, keypoints and coordinates (the published code's vertex loss; its
  ``sigma = 1`` is ``smooth_l1_beta = 1.0`` metre, i.e. ``0.5 d^2`` for every realistic error);
  for a symmetric object, against the symmetry-equivalent keypoint set closest to the
  prediction (:func:`symmetric_offset_loss`, ``symmetric_offsets``);
- ``trans = |t - t_gt|`` (metres) and ``rot = |R R_gt^T - I|_F`` (dimensionless, ``2 sqrt(2)
  sin(theta / 2)`` for a rotation error ``theta``), with ``(R, t)`` the DOE's pose, which
  maps model points to the camera, ``s = R m + t``.

Symmetric objects: a pose that is right up to the object's symmetry costs nothing.

- With ``sym_transforms (B, S, 4, 4)`` (model -> model, metres, identity included; rows masked
  out by ``sym_mask (B, S)`` are padding) a symmetric sample whose set holds at least two
  transforms takes ``min_s trans_s + alpha rot_s`` against the equivalent ground truths
  ``(R_gt S_R, t_gt + R_gt S_t)``.
- Otherwise (no transforms, or only the identity: continuous symmetries are not listed) the
  rotation term is the ADD-S-style ``sqrt(3) * rms_i min_j |R c_i - R_gt c_j| / rho`` over the
  model points ``c`` centred on their centroid, ``rho`` their RMS radius, and the translation
  term is the centroid's error ``|(R m0 + t) - (R_gt m0 + t_gt)|`` (any symmetry of a shape
  fixes its centroid ``m0``; equal to ``|t - t_gt|`` when the model origin is the centroid).
  The ``sqrt(3) / rho`` scale makes it equal ``|R R_gt^T - I|_F`` when nearest neighbours are
  the true correspondences and the points' second moment is isotropic, since then
  ``mean_i |dR c_i - c_i|^2 = rho^2 |dR - I|_F^2 / 3``.

The pose is an input, so this module does not depend on the solver (:mod:`rede.doe`).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import Tensor

from rede.geometry import nearest_neighbors, safe_norm, transform_points

#: Added to the confidences' sum in :func:`confidence_loss` (bounds its gradient).
CONFIDENCE_EPS = 1e-4


@dataclass
class LossConfig:
    """Weights of the REDE loss."""
    alpha: float = field(default=0.01, metadata={
        "help": "weight of the rotation term inside the pose loss"})
    beta: float = field(default=0.1, metadata={
        "help": "weight of the pose loss relative to the offset loss"})
    smooth_l1_beta: float = field(default=1.0, metadata={
        "help": "smooth-L1 threshold in metres (quadratic below, linear above; 0 = L1)"})
    use_pose_loss: bool = field(default=True, metadata={
        "help": "add the pose loss (needs the DOE pose); off = offset loss only"})
    symmetric_offsets: bool = field(default=True, metadata={
        "help": "symmetric objects: offsets to the keypoints of the symmetry-equivalent pose "
                "that the prediction is closest to (off: always the annotated pose's)"})
    confidence_weight: float = field(default=0.0, metadata={
        "help": "weight of the confidence loss: the error of the confidence-weighted "
                "keypoints with the votes held fixed, so that it trains the confidences "
                "alone to favour accurate votes (0: off; the confidences then learn only "
                "through the pose loss)"})

    def __post_init__(self):
        for name in ("alpha", "beta", "smooth_l1_beta", "confidence_weight"):
            if getattr(self, name) < 0:
                raise ValueError(f"LossConfig.{name} must be >= 0, got {getattr(self, name)}")


def offset_loss(offsets: Tensor, targets: Tensor, smooth_l1_beta: float = 1.0) -> Tensor:
    """Mean smooth-L1 over every element: offsets, targets (B, N, K, 3) -> scalar."""
    if offsets.shape != targets.shape:
        raise ValueError(f"offset_loss: prediction {tuple(offsets.shape)} and target "
                         f"{tuple(targets.shape)} differ")
    return F.smooth_l1_loss(offsets, targets.to(offsets.dtype), beta=smooth_l1_beta)


def keypoint_offsets(keypoints: Tensor, R: Tensor, t: Tensor, points: Tensor) -> Tensor:
    """The offset targets: from each scene point to each posed model keypoint.

    keypoints (..., K, 3) model frame, R (..., 3, 3), t (..., 3) camera from model, points
    (..., N, 3) camera (leading dims broadcast) -> (..., N, K, 3), ``(R kp + t) - point``.
    Training computes them per batch from the batch's poses, not per sample in the data set.
    """
    return transform_points(R, t, keypoints).unsqueeze(-3) - points.unsqueeze(-2)


def _moved_keypoints(keypoints: Tensor, T: Tensor) -> Tensor:
    """Model keypoints (..., K, 3) moved by a model -> model transform T (..., 4, 4)."""
    return transform_points(T[..., :3, :3], T[..., :3, 3], keypoints)


def _offset_targets(keypoints: Tensor, T: Tensor, R: Tensor, t: Tensor,
                    points: Tensor) -> Tensor:
    """:func:`keypoint_offsets` of the model keypoints moved by a model -> model transform
    T (..., 4, 4) first: ``R (T kp) + t - point``, (..., N, K, 3)."""
    return keypoint_offsets(_moved_keypoints(keypoints, T), R, t, points)


def symmetric_offset_loss(offsets: Tensor, points: Tensor, keypoints: Tensor, R_gt: Tensor,
                          t_gt: Tensor, sym_transforms: Tensor, sym_mask: Tensor,
                          smooth_l1_beta: float = 1.0) -> Tensor:
    """The offset loss against the closest of the symmetry-equivalent keypoint sets.

    offsets (B, N, K, 3) predicted, points (B, N, 3) camera metres, keypoints (B, K, 3) model
    frame, R_gt (B, 3, 3), t_gt (B, 3), sym_transforms (B, S, 4, 4) model -> model (identity
    first; for a continuous symmetry, rotations about its axis in steps), sym_mask (B, S) bool
    -> scalar: ``mean_b min_s mean smooth_l1(offsets, targets_s)`` with
    ``targets_s = R_gt (S_R kp + S_t) + t_gt - point``.  A pose that is right up to the
    object's symmetry is then right for the votes too: without it, the votes of a symmetric
    object are pulled towards the average of its equivalent keypoint sets, its centre.  With
    only the identity in every row this is :func:`offset_loss`.

    The minimum's gradient is that of its argmin, so the argmin is found without gradient,
    over the rows with a symmetry only, and the loss is taken once, against each sample's
    chosen targets: the same value and gradient as differentiating through all ``S`` sets,
    without keeping ``S`` copies of the (B, N, K, 3) votes for the backward pass (with a
    continuous symmetry in the batch, S is 36).  The argmin compares the votes ``point +
    offset`` with each posed keypoint set (``offset - target = vote - keypoint``, equal up
    to float rounding), one row at a time, so that each row's (S, N, K, 3) differences stay
    in the CPU's cache: 3x faster than all rows' targets at once.
    """
    dtype = offsets.dtype
    kp = keypoints.to(dtype)
    R, t = R_gt.to(dtype), t_gt.to(dtype)
    pts = points.to(dtype)
    T = sym_transforms.to(device=offsets.device, dtype=dtype)
    sym_mask = sym_mask.to(offsets.device).bool()

    everyone = torch.arange(offsets.shape[0], device=offsets.device)
    choice = torch.zeros_like(everyone)
    rows = sym_mask[:, 1:].any(dim=1).nonzero().squeeze(1)
    if rows.numel():
        with torch.no_grad():
            used = int(sym_mask[rows].sum(1).max())   # real rows come first: drop the padding
            posed = transform_points(R[rows, None], t[rows, None],                # (b, S, K, 3)
                                     _moved_keypoints(kp[rows, None], T[rows, :used]))
            votes = offsets.detach()[rows] + pts[rows].unsqueeze(-2)             # (b, N, K, 3)
            per = torch.stack([
                F.smooth_l1_loss(v.unsqueeze(0).expand(used, -1, -1, -1),
                                 p.unsqueeze(1).expand(-1, v.shape[0], -1, -1),
                                 beta=smooth_l1_beta, reduction="none").mean(dim=(1, 2, 3))
                for v, p in zip(votes, posed)])                                  # (b, S)
            per = torch.where(sym_mask[rows, :used], per, torch.full_like(per, torch.inf))
            choice[rows] = per.argmin(dim=1)
    chosen = _offset_targets(kp, T[everyone, choice], R, t, pts)              # (B, N, K, 3)
    return F.smooth_l1_loss(offsets, chosen.detach(), beta=smooth_l1_beta)


def rotation_distance(R: Tensor, R_gt: Tensor) -> Tensor:
    """``|R R_gt^T - I|_F``: R, R_gt (..., 3, 3) -> (...) (finite gradient at 0)."""
    eye = torch.eye(3, dtype=R.dtype, device=R.device)
    return safe_norm((R @ R_gt.transpose(-1, -2) - eye).flatten(-2))


def symmetric_rotation_distance(R: Tensor, R_gt: Tensor, model_points: Tensor) -> Tensor:
    """ADD-S-style rotation error scaled like :func:`rotation_distance` (see module docstring).

    R, R_gt (B, 3, 3), model_points (B, M, 3) -> (B,).
    """
    centred = model_points - model_points.mean(dim=1, keepdim=True)
    rho = centred.square().sum(-1).mean(-1).clamp_min(1e-12).sqrt()
    pred = centred @ R.transpose(-1, -2)
    gt = centred @ R_gt.transpose(-1, -2)
    dist, _ = nearest_neighbors(pred, gt.detach())
    return 3.0 ** 0.5 * _safe_sqrt(dist.square().mean(-1)) / rho


def _safe_sqrt(x: Tensor) -> Tensor:
    pos = x > 0
    return torch.where(pos, torch.where(pos, x, torch.ones_like(x)).sqrt(), torch.zeros_like(x))


def pose_terms(R: Tensor, t: Tensor, R_gt: Tensor, t_gt: Tensor, symmetric: Tensor,
               model_points: Tensor, alpha: float = 0.01, sym_transforms: Tensor | None = None,
               sym_mask: Tensor | None = None) -> tuple[Tensor, Tensor]:
    """Per-sample translation and rotation terms of the pose loss, symmetry-aware.

    R, R_gt (B, 3, 3), t, t_gt (B, 3), symmetric (B,) bool, model_points (B, M, 3),
    sym_transforms (B, S, 4, 4) or None, sym_mask (B, S) bool or None -> (trans (B,), rot (B,)).
    ``alpha`` only picks the best symmetry transform (``min_s trans_s + alpha rot_s``).
    """
    B = R.shape[0]
    R_gt, t_gt = R_gt.to(R.dtype), t_gt.to(t.dtype)
    symmetric = symmetric.reshape(B).bool().to(R.device)
    trans = safe_norm(t - t_gt)
    rot = rotation_distance(R, R_gt)
    discrete = torch.zeros_like(symmetric)
    if sym_transforms is not None:
        S = sym_transforms.shape[1]
        if sym_transforms.shape != (B, S, 4, 4):
            raise ValueError(f"pose_terms: sym_transforms must be (B, S, 4, 4) with B = {B}, "
                             f"got {tuple(sym_transforms.shape)}")
        mask = torch.ones(B, S, dtype=torch.bool, device=R.device) if sym_mask is None \
            else sym_mask.reshape(B, S).bool().to(R.device)
        discrete = symmetric & (mask.sum(-1) >= 2)
        if bool(discrete.any()):
            T = sym_transforms.to(R.dtype)
            R_eq = R_gt.unsqueeze(1) @ T[..., :3, :3]                              # (B, S, 3, 3)
            t_eq = t_gt.unsqueeze(1) + (R_gt.unsqueeze(1) @ T[..., :3, 3:]).squeeze(-1)
            trans_s = safe_norm(t.unsqueeze(1) - t_eq)
            rot_s = rotation_distance(R.unsqueeze(1), R_eq)
            cost = torch.where(mask, trans_s + alpha * rot_s, torch.full_like(trans_s, torch.inf))
            best = cost.argmin(-1, keepdim=True)
            trans = torch.where(discrete, trans_s.gather(1, best).squeeze(1), trans)
            rot = torch.where(discrete, rot_s.gather(1, best).squeeze(1), rot)
    nearest = symmetric & ~discrete
    if bool(nearest.any()):
        idx = nearest.nonzero().squeeze(1)
        m = model_points[idx].to(R.dtype)
        m0 = m.mean(dim=1)                                                          # (b, 3)
        c_pred = (R[idx] @ m0.unsqueeze(-1)).squeeze(-1) + t[idx]
        c_gt = (R_gt[idx] @ m0.unsqueeze(-1)).squeeze(-1) + t_gt[idx]
        trans = trans.index_put((idx,), safe_norm(c_pred - c_gt))
        rot = rot.index_put((idx,), symmetric_rotation_distance(R[idx], R_gt[idx], m))
    return trans, rot


def confidence_loss(points: Tensor, offsets: Tensor, conf: Tensor, kp_targets: Tensor,
                    symmetric: Tensor) -> Tensor:
    """Mean distance (metres) between the confidence-weighted keypoints and the true ones,
    with the votes detached: its gradient reaches the confidences only, and favours the
    points whose votes land nearest the truth.

    points (B, N, 3), offsets / kp_targets (B, N, K, 3), conf (B, N, K) >= 0, symmetric (B,)
    bool -> scalar. Symmetric samples are left out (their votes may rightly point at a
    symmetry-equivalent keypoint set); 0 when every sample is symmetric, still tied to
    ``conf`` (with a zero gradient) so that every step reaches the confidence head: under
    torchrun, DistributedDataParallel without ``find_unused_parameters`` needs every
    parameter in every process's graph.
    """
    votes = (points.unsqueeze(-2) + offsets).detach()                     # (B, N, K, 3)
    truth = (points.unsqueeze(-2) + kp_targets.to(points.dtype)).mean(-3)  # (B, K, 3)
    # the network's confidences already sum to about 1 over the points; the added 1e-4 keeps
    # the gradient bounded where they all vanish (saturated sigmoids)
    w = conf / (conf.sum(-2, keepdim=True) + CONFIDENCE_EPS)
    err = safe_norm((w.unsqueeze(-1) * votes).sum(-3) - truth)            # (B, K)
    keep = ~symmetric.to(torch.bool)
    return err[keep].mean() if bool(keep.any()) else conf.sum() * 0.0


def rede_loss(offsets: Tensor, kp_targets: Tensor | None, R: Tensor | None, t: Tensor | None,
              R_gt: Tensor, t_gt: Tensor, symmetric: Tensor, model_points: Tensor,
              cfg: LossConfig | None = None, sym_transforms: Tensor | None = None,
              sym_mask: Tensor | None = None, offset_symmetries: dict | None = None,
              points: Tensor | None = None, conf: Tensor | None = None
              ) -> dict[str, Tensor]:
    """The REDE loss for a batch.

    offsets, kp_targets (B, N, K, 3) metres; R, R_gt (B, 3, 3); t, t_gt (B, 3) metres (``R``,
    ``t`` may be None when ``cfg.use_pose_loss`` is off); symmetric (B,) bool; model_points
    (B, M, 3) model frame, metres; sym_transforms (B, S, 4, 4) / sym_mask (B, S): see
    :func:`pose_terms`; ``offset_symmetries``: {"points" (B, N, 3), "keypoints" (B, K, 3),
    "transforms" (B, S', 4, 4), "mask" (B, S')} for :func:`symmetric_offset_loss` (used when
    ``cfg.symmetric_offsets``; None: the plain offset loss); ``points`` (B, N, 3) and
    ``conf`` (B, N, K): for :func:`confidence_loss` (needed when ``cfg.confidence_weight >
    0``) -> dict of scalars ``total, offset, pose, trans, rot, confidence`` (pose, trans,
    rot: batch means, zero when no pose is given; confidence zero when off).

    ``kp_targets`` may be None where ``offset_symmetries`` is given: they are then computed
    (:func:`keypoint_offsets` of its points and keypoints at the true pose) only if a term
    reads them, which the symmetric offset loss without the confidence loss does not.
    """
    cfg = cfg or LossConfig()
    o = offset_symmetries
    symmetric_path = (cfg.symmetric_offsets and o is not None
                      and bool(o["mask"][:, 1:].any()))       # else: the plain targets
    if kp_targets is None:
        if o is None:
            raise ValueError("rede_loss: kp_targets None needs offset_symmetries (the points "
                             "and keypoints to compute them from)")
        if not symmetric_path or cfg.confidence_weight > 0:  # a term reads them: once
            kp_targets = keypoint_offsets(o["keypoints"], R_gt, t_gt, o["points"])
    if symmetric_path:
        off = symmetric_offset_loss(offsets, o["points"], o["keypoints"], R_gt, t_gt,
                                    o["transforms"], o["mask"], cfg.smooth_l1_beta)
    else:
        off = offset_loss(offsets, kp_targets, cfg.smooth_l1_beta)
    zero = off.new_zeros(())
    conf_term = zero
    if cfg.confidence_weight > 0:
        if points is None or conf is None:
            raise ValueError("rede_loss: confidence_weight > 0 needs the points and the confidences")
        conf_term = confidence_loss(points, offsets, conf, kp_targets, symmetric)
    base = off + cfg.confidence_weight * conf_term
    if R is None or t is None:
        if cfg.use_pose_loss:
            raise ValueError("rede_loss: use_pose_loss is on but no pose (R, t) was given")
        return {"total": base, "offset": off, "pose": zero, "trans": zero, "rot": zero,
                "confidence": conf_term}
    trans, rot = pose_terms(R, t, R_gt, t_gt, symmetric, model_points, cfg.alpha,
                            sym_transforms, sym_mask)
    trans, rot = trans.mean(), rot.mean()
    pose = trans + cfg.alpha * rot
    total = base + cfg.beta * pose if cfg.use_pose_loss else base
    return {"total": total, "offset": off, "pose": pose, "trans": trans, "rot": rot,
            "confidence": conf_term}
