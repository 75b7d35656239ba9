"""Multi-start ICP with pose verification: a model-based last stage for poor rotations.

ICP (:func:`rede.icp.icp`) only corrects a pose that is already close (a few centimetres,
some tens of degrees).  When the network's rotation is far off but its translation is fair
(a box seen flipped, a can turned about its axis), this stage

1. seeds ``H`` pose hypotheses around the estimate: its rotation composed with the 24
   rotations of the cube group in the model's principal axes (the flips and quarter turns a
   box-like or can-like shape allows), those composed with turns about each principal axis
   in steps of 360 / ``axial_steps`` degrees (a turn that shape alone does not fix, such as
   a can's about its axis, is not found by ICP, and coarse steps of 90 degrees leave up to
   45 degrees for it), and ``n_random`` fixed random rotations, all about the model's
   bounding-box centre, which stays where the estimate put it;
2. runs a coarse ICP from every hypothesis at once (``coarse_points`` scene points against
   ``coarse_model_points`` model points);
3. verifies each converged hypothesis against the observation with three terms, combined as
   ``colour_weight * colour - geometry_weight * geometry - free_space_weight * free_space``:

   - ``geometry``: the fraction of scene points farther than ``inlier_distance`` from the
     nearest dense surface sample (0 = every point explained);
   - ``colour``: the Pearson correlation between the observed colour of each scene point
     within ``colour_distance`` of the surface and the model's colour at its nearest surface
     sample, on chromaticity (r, g over r + g + b: blind to shading) and intensity, averaged
     over the three (invariant to the light's gain and offset); 0 when the model has no
     colours;
   - ``free_space``: the fraction of model points that project into the crop in front of
     the observed depth by more than ``free_space_margin`` (the sensor would have seen the
     object there).  The depth is eroded (a minimum over ``erode`` x ``erode`` crop
     pixels) so that silhouette edges do not count;

4. refines the ``top`` best hypotheses with the full ICP (on a dense model sample when one is
   given: the final accuracy is bounded by the model's point spacing), then with
   ``colour_icp_iterations`` of coloured ICP (:func:`coloured_icp`: correspondences nearest
   in position and colour, so that the texture turns a can about its axis, which shape
   alone leaves free), and keeps the best-verified one.

Verification and coloured ICP score ``verify_points`` mask points with full-resolution
colours when the crops carry them (:class:`rede.data.DataConfig` ``verify_points``; the
estimator asks for them when multi-start is on), else the network's scene points with
colours from the resized crop.  Model colours come from the texture at the dense surface
samples (:func:`rede.keypoints.texture_colours_at`).  Why each stage is there, with the
measurements that chose it: docs/measurements.md.

Everything is batched over objects ``B`` and hypotheses ``H``; costs ~``B * H * coarse
points * coarse model points`` distances per coarse iteration.
"""
from __future__ import annotations

import itertools
from dataclasses import dataclass, field

import numpy as np
import roma
import torch
import torch.nn.functional as F
from torch import Tensor

from rede.core.config import ConfigError
from rede.doe import kabsch
from rede.geometry import NeighbourIndex, inverse_transform_points, transform_points
from rede.icp import icp


@dataclass
class MultiStartConfig:
    """Hypotheses, coarse ICP and verification weights of :func:`multi_start_icp`."""
    n_random: int = field(default=48, metadata={
        "help": "random start rotations added to the 24 cube-group rotations"})
    axial_steps: int = field(default=12, metadata={
        "help": "the cube-group starts are also turned about each principal axis in steps "
                "of 360/axial_steps degrees (a multiple of 4; 4 or 0: the cube group alone)"})
    seed: int = field(default=0, metadata={"help": "seed of the random start rotations"})
    coarse_points: int = field(default=64, metadata={
        "help": "scene points per hypothesis in the coarse ICP"})
    coarse_model_points: int = field(default=256, metadata={
        "help": "model points per hypothesis in the coarse ICP"})
    coarse_iterations: int = field(default=15, metadata={"help": "coarse ICP iterations"})
    max_distance: float = field(default=0.03, metadata={
        "help": "coarse ICP rejection distance at the first iteration, metres"})
    top: int = field(default=24, metadata={
        "help": "best-verified hypotheses refined with the full ICP"})
    verify_points: int = field(default=1024, metadata={
        "help": "mask points (full-resolution colours) that verification and coloured ICP "
                "use; the estimator asks its crops for them (rede.data.DataConfig)"})
    colour_icp_iterations: int = field(default=10, metadata={
        "help": "iterations of coloured ICP (coloured_icp) on the refined hypotheses; 0: off"})
    colour_icp_weight: float = field(default=0.05, metadata={
        "help": "coloured ICP: metres per unit of colour feature in the joint space"})
    colour_icp_max_distance: float = field(default=0.01, metadata={
        "help": "coloured ICP: pairs farther apart than this (metres, 3D) are left out"})
    inlier_distance: float = field(default=0.005, metadata={
        "help": "verification: a scene point this close to the surface is explained, metres"})
    colour_distance: float = field(default=0.01, metadata={
        "help": "verification: scene points this close to the surface compare colours, metres"})
    free_space_margin: float = field(default=0.015, metadata={
        "help": "verification: how far in front of the observed depth a model point counts "
                "as a violation, metres"})
    erode: int = field(default=3, metadata={
        "help": "verification: side of the depth erosion window, crop pixels"})
    geometry_weight: float = field(default=1.0, metadata={"help": "weight of the geometry term"})
    colour_weight: float = field(default=1.0, metadata={"help": "weight of the colour term"})
    free_space_weight: float = field(default=2.0, metadata={
        "help": "weight of the free-space term"})

    def __post_init__(self):
        if self.verify_points < 0 or self.colour_icp_iterations < 0:
            raise ConfigError(f"multi-start: verify_points and colour_icp_iterations must be "
                              f">= 0, got {self.verify_points}, {self.colour_icp_iterations}")
        if not (self.colour_icp_weight >= 0 and self.colour_icp_max_distance > 0):
            raise ConfigError("multi-start: need colour_icp_weight >= 0 and "
                              "colour_icp_max_distance > 0")
        if self.n_random < 0 or self.top < 1 or self.coarse_iterations < 0:
            raise ConfigError(f"multi-start: need n_random >= 0, top >= 1, coarse_iterations "
                              f">= 0; got {self.n_random}, {self.top}, {self.coarse_iterations}")
        if self.coarse_points < 3 or self.coarse_model_points < 3:
            raise ConfigError("multi-start: coarse_points and coarse_model_points must be >= 3")
        if not (self.inlier_distance > 0 and self.colour_distance > 0 and self.max_distance > 0
                and self.free_space_margin > 0):
            raise ConfigError("multi-start: inlier_distance, colour_distance, max_distance and "
                              "free_space_margin must be > 0")
        if self.axial_steps < 0 or self.axial_steps % 4:
            raise ConfigError(f"multi-start: axial_steps must be 0 or a multiple of 4, got "
                              f"{self.axial_steps}")
        if self.erode < 1 or self.erode % 2 == 0:
            raise ConfigError(f"multi-start: erode must be an odd number >= 1, got {self.erode}")


# --------------------------------------------------------------------------- hypotheses
def cube_rotations(dtype=torch.float64) -> Tensor:
    """The 24 rotations of the cube (signed permutation matrices of determinant 1),
    identity first -> (24, 3, 3)."""
    mats = []
    for perm in itertools.permutations(range(3)):
        for signs in itertools.product((1.0, -1.0), repeat=3):
            m = np.zeros((3, 3))
            m[np.arange(3), perm] = signs
            if np.linalg.det(m) > 0:
                mats.append(m)
    return torch.tensor(np.array(mats), dtype=dtype)


def axial_rotations(steps: int, dtype=torch.float64) -> Tensor:
    """The cube group composed with turns about each coordinate axis by ``360 k / steps``
    degrees, ``0 < k < steps / 4`` (multiples of 90 are the cube group's own):
    -> (24 * 3 * (steps / 4 - 1), 3, 3); empty for ``steps`` <= 4."""
    cube = cube_rotations(dtype)
    turns = [roma.rotvec_to_rotmat(torch.eye(3, dtype=dtype)[axis] * (2 * np.pi * k / steps))
             for axis in range(3) for k in range(1, steps // 4)]
    if not turns:
        return torch.zeros(0, 3, 3, dtype=dtype)
    return (cube.unsqueeze(0) @ torch.stack(turns).unsqueeze(1)).reshape(-1, 3, 3)


def start_rotations(n_random: int, seed: int = 0, dtype=torch.float64,
                    axial_steps: int = 0) -> tuple[Tensor, Tensor]:
    """-> (cube group and its :func:`axial_rotations` (24 + A, 3, 3), identity first;
    ``n_random`` fixed random rotations (n_random, 3, 3))."""
    gen = torch.Generator().manual_seed(int(seed))
    rand = roma.random_rotmat(int(n_random), generator=gen, dtype=dtype) if n_random else \
        torch.zeros(0, 3, 3, dtype=dtype)
    return torch.cat([cube_rotations(dtype), axial_rotations(axial_steps, dtype)]), rand


def principal_axes(points: Tensor) -> Tensor:
    """Principal axes of model points (B, M, 3) as the columns of a rotation -> (B, 3, 3)."""
    centred = points - points.mean(-2, keepdim=True)
    _, _, vt = torch.linalg.svd(centred, full_matrices=False)
    axes = vt.transpose(-1, -2)
    return axes * torch.sign(torch.linalg.det(axes)).view(-1, 1, 1)


def seed_hypotheses(R: Tensor, t: Tensor, centre: Tensor, axes: Tensor, cube: Tensor,
                    rand: Tensor) -> tuple[Tensor, Tensor]:
    """Hypotheses ``R S``, translated so that the model point ``centre`` stays put.

    R (B, 3, 3), t (B, 3), centre (B, 3) model frame, axes (B, 3, 3) principal axes, cube
    (G, 3, 3) (applied in the principal-axes frame), rand (Q, 3, 3) -> (R (B, H, 3, 3),
    t (B, H, 3)), H = G + Q; hypothesis 0 is the input pose when cube[0] is the identity.
    """
    B = R.shape[0]
    S_cube = axes.unsqueeze(1) @ cube.unsqueeze(0) @ axes.transpose(-1, -2).unsqueeze(1)
    S = torch.cat([S_cube, rand.unsqueeze(0).expand(B, -1, -1, -1)], 1)       # (B, H, 3, 3)
    Rh = R.unsqueeze(1) @ S
    c = centre.view(B, 1, 3, 1)
    th = t.unsqueeze(1) + (R.unsqueeze(1) @ (c - S @ c)).squeeze(-1)
    return Rh, th


# --------------------------------------------------------------------------- verification
def observed_colours(rgb: Tensor, choose: Tensor, mean: Tensor, std: Tensor) -> Tensor:
    """Colours of the scene points: normalised crops rgb (B, 3, S, S), choose (B, N), the
    normalisation's mean / std (3,) -> (B, N, 3) in [0, 1]."""
    B = rgb.shape[0]
    flat = rgb.flatten(2).transpose(1, 2)                                      # (B, S*S, 3)
    picked = torch.gather(flat, 1, choose.unsqueeze(-1).expand(-1, -1, 3))
    return (picked * std.to(rgb) + mean.to(rgb)).clamp(0, 1).view(B, -1, 3)


def weighted_correlation(a: Tensor, b: Tensor, w: Tensor) -> Tensor:
    """Per-channel weighted Pearson correlation averaged over channels: a, b (..., N, 3),
    w (..., N) >= 0 -> (...,); 0 where a side has no variance or no weight."""
    wn = w / w.sum(-1, keepdim=True).clamp_min(1e-12)
    wn = wn.unsqueeze(-1)
    a = a - (wn * a).sum(-2, keepdim=True)
    b = b - (wn * b).sum(-2, keepdim=True)
    cov = (wn * a * b).sum(-2)
    var = ((wn * a * a).sum(-2) * (wn * b * b).sum(-2)).sqrt()
    corr = torch.where(var > 1e-12, cov / var.clamp_min(1e-12), torch.zeros_like(cov))
    return corr.mean(-1)


def colour_features(rgb: Tensor) -> Tensor:
    """(..., 3) colours in [0, 1] -> (..., 3) chromaticity r / (r + g + b), g / (r + g + b)
    and intensity (r + g + b) / 3."""
    total = rgb.sum(-1, keepdim=True)
    return torch.cat([rgb[..., :2] / total.clamp_min(1e-3), total / 3], -1)


def icp_colour_features(rgb: Tensor) -> Tensor:
    """(..., N, 3) colours in [0, 1] -> (..., N, 3) chromaticity (r, g over r + g + b) and
    intensity over its mean over N: what a shaded observation and an albedo texture share."""
    f = colour_features(rgb)
    intensity = f[..., 2:] / f[..., 2:].mean(-2, keepdim=True).clamp_min(1e-3 / 3)
    return torch.cat([f[..., :2], 0.25 * intensity], -1)


def coloured_icp(R: Tensor, t: Tensor, obj_ids, scene: Tensor, colours: Tensor,
                 surfaces: "SurfaceIndex", iterations: int, colour_weight: float,
                 max_distance: float) -> tuple[Tensor, Tensor]:
    """Point-to-point ICP whose correspondences are nearest in position and colour, so that
    texture turns an object whose shape alone leaves a rotation free (a can about its axis).

    R (B, H, 3, 3), t (B, H, 3); scene (B, N, 3) camera-frame points, colours (B, N, 3) in
    [0, 1]; pairs farther apart than ``max_distance`` m are left out -> R, t refined.
    """
    B, H = R.shape[:2]
    feats = icp_colour_features(colours).unsqueeze(1).expand(B, H, *colours.shape[1:])
    for _ in range(iterations):
        q = inverse_transform_points(R, t, scene.unsqueeze(1))                 # (B, H, N, 3)
        matched, d = surfaces.query_coloured(obj_ids, q, feats, colour_weight)
        w = (d < max_distance).to(R.dtype)
        R, t = kabsch(matched, scene.unsqueeze(1).expand_as(matched), w)
    return R, t


def eroded_depth(depth_roi: Tensor, size: int) -> Tensor:
    """Minimum of the valid depths over ``size`` x ``size`` windows: (B, S, S) -> (B, S, S),
    0 where the window has no valid depth."""
    if size <= 1:
        return depth_roi
    big = torch.finfo(depth_roi.dtype).max
    d = torch.where(depth_roi > 0, depth_roi, torch.full_like(depth_roi, big))
    out = -F.max_pool2d(-d.unsqueeze(1), size, 1, size // 2).squeeze(1)
    return torch.where(out < big, out, torch.zeros_like(out))


def free_space_violation(X: Tensor, depth: Tensor, K: Tensor, box: Tensor,
                         margin: float) -> Tensor:
    """Fraction of posed model points seen in front of the observed depth.

    X (B, H, M, 3) camera-frame model points, depth (B, S, S) the crop's (eroded) depth,
    K (B, 3, 3), box (B, 4) the crop's [x0, y0, x1, y1] in the image -> (B, H), the
    fraction of the M points that project into the crop onto a valid depth ``z_obs`` with
    ``z < z_obs - margin``.
    """
    B, S = depth.shape[0], depth.shape[-1]
    z = X[..., 2].clamp_min(1e-4)
    K = K.to(X.dtype).view(B, 1, 1, 3, 3)
    u = K[..., 0, 0] * X[..., 0] / z + K[..., 0, 2]
    v = K[..., 1, 1] * X[..., 1] / z + K[..., 1, 2]
    box = box.to(X.dtype).view(B, 1, 1, 4)
    scale = S / (box[..., 2] - box[..., 0])
    cu = torch.floor((u - box[..., 0] + 0.5) * scale).long()
    cv = torch.floor((v - box[..., 1] + 0.5) * scale).long()
    inside = (cu >= 0) & (cu < S) & (cv >= 0) & (cv < S) & (X[..., 2] > 0)
    flat = (cv.clamp(0, S - 1) * S + cu.clamp(0, S - 1)).view(B, -1)
    z_obs = torch.gather(depth.to(X.dtype).view(B, -1), 1, flat).view_as(z)
    viol = inside & (z_obs > 0) & (X[..., 2] < z_obs - margin)
    return viol.to(X.dtype).mean(-1)


class SurfaceIndex:
    """Nearest dense surface sample (and its colour) of each object: one
    :class:`rede.geometry.NeighbourIndex` row per object, on the points and (built when first
    asked for) on the points joined with their weighted colour features.

    ``surfaces``: {obj_id: (points (D, 3) metres, colours (D, 3) uint8 or None)}.
    """

    def __init__(self, surfaces: dict):
        self.colours, self._coloured = {}, {}
        self._row = {int(obj_id): r for r, obj_id in enumerate(surfaces)}
        self.index = NeighbourIndex([np.asarray(pts, np.float64) for pts, _ in surfaces.values()])
        for obj_id, (_, cols) in surfaces.items():
            self.colours[int(obj_id)] = None if cols is None else \
                np.asarray(cols, np.float32) / 255.0

    def _nearest(self, obj_id: int, q: np.ndarray, coloured: NeighbourIndex | None = None) -> np.ndarray:
        """Index of the nearest surface sample of each query row (M, D) (D = 3, or 3 + F
        in the coloured index)."""
        index, row = (self.index, self._row[obj_id]) if coloured is None else (coloured, 0)
        return index.query(torch.from_numpy(q)[None], rows=[row])[1][0].numpy()

    def points(self, obj_id: int) -> np.ndarray:
        """The dense surface samples (D, 3) of an object, metres, float64."""
        return self.index.data(self._row[obj_id])

    def query_coloured(self, obj_ids, points: Tensor, features: Tensor, weight: float
                       ) -> tuple[Tensor, Tensor]:
        """Nearest surface samples in the joint space (x, y, z, ``weight`` * colour features):
        obj_ids (B,), points (B, ..., 3) model frame, features (B, ..., F) the points'
        :func:`icp_colour_features` -> (matched points (B, ..., 3), distances (B, ...) in
        3D, metres).  Objects without colours match on geometry alone."""
        pts = points.detach().cpu().double().numpy()
        feat = features.detach().cpu().double().numpy() * weight
        out, ds = [], []
        for b, obj_id in enumerate(int(i) for i in obj_ids):
            tree = self._coloured_tree(obj_id, weight)
            q = pts[b].reshape(-1, 3)
            i = self._nearest(obj_id, q) if tree is None else \
                self._nearest(obj_id, np.concatenate([q, feat[b].reshape(len(q), -1)], 1), tree)
            m = self.points(obj_id)[i]
            out.append(m.reshape(pts.shape[1:]))
            ds.append(np.linalg.norm(m - q, axis=1).reshape(pts.shape[1:-1]))
        return (torch.tensor(np.stack(out), dtype=points.dtype, device=points.device),
                torch.tensor(np.stack(ds), dtype=points.dtype, device=points.device))

    def _coloured_tree(self, obj_id: int, weight: float):
        col = self.colours[obj_id]
        if col is None:
            return None
        key = (obj_id, float(weight))
        if key not in self._coloured:
            f = icp_colour_features(torch.from_numpy(col).double()).numpy()
            self._coloured[key] = NeighbourIndex([np.concatenate([self.points(obj_id), weight * f], 1)])
        return self._coloured[key]

    def query(self, obj_ids, points: Tensor) -> tuple[Tensor, Tensor | None]:
        """obj_ids (B,), points (B, ..., 3) model frame -> (distances (B, ...), colours
        (B, ..., 3) in [0, 1], or None when an object has no colours)."""
        pts = points.detach().cpu().double().numpy()
        ds, cs = [], []
        for b, obj_id in enumerate(int(i) for i in obj_ids):
            i = self._nearest(obj_id, pts[b].reshape(-1, 3))
            d = np.linalg.norm(self.points(obj_id)[i] - pts[b].reshape(-1, 3), axis=1)
            ds.append(d.reshape(pts.shape[1:-1]))
            col = self.colours[obj_id]
            cs.append(None if col is None else col[i].reshape(*pts.shape[1:-1], 3))
        dist = torch.tensor(np.stack(ds), dtype=points.dtype, device=points.device)
        if any(c is None for c in cs):
            return dist, None
        return dist, torch.tensor(np.stack(cs), dtype=points.dtype, device=points.device)


def verify(R: Tensor, t: Tensor, obj_ids, scene: Tensor, colours: Tensor, model_points: Tensor,
           surfaces: SurfaceIndex, depth: Tensor, K: Tensor, box: Tensor,
           cfg: MultiStartConfig) -> dict[str, Tensor]:
    """Scores of hypotheses: R (B, H, 3, 3), t (B, H, 3), scene (B, N, 3) camera frame,
    colours (B, N, 3) in [0, 1], model_points (B, M, 3), depth (B, S, S) eroded crop depth,
    K (B, 3, 3), box (B, 4) -> {"score", "geometry", "colour", "free_space"} each (B, H)."""
    q = inverse_transform_points(R, t, scene.unsqueeze(1))                     # model frame
    d, model_col = surfaces.query(obj_ids, q)                                   # (B, H, N)
    geometry = (d > cfg.inlier_distance).to(d.dtype).mean(-1)
    if model_col is None:
        colour = torch.zeros_like(geometry)
    else:
        observed = colour_features(colours).unsqueeze(1).expand_as(model_col)
        colour = weighted_correlation(observed, colour_features(model_col),
                                      (d < cfg.colour_distance).to(d.dtype))
    X = transform_points(R, t, model_points.unsqueeze(1))                       # (B, H, M, 3)
    free = free_space_violation(X, depth, K, box, cfg.free_space_margin)
    score = (cfg.colour_weight * colour - cfg.geometry_weight * geometry
             - cfg.free_space_weight * free)
    return {"score": score, "geometry": geometry, "colour": colour, "free_space": free}


def _take(x: Tensor, index: Tensor) -> Tensor:
    """x (B, H, ...) at index (B, k) -> (B, k, ...)."""
    shape = index.shape + (1,) * (x.dim() - 2)
    return torch.gather(x, 1, index.view(shape).expand(*index.shape, *x.shape[2:]))


def multi_start_icp(R: Tensor, t: Tensor, obj_ids, scene: Tensor, colours: Tensor,
                    model_points: Tensor, centre: Tensor, surfaces: SurfaceIndex, depth_roi: Tensor,
                    K: Tensor, box: Tensor, cfg: MultiStartConfig | None = None,
                    icp_options: dict | None = None, dense_points: Tensor | None = None,
                    verify_scene: Tensor | None = None) -> tuple[Tensor, Tensor, dict]:
    """The best-verified pose among ICP runs from many starts (see the module docstring).

    R (B, 3, 3), t (B, 3) initial model -> camera poses; obj_ids (B,); scene (B, N, 3)
    camera-frame points for ICP; ``verify_scene`` (B, V, 3): other observed points (more, at
    full resolution) that verification and coloured ICP score instead of ``scene``; colours
    (B, N or V, 3) in [0, 1] those scored points' colours; model_points (B, M, 3)
    and centre (B, 3) model frame; surfaces the objects' :class:`SurfaceIndex`; depth_roi
    (B, S, S) the depth of the boxes ``box`` (B, 4) [x0, y0, x1, y1] (0 = missing), K
    (B, 3, 3); ``icp_options``: the
    final ICP's keyword arguments (iterations, max_distance, min_distance, trim) ->
    (R, t, info) with info ``{"hypotheses": H, "chosen": (B,) hypothesis index,
    "score", "geometry", "colour", "free_space": (B,) of the chosen pose}``.
    """
    cfg = cfg or MultiStartConfig()
    icp_options = dict(icp_options or {})
    dtype = torch.float64
    R, t, scene, model_points = R.to(dtype), t.to(dtype), scene.to(dtype), model_points.to(dtype)
    colours = colours.to(dtype)
    B, N = scene.shape[:2]
    cube, rand = start_rotations(cfg.n_random, cfg.seed, dtype, cfg.axial_steps)
    Rh, th = seed_hypotheses(R, t, centre.to(dtype), principal_axes(model_points), cube, rand)
    H = Rh.shape[1]

    def rep(x: Tensor, k: int) -> Tensor:
        return x.unsqueeze(1).expand(B, k, *x.shape[1:]).reshape(B * k, *x.shape[1:])

    ns, ms = min(N, cfg.coarse_points), min(model_points.shape[1], cfg.coarse_model_points)
    Rc, tc, _ = icp(Rh.reshape(-1, 3, 3), th.reshape(-1, 3), rep(model_points[:, :ms], H),
                    rep(scene[:, :ns], H), iterations=cfg.coarse_iterations,
                    max_distance=cfg.max_distance,
                    min_distance=icp_options.get("min_distance", 0.005), backend="cdist")
    Rc, tc = Rc.view(B, H, 3, 3), tc.view(B, H, 3)
    depth = eroded_depth(depth_roi.to(dtype), cfg.erode)
    vs = scene if verify_scene is None else verify_scene.to(dtype)
    coarse = verify(Rc, tc, obj_ids, vs, colours, model_points, surfaces, depth, K, box, cfg)
    k = min(cfg.top, H)
    best = coarse["score"].topk(k, dim=1).indices                               # (B, k)
    Rk, tk = _take(Rc, best), _take(tc, best)
    fine_model = model_points if dense_points is None else dense_points.to(dtype)
    Rf, tf, _ = icp(Rk.reshape(-1, 3, 3), tk.reshape(-1, 3), rep(fine_model, k),
                    rep(scene, k), **icp_options)
    Rf, tf = Rf.view(B, k, 3, 3), tf.view(B, k, 3)
    if cfg.colour_icp_iterations > 0:
        Rf, tf = coloured_icp(Rf, tf, obj_ids, vs, colours, surfaces, cfg.colour_icp_iterations,
                              cfg.colour_icp_weight, cfg.colour_icp_max_distance)
    fine = verify(Rf, tf, obj_ids, vs, colours, model_points, surfaces, depth, K, box, cfg)
    pick = fine["score"].argmax(1)                                              # (B,)
    rows = torch.arange(B)
    info = {"hypotheses": H, "chosen": best[rows, pick]}
    info.update({key: v[rows, pick] for key, v in fine.items()})
    return Rf[rows, pick], tf[rows, pick], info
