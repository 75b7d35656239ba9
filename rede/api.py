"""REDE inference: 6D poses from an RGB-D frame and object masks.

Two levels, one code path (training validation, ``rede eval``, the demos and the grasping
environment all go through :func:`predict_pose`, then :meth:`PoseEstimator.refine_pose`):

- :meth:`PoseEstimator.estimate` - one frame: ``rgb (H, W, 3) uint8``, ``depth (H, W)``
  metres (0 or NaN = missing), ``K (3, 3)``, ``masks {obj_id: (H, W) bool}`` ->
  ``{obj_id: (R (3, 3) float64, t (3,) float64 metres, score float)}``.  The objects of the
  frame are cropped with :func:`rede.data.crop_and_sample` (the training preprocessing) and
  estimated in one batched forward pass.  Poses map model points (the model frame of the
  checkpoint's object table, i.e. of the BOP ``models/`` it was trained on) to the camera
  frame: ``x_cam = R x_model + t``.
- :meth:`PoseEstimator.estimate_batch` - a batch of preprocessed crops (``rgb``, ``points``,
  ``choose``, ``obj_id``, as :class:`rede.data.PoseDataset` yields) -> :class:`PoseEstimate`.

**Stages.** :meth:`PoseEstimator.infer` runs the network and the pose solver
(:func:`predict_pose`), then :meth:`PoseEstimator.refine_pose`: the iterative refiner
(:mod:`rede.refiner`, when the estimator has one and ``settings.refine``; it reads the
network's colour embedding) and then ICP (:func:`rede.icp.icp`, point-to-point, when
``settings.icp``) of the object table's model points onto the object's sampled scene points.
:meth:`~PoseEstimator.estimate_batch` and :meth:`~PoseEstimator.estimate` return the final
pose; ``rede train-refiner`` reads the solver's pose and the embedding from the same
:meth:`~PoseEstimator.infer`.  A checkpoint written by ``rede train-refiner`` (``refined.pt``)
holds the refiner, and :meth:`PoseEstimator.from_checkpoint` refines by default with it.

**Score.** ``score = exp(-max(0, r - r0) / SCORE_SCALE)`` in (0, 1], where ``r`` is the mean
distance (metres) from the object's sampled scene points to the nearest model point under the
final pose (the DOE candidate residual of the returned pose, computed the same way for every
method) and ``r0`` the part of it that a perfect pose gets from the model cloud's sampling
alone: the mean nearest-neighbour distance among the object's model points (for
area-uniform samples the mean distance from a random surface point to the nearest sample).
``SCORE_SCALE = 5 mm``: an excess residual of 1 mm scores 0.82, 5 mm 0.37, 2 cm 0.02.  It
measures how well the pose explains the observed depth, not whether the mask is right.

An object that cannot be estimated (obj_id unknown to the checkpoint, fewer valid depth
pixels in its mask than ``min_valid_points``, a non-finite result) is left out of the result
with a :func:`warnings.warn`; malformed inputs (shapes, dtypes, K) raise :class:`InputError`.
"""
from __future__ import annotations

import dataclasses
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

import numpy as np
import torch
from torch import Tensor

from rede.checkpoint import (
    CheckpointError,
    load_checkpoint,
    object_table_from_dict,
    refiner_from_state,
)
from rede.core.config import ConfigError, from_dict
from rede.core.errors import UserError
from rede.data import DataConfig, crop_and_sample
from rede.distance_field import DEFAULT_RESOLUTION as DEFAULT_FIELD_RESOLUTION
from rede.doe import (
    INFERENCE_TEMPERATURE,
    METHODS,
    PoseEstimate,
    PoseEstimationError,
    candidate_residuals,
    check_bank_sizes,
    estimate_pose,
    inference_bank,
)
from rede.keypoints import ObjectTable
from rede.network import NetworkConfig, REDEEnsemble, REDENet

#: Residual (metres) at which the score is 1/e (see the module docstring).
SCORE_SCALE = 0.005


class InputError(UserError):
    """An input to :meth:`PoseEstimator.estimate` has the wrong shape, dtype or value."""


@dataclass
class EstimatorSettings:
    """How poses are computed from the network's votes (see :func:`rede.doe.estimate_pose`)."""
    method: str = field(default="doe", metadata={
        "help": "pose solver: DOE solver bank, one SVD over all keypoints, or RANSAC",
        "choices": METHODS})
    temperature: float = field(default=INFERENCE_TEMPERATURE, metadata={
        "help": "softmax temperature of the DOE candidate weights, metres (the default, "
                "0.1 mm, is close to picking the best-explaining candidate; training uses "
                "2 mm: rede.doe.INFERENCE_TEMPERATURE)"})
    doe_keypoints: bool = field(default=True, metadata={
        "help": "confidence-weighted keypoints (off: plain mean of the votes)"})
    bank_sizes: Optional[tuple[int, ...]] = field(default=None, metadata={
        "help": "keypoint subset sizes of the DOE solver bank (the paper's: 3, the minimal "
                "solvers; None: rede.doe.inference_bank(K), which adds every fit on K-2, "
                "K-1 and all K keypoints, the one-SVD pose among them)"})
    n_residual_points: Optional[int] = field(default=None, metadata={
        "help": "scene points scoring the DOE candidates (None: all, as the published "
                "code; a random subset is faster but its draw moves the pick)"})
    n_model_points: Optional[int] = field(default=None, metadata={
        "help": "model points scoring the DOE candidates (None: all)"})
    distance_field: Optional[int] = field(default=DEFAULT_FIELD_RESOLUTION, metadata={
        "help": "with all model points (n_model_points None): read the DOE residuals from a "
                "distance field of each model cloud with this many grid nodes per axis, "
                "built on first use (rede.distance_field; None: exact k-d-tree queries)"})
    ransac_iterations: int = field(default=128, metadata={"help": "RANSAC hypotheses"})
    ransac_threshold: float = field(default=0.02, metadata={
        "help": "RANSAC keypoint inlier threshold, metres"})
    residual_grad: bool = field(default=True, metadata={
        "help": "training: the pose loss's gradient also flows through the DOE candidate "
                "weights (rede.doe.estimate_pose)"})
    seed: int = field(default=0, metadata={
        "help": "seed of the point sampling and subsets (results are deterministic)"})
    refine: Optional[bool] = field(default=None, metadata={
        "help": "apply the iterative refiner (None: when the estimator has one)"})
    refine_iterations: Optional[int] = field(default=None, metadata={
        "help": "refiner iterations (None: the refiner's configured number)"})
    icp: bool = field(default=False, metadata={
        "help": "finish with point-to-point ICP of the model onto the object's scene points"})
    icp_iterations: int = field(default=20, metadata={"help": "ICP iterations"})
    icp_max_distance: float = field(default=0.02, metadata={
        "help": "ICP correspondence rejection distance at the first iteration, metres"})
    icp_min_distance: float = field(default=0.005, metadata={
        "help": "ICP rejection distance at the last iteration, metres"})
    icp_trim: float = field(default=1.0, metadata={
        "help": "ICP: keep this closest fraction of the in-threshold matches (1: all)"})
    multi_start: bool = field(default=False, metadata={
        "help": "finish with ICP from many start rotations, keeping the pose that best "
                "explains the crop's depth and colour (rede.multistart; replaces --icp)"})

    def __post_init__(self):
        if self.method not in METHODS:
            raise ConfigError(f"estimator method must be one of {METHODS}, got {self.method!r}")
        if not self.temperature > 0:
            raise ConfigError(f"estimator temperature must be > 0 metres, got {self.temperature}")
        if self.bank_sizes is not None:
            try:
                self.bank_sizes = check_bank_sizes(self.bank_sizes)
            except PoseEstimationError as e:
                raise ConfigError(str(e)) from None
        if self.distance_field is not None and self.distance_field < 2:
            raise ConfigError(f"distance_field must be >= 2 grid nodes per axis or None, got "
                              f"{self.distance_field}")
        if self.refine_iterations is not None and self.refine_iterations < 0:
            raise ConfigError(f"refine_iterations must be >= 0, got {self.refine_iterations}")
        if self.icp_iterations < 0:
            raise ConfigError(f"icp_iterations must be >= 0, got {self.icp_iterations}")
        if not 0 < self.icp_min_distance <= self.icp_max_distance:
            raise ConfigError(f"need 0 < icp_min_distance <= icp_max_distance, got "
                              f"{self.icp_min_distance} and {self.icp_max_distance}")
        if not 0 < self.icp_trim <= 1:
            raise ConfigError(f"icp_trim must be in (0, 1], got {self.icp_trim}")

    def bank(self, K: int) -> tuple[int, ...]:
        """The DOE bank's subset sizes for K keypoints: ``bank_sizes``, else
        :func:`rede.doe.inference_bank`."""
        return self.bank_sizes if self.bank_sizes is not None else inference_bank(K)


# --------------------------------------------------------------------------- the one code path
def predict_pose(model: REDENet | REDEEnsemble, rgb: Tensor, points: Tensor, choose: Tensor,
                 obj_index: Tensor,
                 model_kps: Tensor | None, model_points: Tensor | None,
                 settings: EstimatorSettings, generator: torch.Generator | None = None,
                 residual_field: tuple[Tensor, Tensor, Tensor] | None = None
                 ) -> tuple[dict, PoseEstimate | None]:
    """Network forward pass, then the pose solver (gradients flow when enabled).

    rgb (B, 3, S, S), points (B, N, 3) metres, choose (B, N), obj_index (B,) network head
    index, model_kps (B, K, 3), model_points (B, M, 3) model frame metres -> (network outputs
    dict, :class:`PoseEstimate`); the estimate is None when ``model_kps`` is None (the
    offset-only warm-up of training); ``residual_field``: the model clouds' distance fields
    for the DOE residuals (:meth:`PoseEstimator.residual_field`; None: k-d-tree queries).
    """
    out = model(rgb, points, choose, obj_index)
    if model_kps is None:
        return out, None
    s = settings
    est = estimate_pose(points, out["offsets"], out["conf"], model_kps, model_points,
                        temperature=s.temperature, doe_keypoints=s.doe_keypoints,
                        method=s.method, n_residual_points=s.n_residual_points,
                        n_model_points=s.n_model_points, ransac_iterations=s.ransac_iterations,
                        ransac_threshold=s.ransac_threshold, residual_grad=s.residual_grad,
                        bank_sizes=s.bank(model_kps.shape[-2]), residual_field=residual_field,
                        generator=generator)
    return out, est


def pose_score(R: Tensor, t: Tensor, points: Tensor, model_points: Tensor,
               baseline: Tensor | float = 0.0, scale: float = SCORE_SCALE) -> Tensor:
    """``exp(-max(0, residual - baseline) / scale)``: R (B, 3, 3), t (B, 3), points (B, N, 3),
    model_points (B, M, 3), baseline (B,) or scalar metres -> (B,) in (0, 1]; NaN poses give
    NaN (see the module docstring)."""
    res = candidate_residuals(R.unsqueeze(1), t.unsqueeze(1), model_points.to(R.dtype),
                              points.to(R.dtype))[:, 0]
    excess = res - torch.as_tensor(baseline, dtype=res.dtype, device=res.device)
    return torch.exp(-torch.where(excess > 0, excess, torch.zeros_like(excess)) / scale)


def sampling_residual(model_points: np.ndarray) -> float:
    """Mean nearest-neighbour distance among model points (M, 3) -> metres (0 if M < 2): the
    residual a perfect pose gets from the cloud's sampling alone."""
    from scipy.spatial import cKDTree

    pts = np.asarray(model_points, np.float64)
    if len(pts) < 2:
        return 0.0
    d, _ = cKDTree(pts).query(pts, k=2)
    return float(d[:, 1].mean())


# --------------------------------------------------------------------------- the estimator
@dataclass
class Inference:
    """Every stage of one batched inference (:meth:`PoseEstimator.infer`).

    ``outputs``: the network's outputs (``offsets``, ``conf``, ``embedding``, ``center``);
    ``solver``: the pose solver's :class:`PoseEstimate`; ``refined``: ``(R, t)`` after the
    refiner (None when it did not run); ``final``: the returned estimate, the solver's with
    ``R``, ``t`` replaced by those after the refiner and ICP; ``icp_info``: :func:`rede.icp.icp`'s
    info dict, or :func:`rede.multistart.multi_start_icp`'s with ``settings.multi_start``
    (None when neither ran).
    """
    outputs: dict
    solver: PoseEstimate
    final: PoseEstimate
    refined: tuple[Tensor, Tensor] | None = None
    icp_info: dict | None = None


class PoseEstimator:
    """A trained REDE network with its object table, preprocessing and solver settings.

    ``model`` a :class:`REDENet` (or a :class:`REDEEnsemble` of them, whose DOE bank pools
    the members' fits) whose heads follow ``objects`` (head ``i`` = the i-th smallest
    obj_id); ``data_cfg`` the preprocessing it was trained with (crop size, number of
    points...); ``min_valid_points`` overrides ``data_cfg.min_valid_points`` (at least 3);
    ``refiner`` an optional :class:`rede.refiner.PoseRefiner` with the same object heads and
    the network's embedding width (applied when ``settings.refine`` is True or None).
    """

    def __init__(self, model: REDENet, objects: ObjectTable, data_cfg: DataConfig | None = None,
                 settings: EstimatorSettings | None = None, device: str | torch.device = "cpu",
                 min_valid_points: int | None = None, refiner: torch.nn.Module | None = None,
                 multi_start_options: dict | None = None):
        if model.cfg.n_objects != len(objects):
            raise CheckpointError(f"network has {model.cfg.n_objects} object heads but the "
                                  f"object table holds {len(objects)} objects")
        if refiner is not None and (refiner.cfg.n_objects != len(objects)
                                    or refiner.cfg.emb_dim != model.cfg.emb_dim):
            raise CheckpointError(f"refiner has {refiner.cfg.n_objects} object heads and "
                                  f"embedding width {refiner.cfg.emb_dim}, the network "
                                  f"{len(objects)} and {model.cfg.emb_dim}")
        self.device = torch.device(device)
        self.model = model.to(self.device)
        self.refiner = None if refiner is None else refiner.to(self.device)
        self.objects = objects
        settings = settings or EstimatorSettings()
        if settings.refine is None:
            settings = dataclasses.replace(settings, refine=refiner is not None)
        elif settings.refine and refiner is None:
            raise ConfigError("refinement asked for, but the estimator has no refiner (train "
                              "one with `rede train-refiner`, or pass --no-refine)")
        self.settings = settings
        from rede.multistart import MultiStartConfig

        #: Hypotheses and verification weights of ``settings.multi_start`` (the defaults,
        #: overlaid with ``multi_start_options``, MultiStartConfig fields); its
        #: ``verify_points`` is copied into ``data_cfg`` here, so set that one at construction.
        self.multi_start_cfg = from_dict(MultiStartConfig, dict(multi_start_options or {}),
                                         "multi-start options")
        self._surfaces, self._dense = None, None
        self._fields = None             # rede.distance_field.FieldTable, on first use
        cfg = data_cfg or DataConfig()
        if min_valid_points is not None:
            cfg = dataclasses.replace(cfg, min_valid_points=int(min_valid_points))
        if settings.multi_start:          # crops also carry the points verification scores
            cfg = dataclasses.replace(cfg, verify_points=self.multi_start_cfg.verify_points)
        self.data_cfg = cfg
        ids = objects.obj_ids
        M = min(len(objects[i].model_points) for i in ids)
        self._kps = torch.stack([torch.tensor(np.asarray(objects[i].keypoints)) for i in ids])
        self._mp = torch.stack([torch.tensor(np.asarray(objects[i].model_points[:M]))
                                for i in ids])
        self._kps, self._mp = self._kps.to(self.device), self._mp.to(self.device)
        self._r0 = torch.tensor([sampling_residual(objects[i].model_points[:M]) for i in ids],
                                device=self.device)
        self._index = {i: objects.index_of(i) for i in ids}

    @classmethod
    def from_checkpoint(cls, path: str | Path, device: str | torch.device = "cpu",
                        method: str = "doe", min_valid_points: int | None = None,
                        refine: bool | None = None, refine_iterations: int | None = None,
                        icp: bool = False, icp_iterations: int | None = None,
                        multi_start_options: dict | None = None,
                        **settings) -> "PoseEstimator":
        """Load ``path`` (:func:`rede.checkpoint.load_checkpoint`); ``settings`` are
        :class:`EstimatorSettings` fields (temperature, doe_keypoints, n_residual_points...).

        ``refine``: apply the checkpoint's refiner (None: when it has one; True without one
        is a :class:`ConfigError`); ``refine_iterations`` (None: the refiner's configured
        number); ``icp`` / ``icp_iterations`` (None: the default 20): finish with ICP;
        ``multi_start_options``: :class:`rede.multistart.MultiStartConfig` fields for
        ``multi_start=True`` (e.g. ``{"axial_steps": 0, "top": 8}``: faster, less thorough)."""
        state = load_checkpoint(path)
        refiner = refiner_from_state(state, path)
        try:
            net_cfg = from_dict(NetworkConfig, state["network"], f"{path}: network")
            data = (state["config"] or {}).get("data", {}) or {}
            data_cfg = from_dict(DataConfig, data, f"{path}: config.data")
            objects = object_table_from_dict(state["objects"])
            model = REDENet(net_cfg)
            model.load_state_dict(state["model"])
            if state.get("ensemble"):              # rede.checkpoint.ensemble_copy
                members = [model]
                for weights in state["ensemble"]:
                    members.append(REDENet(net_cfg))
                    members[-1].load_state_dict(weights)
                model = REDEEnsemble(members)
        except (ConfigError, KeyError, TypeError, RuntimeError, ValueError) as e:
            raise CheckpointError(f"checkpoint {path} does not match this code: "
                                  f"{str(e).splitlines()[0]}") from None
        if icp_iterations is not None:
            settings["icp_iterations"] = icp_iterations
        est_settings = EstimatorSettings(method=method, refine=refine,
                                         refine_iterations=refine_iterations, icp=icp,
                                         **settings)
        return cls(model, objects, data_cfg, est_settings, device, min_valid_points, refiner,
                   multi_start_options)

    @property
    def obj_ids(self) -> list[int]:
        return self.objects.obj_ids

    @property
    def n_keypoints(self) -> int:
        """K, the model keypoints per object."""
        return self._kps.shape[1]

    @property
    def bank_sizes(self) -> tuple[int, ...]:
        """The DOE bank's subset sizes this estimator solves with (``settings.bank(K)``)."""
        return self.settings.bank(self.n_keypoints)

    # ---------------------------------------------------------------- batches
    def head_index(self, obj_id: Tensor) -> Tensor:
        """(B,) obj_ids -> (B,) int64 head indices; InputError for an unknown id."""
        ids = [int(i) for i in obj_id.reshape(-1).tolist()]
        unknown = sorted(set(ids) - set(self._index))
        if unknown:
            raise InputError(f"objects {unknown} are not in the checkpoint's object table "
                             f"{self.obj_ids}")
        return torch.tensor([self._index[i] for i in ids], dtype=torch.long, device=self.device)

    def estimate_batch(self, batch: dict, generator: torch.Generator | None = None
                       ) -> PoseEstimate:
        """Poses of a batch of crops (no gradients): :meth:`infer`'s final estimate.

        batch: ``rgb (B, 3, S, S)``, ``points (B, N, 3)``, ``choose (B, N)``, ``obj_id (B,)``
        (other keys ignored; keypoints and model points come from the checkpoint's table)
        -> :class:`PoseEstimate` on this estimator's device, after the refiner and ICP when
        they are on.  ``generator``: the random subsets of the DOE residuals (default: a new
        one seeded with ``settings.seed``).
        """
        return self.infer(batch, generator).final

    def infer(self, batch: dict, generator: torch.Generator | None = None, *,
              refine: bool | None = None, icp: bool | None = None) -> Inference:
        """The one inference path: network, pose solver (:func:`predict_pose`), then
        :meth:`refine_pose`; no gradients, the modules in eval mode meanwhile.

        batch as :meth:`estimate_batch`; ``refine`` / ``icp`` override ``settings.refine`` /
        ``settings.icp`` for this call (``rede train-refiner`` reads the solver's poses with
        both off) -> :class:`Inference`.
        """
        idx = self.head_index(torch.as_tensor(batch["obj_id"]))
        if generator is None:
            generator = torch.Generator(self.device).manual_seed(self.settings.seed)
        was_training = self.model.training
        self.model.eval()
        try:
            with torch.no_grad():
                points = batch["points"].to(self.device)
                out, est = predict_pose(self.model, batch["rgb"].to(self.device), points,
                                        batch["choose"].to(self.device), idx,
                                        self._kps[idx], self._mp[idx], self.settings, generator,
                                        self.residual_field(idx))
                R, t, refined, info = self._refine(idx, points, est.R, est.t,
                                                   out["embedding"], refine, icp, batch)
        finally:
            self.model.train(was_training)
        final = est if (R is est.R and t is est.t) else dataclasses.replace(est, R=R, t=t)
        return Inference(out, est, final, refined, info)

    def refine_pose(self, batch: dict, R: Tensor, t: Tensor, embedding: Tensor | None = None,
                    *, refine: bool | None = None, icp: bool | None = None
                    ) -> tuple[Tensor, Tensor, dict]:
        """The stages after the pose solver, from any initial pose (no gradients).

        batch: ``points (B, N, 3)``, ``obj_id (B,)`` (and ``rgb``, ``choose`` when the
        refiner runs without ``embedding``); R (B, 3, 3), t (B, 3) model -> camera;
        embedding (B, N, E) the network's colour embedding of these points (computed from
        the batch when None and needed) -> (R, t, info) on this estimator's device, info
        ``{"refined": (R, t) after the refiner or None, "icp": icp info or None}``.  The
        refiner (``refine``, default ``settings.refine``) runs
        ``settings.refine_iterations`` (default: its configured number) iterations, then ICP
        (``icp``, default ``settings.icp``).  Non-finite poses are passed through unchanged.
        """
        idx = self.head_index(torch.as_tensor(batch["obj_id"]))
        with torch.no_grad():
            points = batch["points"].to(self.device)
            if embedding is None and self._refining(refine):
                was_training = self.model.training
                self.model.eval()
                try:
                    embedding = self.model.embed(batch["rgb"].to(self.device),
                                                 batch["choose"].to(self.device))
                finally:
                    self.model.train(was_training)
            R, t, refined, info = self._refine(idx, points, R.to(self.device),
                                               t.to(self.device), embedding, refine, icp, batch)
        return R, t, {"refined": refined, "icp": info}

    def _refining(self, refine: bool | None) -> bool:
        refine = self.settings.refine if refine is None else refine
        if refine and self.refiner is None:
            raise ConfigError("refinement asked for, but the estimator has no refiner")
        return bool(refine)

    def _refine(self, idx: Tensor, points: Tensor, R: Tensor, t: Tensor,
                embedding: Tensor | None, refine: bool | None, icp: bool | None,
                batch: dict | None = None):
        """Refiner then ICP (multi-start ICP when ``settings.multi_start``; it needs the
        batch's ``rgb``, ``choose``, ``depth_roi``, ``K`` and ``depth_box``) on head indices ``idx``
        -> (R, t, (R, t) after the refiner or None, ICP info or None); call under no_grad."""
        from rede.refiner import refine as run_refiner

        s = self.settings
        refined, info = None, None
        finite = torch.isfinite(R).flatten(1).all(1) & torch.isfinite(t).all(1)
        if self._refining(refine):
            n = self.refiner.cfg.iterations if s.refine_iterations is None \
                else s.refine_iterations
            was_training = self.refiner.training
            self.refiner.eval()
            try:
                Rr, tr = run_refiner(self.refiner, points, embedding, R, t, idx, n)
            finally:
                self.refiner.train(was_training)
            R = torch.where(finite.view(-1, 1, 1), Rr.to(R.dtype), R)
            t = torch.where(finite.view(-1, 1), tr.to(t.dtype), t)
            refined = (R, t)
            finite = torch.isfinite(R).flatten(1).all(1) & torch.isfinite(t).all(1)
        if s.multi_start and (icp is None or icp) and bool(finite.any()):
            rows = finite.nonzero().squeeze(1)
            Ri, ti, info = self._multi_start(idx, rows, points, R, t, batch)
            R, t = R.clone(), t.clone()
            R[rows], t[rows] = Ri.to(R.dtype), ti.to(t.dtype)
            info = {**info, "rows": rows}
        elif (s.icp if icp is None else icp) and bool(finite.any()):
            from rede.icp import icp as run_icp

            rows = finite.nonzero().squeeze(1)
            Ri, ti, info = run_icp(R[rows].double(), t[rows].double(), self._mp[idx[rows]],
                                   points[rows], iterations=s.icp_iterations,
                                   max_distance=s.icp_max_distance,
                                   min_distance=s.icp_min_distance, trim=s.icp_trim)
            R, t = R.clone(), t.clone()
            R[rows], t[rows] = Ri.to(R.dtype), ti.to(t.dtype)
            info = {**info, "rows": rows}
        return R, t, refined, info

    def _build_surfaces(self) -> None:
        """Once: the objects' :class:`rede.multistart.SurfaceIndex` (dense surface samples
        and colours; the model points where a table has none) and, when every object has
        surface samples, their (n_objects, D, 3) stack for the final ICP."""
        from rede import multistart

        objs = [self.objects[i] for i in self.obj_ids]
        self._surfaces = multistart.SurfaceIndex({
            o.obj_id: (o.model_points if o.surface_points is None else o.surface_points,
                       o.surface_colours) for o in objs})
        if all(o.surface_points is not None for o in objs):
            D = min(len(o.surface_points) for o in objs)
            self._dense = torch.tensor(np.stack([o.surface_points[:D] for o in objs]),
                                       device=self.device)

    def _multi_start(self, idx: Tensor, rows: Tensor, points: Tensor, R: Tensor, t: Tensor,
                     batch: dict | None):
        """:func:`rede.multistart.multi_start_icp` of batch rows ``rows``."""
        from rede import multistart
        from rede.data import IMAGENET_MEAN, IMAGENET_STD

        need = ("rgb", "choose", "depth_roi", "K", "depth_box")
        missing = [k for k in need if batch is None or k not in batch]
        if missing:
            raise InputError(f"multi-start ICP needs the batch keys {list(need)}; missing "
                             f"{missing} (crops from rede.data.crop_and_sample have them)")
        if self._surfaces is None:
            self._build_surfaces()
        s, dev = self.settings, self.device
        take = lambda k: torch.as_tensor(batch[k]).to(dev)[rows]
        obj_ids = [self.obj_ids[int(i)] for i in idx[rows]]
        if "verify_points" in batch and "verify_colours" in batch:     # full resolution
            verify_scene = take("verify_points").double()
            colours = take("verify_colours").double() / 255.0
        else:                                  # the network's points, colours of the crop
            verify_scene = None
            colours = multistart.observed_colours(take("rgb").float(), take("choose"),
                                                  torch.tensor(IMAGENET_MEAN),
                                                  torch.tensor(IMAGENET_STD))
        return multistart.multi_start_icp(
            R[rows].double(), t[rows].double(), obj_ids, points[rows], colours,
            self._mp[idx[rows]], self._kps[idx[rows], -1], self._surfaces, take("depth_roi"),
            take("K"), take("depth_box"), self.multi_start_cfg,
            dict(iterations=s.icp_iterations, max_distance=s.icp_max_distance,
                 min_distance=s.icp_min_distance, trim=s.icp_trim),
            None if self._dense is None else self._dense[idx[rows]], verify_scene)

    @property
    def distance_field(self) -> int | None:
        """The grid resolution the DOE residuals are read at, or None where the settings
        score by k-d-tree queries (``distance_field`` None, a model-point subset, or no
        DOE)."""
        s = self.settings
        if s.n_model_points is not None or s.method != "doe":
            return None
        return s.distance_field

    def residual_field(self, index: Tensor) -> tuple[Tensor, Tensor, Tensor] | None:
        """Head indices (B,) -> the distance fields of their model clouds for the DOE
        residuals (:class:`rede.distance_field.FieldTable`, built per object on first use),
        or None where :attr:`distance_field` is None."""
        res = self.distance_field
        if res is None:
            return None
        if self._fields is None or self._fields.resolution != res:
            from rede.distance_field import FieldTable

            self._fields = FieldTable(self._mp, res)
        return self._fields(index)

    def model_points(self, obj_id: Tensor) -> Tensor:
        """(B,) obj_ids -> (B, M, 3) model points (model frame, metres) on the device."""
        return self._mp[self.head_index(torch.as_tensor(obj_id))]

    def keypoints(self, obj_id: Tensor) -> Tensor:
        """(B,) obj_ids -> (B, K, 3) model keypoints (model frame, metres) on the device."""
        return self._kps[self.head_index(torch.as_tensor(obj_id))]

    def score(self, batch: dict, est: PoseEstimate) -> Tensor:
        """(B,) scores in (0, 1] of ``est`` on ``batch`` (see the module docstring)."""
        idx = self.head_index(torch.as_tensor(batch["obj_id"]))
        with torch.no_grad():
            return pose_score(est.R, est.t, batch["points"].to(self.device), self._mp[idx],
                              self._r0[idx])

    # ---------------------------------------------------------------- frames
    def estimate(self, rgb: np.ndarray, depth: np.ndarray, K: np.ndarray,
                 masks: dict[int, np.ndarray]) -> dict[int, tuple[np.ndarray, np.ndarray, float]]:
        """Poses of the masked objects of one frame (see the module docstring).

        rgb (H, W, 3) uint8, depth (H, W) float metres (0 / NaN / inf = missing), K (3, 3),
        masks {obj_id: (H, W) bool} -> {obj_id: (R (3, 3) float64, t (3,) float64 metres,
        score float)}, camera frame, objects in ``masks`` order.
        """
        rgb, depth, K = check_frame(rgb, depth, K)
        if not isinstance(masks, dict):
            raise InputError(f"masks must be a dict {{obj_id: (H, W) bool}}, got "
                             f"{type(masks).__name__}")
        crops, ids = [], []
        for obj_id, mask in masks.items():
            mask = check_mask(mask, depth.shape, obj_id)
            try:
                obj_id = int(obj_id)
            except (TypeError, ValueError):
                raise InputError(f"obj_id must be an integer, got {obj_id!r}") from None
            if obj_id not in self._index:
                warnings.warn(f"object {obj_id} is not in the checkpoint's object table "
                              f"{self.obj_ids}; skipped", stacklevel=2)
                continue
            rng = np.random.default_rng(np.random.SeedSequence([self.settings.seed, obj_id]))
            crop = crop_and_sample(rgb, depth, mask, K, self.data_cfg, rng)
            if crop is None:
                warnings.warn(f"object {obj_id}: fewer than "
                              f"{max(3, self.data_cfg.min_valid_points)} mask pixels with valid "
                              f"depth; skipped", stacklevel=2)
                continue
            crops.append(crop)
            ids.append(obj_id)
        if not crops:
            return {}
        batch = {"rgb": torch.from_numpy(np.stack([c["rgb"] for c in crops])),
                 "points": torch.from_numpy(np.stack([c["points"] for c in crops])),
                 "choose": torch.from_numpy(np.stack([c["choose"] for c in crops])),
                 "depth_roi": torch.from_numpy(np.stack([c["depth_roi"] for c in crops])),
                 "depth_box": torch.from_numpy(np.stack([c["depth_box"] for c in crops])),
                 "K": torch.from_numpy(np.repeat(K[None].astype(np.float32), len(crops), 0)),
                 "obj_id": torch.tensor(ids, dtype=torch.long),
                 **{k: torch.from_numpy(np.stack([c[k] for c in crops]))
                    for k in ("verify_points", "verify_colours") if k in crops[0]}}
        est = self.estimate_batch(batch)
        score = self.score(batch, est)
        R = est.R.detach().cpu().double().numpy()
        t = est.t.detach().cpu().double().numpy()
        score = score.detach().cpu().double().numpy()
        out = {}
        for i, obj_id in enumerate(ids):
            if not (np.isfinite(R[i]).all() and np.isfinite(t[i]).all()
                    and np.isfinite(score[i])):
                warnings.warn(f"object {obj_id}: non-finite pose estimate; skipped",
                              stacklevel=2)
                continue
            out[obj_id] = (R[i], t[i], float(score[i]))
        return out


# --------------------------------------------------------------------------- input checks
def check_frame(rgb, depth, K) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Validate one frame -> (rgb uint8 (H, W, 3), depth float32 (H, W) with 0 where missing,
    K float64 (3, 3)); InputError naming the bad input."""
    rgb = np.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[2] != 3:
        raise InputError(f"rgb must be (H, W, 3), got shape {rgb.shape}")
    if rgb.dtype != np.uint8:
        raise InputError(f"rgb must be uint8 (0-255), got {rgb.dtype}")
    depth = np.asarray(depth)
    if depth.shape != rgb.shape[:2]:
        raise InputError(f"depth must be (H, W) = {rgb.shape[:2]} like rgb, got {depth.shape}")
    if not np.issubdtype(depth.dtype, np.floating):
        raise InputError(f"depth must be float metres, got {depth.dtype} (convert raw sensor "
                         f"units to metres first)")
    depth = depth.astype(np.float32)
    depth = np.where(np.isfinite(depth) & (depth > 0), depth, np.float32(0.0))
    K = np.asarray(K, dtype=np.float64) if np.asarray(K).dtype != object else None
    if K is None or K.shape != (3, 3) or not np.isfinite(K).all():
        raise InputError(f"K must be a finite (3, 3) intrinsics matrix, got "
                         f"{None if K is None else K.shape}")
    if not (K[0, 0] > 0 and K[1, 1] > 0) or not np.allclose(K[2], (0, 0, 1)) \
            or K[1, 0] != 0:
        raise InputError(f"K must be [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0, "
                         f"got {K.tolist()}")
    return rgb, depth, K


def check_mask(mask, shape: tuple[int, int], obj_id) -> np.ndarray:
    """Validate one object mask -> (H, W) bool; InputError naming the object."""
    m = np.asarray(mask)
    if m.shape != tuple(shape):
        raise InputError(f"mask of object {obj_id} must be (H, W) = {tuple(shape)}, got "
                         f"{m.shape}")
    if m.dtype == bool:
        return m
    if np.issubdtype(m.dtype, np.integer):
        return m != 0
    raise InputError(f"mask of object {obj_id} must be bool (or 0/1 integers), got {m.dtype}")
