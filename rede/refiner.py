"""DenseFusion's iterative pose refiner for REDE (Wang et al., CVPR 2019, section 3.4).

Given a pose estimate ``(R, t)`` (model -> camera, ``s = R m + t``) of an object, its scene
points ``points (B, N, 3)`` (camera frame, metres) and their per-point colour embedding
``embedding (B, N, E)`` (:meth:`rede.network.REDENet.embed`, detached from the estimator),
one refinement iteration

1. moves the points into the current estimate's object frame, ``x = R^T (p - t)``;
2. encodes ``(x, embedding)`` with a two-level PointNet / colour fusion whose per-point
   features are average-pooled into one global feature (:class:`RefinerFeat`);
3. predicts, with per-object heads on the global feature, a residual pose ``(dR, dt)``:
   a quaternion (normalised; initialised near the identity) and a translation in metres
   (inputs and output translation in units of ``point_scale`` = 0.1 m inside the network).

**Which frame the residual lives in.**  The residual is the pose of the model *in the
current estimate's object frame* (DenseFusion trains it against the target points moved
into that frame): ``dR m + dt ~ R^T (R_gt m + t_gt - t)``.  Multiplying out,
``R_gt m + t_gt ~ R (dR m + dt) + t``, so the refined pose is the right-composition

    ``R <- R @ dR``,   ``t <- R @ dt + t``          (:func:`compose_pose`)

i.e. ``T <- T @ dT`` for 4x4 matrices (DenseFusion's ``my_mat_final = my_mat @ my_mat_2``).
The exact residual is ``dR = R^T R_gt``, ``dt = R^T (t_gt - t)`` (:func:`exact_residual`).

Training (:func:`train_refiner_step`): every iteration's composed pose is scored by
:func:`refiner_loss` (ADD, ADD-S for symmetric objects) and back-propagated on its own, the
pose being detached between iterations (DenseFusion).  DenseFusion starts training the
refiner once the estimator's validation ADD(-S) falls below ``refine_margin`` (0.013 m on
YCB-Video); :class:`RefinerConfig` stores the value for the training loop.  Without a trained
estimator, :func:`perturb_poses` makes initial poses from the ground truth.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Optional

import roma
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from rede.geometry import (
    inverse_transform_points,
    nearest_neighbors,
    safe_norm,
    transform_points,
)
from rede.network import PerObjectLinear, fill_preset

#: Feature sizes of each preset; ``None`` fields of :class:`RefinerConfig` take these.
#: ``"densefusion"`` is DenseFusion's PoseRefineNet (3/32 -> 64 -> 128, 384 -> 512 -> 1024,
#: heads 1024 -> 512 -> 128 -> 4 | 3); ``"light"`` a narrower copy for CPU training.
PRESETS: dict[str, dict] = {
    "light": dict(point_dims=(64, 128), fusion_dim=256, global_dim=512, head_dims=(256, 128)),
    "densefusion": dict(point_dims=(64, 128), fusion_dim=512, global_dim=1024,
                        head_dims=(512, 128)),
}

#: Scale of the rotation head's last-layer initial weights relative to nn.Linear's default,
#: so that the untrained refiner outputs (almost) the identity rotation.  The translation head
#: keeps the default scale: its output is in metres, and scaled down its gradients fall to
#: the size of Adam's ``eps`` and it hardly learns.
ROT_INIT_SCALE = 1e-2


class RefinerError(ValueError):
    """Inconsistent refiner inputs or configuration (the message names the value)."""


@dataclass
class RefinerConfig:
    """Architecture and schedule of :class:`PoseRefiner`; ``None`` sizes take the preset's."""
    preset: str = field(default="light", metadata={
        "help": "feature sizes: 'light' (CPU) or 'densefusion' (the paper's PoseRefineNet)",
        "choices": tuple(PRESETS)})
    iterations: int = field(default=2, metadata={
        "help": "refinement iterations (DenseFusion: 2)"})
    n_objects: int = field(default=21, metadata={"help": "number of objects (per-object heads)"})
    emb_dim: int = field(default=32, metadata={
        "help": "channels of the colour embedding (the estimator's emb_dim)"})
    point_dims: Optional[tuple[int, int]] = field(default=None, metadata={
        "help": "PointNet / colour widths at the two fusion levels"})
    fusion_dim: Optional[int] = field(default=None, metadata={
        "help": "width of the per-point layer before the global feature"})
    global_dim: Optional[int] = field(default=None, metadata={
        "help": "width of the average-pooled global feature"})
    head_dims: Optional[tuple[int, ...]] = field(default=None, metadata={
        "help": "hidden widths of the rotation and translation heads"})
    point_scale: float = field(default=0.1, metadata={
        "help": "length unit of the refiner's input points and output translation (metres)"})
    refine_margin: float = field(default=0.013, metadata={
        "help": "start training the refiner once the estimator's validation ADD(-S) is "
                "below this (metres; DenseFusion's YCB-Video setting)"})

    def resolved(self) -> "RefinerConfig":
        """A copy with every ``None`` size filled from :data:`PRESETS` (and validated)."""
        cfg = fill_preset(self, PRESETS, RefinerError)
        if cfg.iterations < 0 or cfg.n_objects < 1 or cfg.emb_dim < 1:
            raise RefinerError(f"RefinerConfig: iterations ({cfg.iterations}) must be >= 0, "
                               f"n_objects ({cfg.n_objects}) and emb_dim ({cfg.emb_dim}) >= 1")
        if len(cfg.point_dims) != 2 or not cfg.head_dims:
            raise RefinerError("RefinerConfig: point_dims needs 2 widths and head_dims at least 1")
        if not cfg.point_scale > 0:
            raise RefinerError(f"RefinerConfig.point_scale must be > 0 m, got {cfg.point_scale}")
        if not cfg.refine_margin > 0:
            raise RefinerError(f"RefinerConfig.refine_margin must be > 0 m, "
                               f"got {cfg.refine_margin}")
        return cfg


# --------------------------------------------------------------------------------------------
# pose algebra
# --------------------------------------------------------------------------------------------

def compose_pose(R: Tensor, t: Tensor, dR: Tensor, dt: Tensor) -> tuple[Tensor, Tensor]:
    """Apply a residual given in the current estimate's object frame: ``T @ dT``.

    R, dR (B, 3, 3), t, dt (B, 3) -> (R @ dR (B, 3, 3), R @ dt + t (B, 3)).
    """
    return R @ dR, (R @ dt.unsqueeze(-1)).squeeze(-1) + t


def exact_residual(R: Tensor, t: Tensor, R_gt: Tensor, t_gt: Tensor) -> tuple[Tensor, Tensor]:
    """The residual that :func:`compose_pose` turns ``(R, t)`` into ``(R_gt, t_gt)``.

    (B, 3, 3), (B, 3), (B, 3, 3), (B, 3) -> (dR = R^T R_gt, dt = R^T (t_gt - t)).
    """
    Rt = R.transpose(-1, -2)
    return Rt @ R_gt, (Rt @ (t_gt - t).unsqueeze(-1)).squeeze(-1)


def quaternion_to_rotmat(q: Tensor) -> Tensor:
    """Unnormalised XYZW quaternions (roma's convention) -> rotations: (..., 4) -> (..., 3, 3).

    Normalised with a gradient-safe norm; an all-zero quaternion maps to the identity.
    """
    n = safe_norm(q)
    ok = (n > 0).unsqueeze(-1)
    identity = torch.zeros_like(q)
    identity[..., 3] = 1.0
    q = torch.where(ok, q / torch.where(ok, n.unsqueeze(-1), torch.ones_like(q)), identity)
    return roma.unitquat_to_rotmat(q)


def perturb_poses(R: Tensor, t: Tensor, rot_deg: float, trans_m: float,
                  generator: torch.Generator | None = None,
                  fixed: bool = False) -> tuple[Tensor, Tensor]:
    """Random pose errors around ``(R, t)``, for training or testing without an estimator.

    R (B, 3, 3), t (B, 3) -> (R', t') with ``R' = R @ Rot(axis, angle)`` (a rotation about
    the model origin by a uniformly random axis) and ``t' = t + dir * dist`` (uniformly random
    direction).  ``fixed``: ``angle = rot_deg`` and ``dist = trans_m`` exactly; otherwise each
    uniform in ``[0, rot_deg]`` degrees / ``[0, trans_m]`` metres.  Drawn with ``generator``
    (on its device), returned on ``R``'s device and dtype.
    """
    if rot_deg < 0 or trans_m < 0:
        raise RefinerError(f"perturb_poses: rot_deg ({rot_deg}) and trans_m ({trans_m}) "
                           f"must be >= 0")
    B = R.shape[0]
    dev = generator.device if generator is not None else R.device

    def draw(*shape):
        return torch.randn(*shape, generator=generator, device=dev, dtype=torch.float64)

    def magnitude(scale):
        u = torch.ones(B, 1, dtype=torch.float64, device=dev) if fixed else \
            torch.rand(B, 1, generator=generator, device=dev, dtype=torch.float64)
        return scale * u

    axis, direction = F.normalize(draw(B, 3), dim=-1), F.normalize(draw(B, 3), dim=-1)
    rotvec = axis * magnitude(math.radians(rot_deg))
    dR = roma.rotvec_to_rotmat(rotvec).to(device=R.device, dtype=R.dtype)
    dt = (direction * magnitude(trans_m)).to(device=t.device, dtype=t.dtype)
    return R @ dR, t + dt


# --------------------------------------------------------------------------------------------
# the network
# --------------------------------------------------------------------------------------------

class RefinerFeat(nn.Module):
    """DenseFusion's ``PoseRefineNetFeat``: x (B, N, 3), emb (B, N, E) -> global (B, G).

    ``g1 = relu(W x), c1 = relu(W emb)`` (p0 each), ``g2, c2`` (p1 each) from them, then
    ``cat(g1, c1, g2, c2)`` through two per-point layers and an average over the points (so
    ``N`` may change between calls).  Unlike the estimator's feature, the points are not
    centred: in the current object frame their offset from the origin is the signal.
    """

    def __init__(self, emb_dim: int, point_dims: tuple[int, int], fusion_dim: int,
                 global_dim: int):
        super().__init__()
        p0, p1 = point_dims
        self.geo1, self.col1 = nn.Linear(3, p0), nn.Linear(emb_dim, p0)
        self.geo2, self.col2 = nn.Linear(p0, p1), nn.Linear(p0, p1)
        self.fuse1 = nn.Linear(2 * p0 + 2 * p1, fusion_dim)
        self.fuse2 = nn.Linear(fusion_dim, global_dim)

    def forward(self, xyz: Tensor, emb: Tensor) -> Tensor:
        g1, c1 = F.relu(self.geo1(xyz)), F.relu(self.col1(emb))
        g2, c2 = F.relu(self.geo2(g1)), F.relu(self.col2(c1))
        x = F.relu(self.fuse1(torch.cat([g1, c1, g2, c2], dim=-1)))
        return F.relu(self.fuse2(x)).mean(dim=1)


class GlobalHead(nn.Module):
    """MLP on the global feature ending in a per-object layer: (B, G), obj (B,) -> (B, out)."""

    def __init__(self, c_in: int, hidden: tuple[int, ...], n_objects: int, bias: Tensor,
                 init_scale: float = 1.0):
        super().__init__()
        dims = (c_in, *hidden)
        self.hidden = nn.ModuleList(nn.Linear(a, b) for a, b in zip(dims[:-1], dims[1:]))
        self.last = PerObjectLinear(n_objects, dims[-1], bias.numel())
        with torch.no_grad():
            self.last.weight.mul_(init_scale)
            self.last.bias.copy_(bias.expand_as(self.last.bias))

    def forward(self, x: Tensor, obj: Tensor) -> Tensor:
        for layer in self.hidden:
            x = F.relu(layer(x))
        return self.last(x.unsqueeze(1), obj).squeeze(1)


class PoseRefiner(nn.Module):
    """DenseFusion's PoseRefineNet with per-object heads (objects may be mixed in a batch)."""

    def __init__(self, cfg: RefinerConfig | None = None):
        super().__init__()
        cfg = (cfg or RefinerConfig()).resolved()
        self.cfg = cfg
        self.feat = RefinerFeat(cfg.emb_dim, cfg.point_dims, cfg.fusion_dim, cfg.global_dim)
        self.rot_head = GlobalHead(cfg.global_dim, cfg.head_dims, cfg.n_objects,
                                   torch.tensor([0.0, 0.0, 0.0, 1.0]),     # XYZW identity
                                   ROT_INIT_SCALE)
        self.trans_head = GlobalHead(cfg.global_dim, cfg.head_dims, cfg.n_objects,
                                     torch.zeros(3))

    def forward(self, points: Tensor, embedding: Tensor, obj_index: Tensor
                ) -> tuple[Tensor, Tensor]:
        """Residual pose of the model in the current estimate's object frame.

        points (B, N, 3) scene points already moved into that frame (``R^T (p - t)``, metres),
        embedding (B, N, E), obj_index (B,) int64 in ``[0, n_objects)`` ->
        (dR (B, 3, 3), dt (B, 3) metres) in the parameters' dtype; compose with
        :func:`compose_pose`.
        """
        B, N = points.shape[:2]
        if points.shape != (B, N, 3) or embedding.shape != (B, N, self.cfg.emb_dim):
            raise RefinerError(f"PoseRefiner: want points (B, N, 3) and embedding (B, N, "
                               f"{self.cfg.emb_dim}), got {tuple(points.shape)} and "
                               f"{tuple(embedding.shape)}")
        obj = obj_index.reshape(-1).long().to(points.device)
        if obj.shape[0] != B:
            raise RefinerError(f"PoseRefiner: obj_index must hold {B} indices, "
                               f"got {tuple(obj_index.shape)}")
        if B and (int(obj.min()) < 0 or int(obj.max()) >= self.cfg.n_objects):
            raise RefinerError(f"PoseRefiner: obj_index outside [0, {self.cfg.n_objects}): "
                               f"{obj.tolist()}")
        scale, dtype = self.cfg.point_scale, self.feat.geo1.weight.dtype
        g = self.feat(points.to(dtype) / scale, embedding.to(dtype))
        return quaternion_to_rotmat(self.rot_head(g, obj)), self.trans_head(g, obj) * scale


# --------------------------------------------------------------------------------------------
# refinement, loss, training step
# --------------------------------------------------------------------------------------------

def refine_iterations(refiner: nn.Module, points: Tensor, embedding: Tensor, R: Tensor,
                      t: Tensor, obj_index: Tensor, iterations: int,
                      detach: bool = True) -> list[tuple[Tensor, Tensor]]:
    """The pose after each of ``iterations`` refinement steps (see :func:`refine`).

    -> list of ``iterations`` pairs (R (B, 3, 3), t (B, 3)).  ``detach``: each step starts
    from the previous pose detached (DenseFusion's training), so a step's pose carries the
    gradient of its own refiner pass only; the embedding is always detached.
    """
    if iterations < 0:
        raise RefinerError(f"refine: iterations must be >= 0, got {iterations}")
    emb = embedding.detach()
    out = []
    for _ in range(iterations):
        if detach:
            R, t = R.detach(), t.detach()
        dR, dt = refiner(inverse_transform_points(R, t, points), emb, obj_index)
        R, t = compose_pose(R, t, dR.to(R.dtype), dt.to(t.dtype))
        out.append((R, t))
    return out


def refine(refiner: nn.Module, points: Tensor, embedding: Tensor, R: Tensor, t: Tensor,
           obj_index: Tensor, iterations: int = 2) -> tuple[Tensor, Tensor]:
    """Refine a pose ``iterations`` times: each step moves ``points`` into the current object
    frame, predicts the residual there and composes it, ``R <- R dR``, ``t <- R dt + t``.

    refiner (:class:`PoseRefiner` or any module ``(x, emb, obj) -> (dR, dt)``), points
    (B, N, 3) camera frame, embedding (B, N, E) (detached here), R (B, 3, 3), t (B, 3),
    obj_index (B,) -> refined (R, t).  Run it under ``torch.no_grad()`` at inference.
    """
    steps = refine_iterations(refiner, points, embedding, R, t, obj_index, iterations,
                              detach=False)
    return steps[-1] if steps else (R, t)


def refiner_distances(R: Tensor, t: Tensor, R_gt: Tensor, t_gt: Tensor, model_points: Tensor,
                      symmetric: Tensor | bool) -> Tensor:
    """Per-sample ADD, or ADD-S where ``symmetric``, differentiable w.r.t. (R, t).

    R, R_gt (B, 3, 3), t, t_gt (B, 3), model_points (B, M, 3), symmetric (B,) bool or a bool
    -> (B,) metres.  ADD-S here is DenseFusion's refiner loss: the mean over the *estimated*
    points of the distance to the nearest ground-truth point (every estimated point gets a
    gradient; :func:`rede.metrics.adds` queries the other way).  Distances use a
    gradient-safe norm, so a pose at the ground truth has a finite (zero) gradient.
    """
    B = R.shape[0]
    model_points = model_points.to(R.dtype)
    if model_points.ndim == 2:
        model_points = model_points.expand(B, *model_points.shape)
    pred = transform_points(R, t, model_points)
    gt = transform_points(R_gt.to(R.dtype), t_gt.to(t.dtype), model_points)
    d = safe_norm(pred - gt).mean(-1)
    sym = torch.as_tensor(symmetric, device=R.device).reshape(-1).bool().expand(B)
    if bool(sym.any()):
        idx = sym.nonzero().squeeze(1)
        dist, _ = nearest_neighbors(pred[idx], gt[idx].detach())
        d = d.index_put((idx,), dist.mean(-1))
    return d


def refiner_loss(R: Tensor, t: Tensor, R_gt: Tensor, t_gt: Tensor, model_points: Tensor,
                 symmetric: Tensor | bool) -> Tensor:
    """Batch mean of :func:`refiner_distances` (ADD / ADD-S, metres) -> scalar."""
    return refiner_distances(R, t, R_gt, t_gt, model_points, symmetric).mean()


def train_refiner_step(refiner: nn.Module, optimizer: torch.optim.Optimizer, batch: dict,
                       R_init: Tensor, t_init: Tensor, embedding: Tensor,
                       cfg: RefinerConfig | None = None) -> dict:
    """One optimisation step of the refiner on a batch.

    batch: a collated :class:`rede.data.PoseDataset` batch (uses ``points (B, N, 3)``,
    ``R``, ``t``, ``model_points (B, M, 3)``, ``obj_index (B,)``, ``symmetric (B,)``);
    R_init (B, 3, 3), t_init (B, 3): the estimator's (or :func:`perturb_poses`') poses;
    embedding (B, N, E) the estimator's colour embedding (detached here).  Each of
    ``cfg.iterations`` iterations starts from the previous pose detached, its
    :func:`refiner_loss` is back-propagated on its own (gradients summed), then one
    ``optimizer.step()``.  Inputs are moved to the refiner's device.

    -> dict: ``loss`` (mean over iterations, float), ``losses`` (per iteration, floats),
    ``R``, ``t`` (the final poses, detached).
    """
    cfg = cfg or getattr(refiner, "cfg", None) or RefinerConfig()
    if cfg.iterations < 1:
        raise RefinerError(f"train_refiner_step: iterations must be >= 1, got {cfg.iterations}")
    p = next(refiner.parameters())
    dev, dtype = p.device, p.dtype

    def get(x):
        return x.to(device=dev, dtype=dtype) if x.is_floating_point() else x.to(dev)

    points, model_points = get(batch["points"]), get(batch["model_points"])
    R_gt, t_gt = get(batch["R"]), get(batch["t"])
    obj, sym = batch["obj_index"].to(dev), batch["symmetric"].to(dev)
    R, t, emb = get(R_init).detach(), get(t_init).detach(), get(embedding).detach()
    refiner.train()
    optimizer.zero_grad(set_to_none=True)
    losses = []
    for _ in range(cfg.iterations):
        dR, dt = refiner(inverse_transform_points(R, t, points), emb, obj)
        R, t = compose_pose(R, t, dR, dt)
        loss = refiner_loss(R, t, R_gt, t_gt, model_points, sym)
        loss.backward()
        losses.append(float(loss.detach()))
        R, t = R.detach(), t.detach()
    optimizer.step()
    return {"loss": sum(losses) / len(losses), "losses": losses, "R": R, "t": t}
