"""Distance fields of the model clouds: the DOE residual's nearest-model-point distance read
from a precomputed grid instead of found by k-d-tree queries.

The DOE scores every candidate pose by the mean distance from the scene points, moved into
the candidate's model frame, to their nearest model point (:func:`rede.doe.candidate_residuals`).
With the inference bank on all points that is ``C * N`` (130 x 256) queries per object, most
of the solver's time on a CPU.  The model cloud never moves, so the distance to it can be
tabulated once per object on a regular grid around it (:func:`build_distance_field`) and read
back by trilinear interpolation (:func:`field_distances`, one ``grid_sample`` for the whole
batch).  Beyond the grid (the margin around the cloud) the distance is the interpolated value
at the nearest grid point plus the distance to it, an upper bound of the true distance that
grows as it should.  The interpolation error is below the grid spacing, far below the
differences between DOE candidates that matter (docs/measurements.md).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

#: Grid nodes per axis of the default field (64^3 floats, 1 MiB per object).
DEFAULT_RESOLUTION = 64
#: Space around the cloud's bounding box that the grid covers, metres.
DEFAULT_MARGIN = 0.02


@dataclass(frozen=True)
class DistanceField:
    """``grid`` (D, H, W) float32 metres: the distance from each grid node to the nearest
    model point, the axes z (D), y (H), x (W) as ``torch.nn.functional.grid_sample`` reads
    them; ``lo``, ``hi`` (3,) x, y, z of the first and last nodes (model frame, metres)."""
    grid: Tensor
    lo: Tensor
    hi: Tensor


def build_distance_field(points: Tensor | np.ndarray, resolution: int = DEFAULT_RESOLUTION,
                         margin: float = DEFAULT_MARGIN) -> DistanceField:
    """The distance field of one cloud: points (M, 3) metres -> :class:`DistanceField` with
    ``resolution`` nodes per axis over the bounding box grown by ``margin`` (exact nearest
    distances at the nodes, by one cKDTree query)."""
    from scipy.spatial import cKDTree

    pts = np.asarray(torch.as_tensor(points).detach().cpu(), np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) == 0:
        raise ValueError(f"build_distance_field wants points (M, 3), M > 0, got {pts.shape}")
    if resolution < 2:
        raise ValueError(f"build_distance_field: resolution must be >= 2, got {resolution}")
    if not margin >= 0:
        raise ValueError(f"build_distance_field: margin must be >= 0 metres, got {margin}")
    lo, hi = pts.min(0) - margin, pts.max(0) + margin
    hi = np.maximum(hi, lo + 1e-6)                      # a flat cloud still spans each axis
    x, y, z = (np.linspace(lo[i], hi[i], resolution) for i in range(3))
    zz, yy, xx = np.meshgrid(z, y, x, indexing="ij")
    d, _ = cKDTree(pts).query(np.stack([xx, yy, zz], -1).reshape(-1, 3))
    grid = torch.from_numpy(d.reshape(resolution, resolution, resolution)).float()
    return DistanceField(grid, torch.from_numpy(lo).float(), torch.from_numpy(hi).float())


def field_distances(grid: Tensor, lo: Tensor, hi: Tensor, queries: Tensor) -> Tensor:
    """Distance of each query to its object's cloud, read from the fields.

    grid (B, D, H, W), lo / hi (B, 3) (:class:`DistanceField` of each row, stacked),
    queries (B, Q, 3) model frame metres -> (B, Q) metres, in the queries' dtype.
    Trilinear inside the grid; outside, the value at the nearest grid point plus the
    distance to it.  Differentiable w.r.t. the queries.
    """
    if grid.ndim != 4 or lo.shape != (grid.shape[0], 3) or hi.shape != lo.shape \
            or queries.ndim != 3 or queries.shape[0] != grid.shape[0] or queries.shape[-1] != 3:
        raise ValueError(f"field_distances wants grid (B, D, H, W), lo / hi (B, 3) and queries "
                         f"(B, Q, 3), got {tuple(grid.shape)}, {tuple(lo.shape)}, "
                         f"{tuple(hi.shape)} and {tuple(queries.shape)}")
    B, Q = queries.shape[:2]
    q = queries.to(grid.dtype)
    lo, hi = lo.to(q).unsqueeze(1), hi.to(q).unsqueeze(1)                 # (B, 1, 3)
    inside = torch.minimum(torch.maximum(q, lo), hi)
    beyond = (q - inside).norm(dim=-1)                                     # (B, Q)
    coords = (2 * (inside - lo) / (hi - lo) - 1).view(B, 1, 1, Q, 3)       # x, y, z in [-1, 1]
    inner = torch.nn.functional.grid_sample(grid.unsqueeze(1), coords, mode="bilinear",
                                            align_corners=True).view(B, Q)
    return (inner + beyond).to(queries.dtype)


class FieldTable:
    """The distance fields of an object table's model clouds, built on first use.

    ``points`` (O, M, 3): each object's model points (the clouds the DOE scores against).
    Calling it with head indices (B,) -> ``(grid (B, D, H, W), lo (B, 3), hi (B, 3))`` for
    :func:`field_distances`; a field costs about 0.1 s to build at 64^3 (once per object).
    """

    def __init__(self, points: Tensor, resolution: int = DEFAULT_RESOLUTION,
                 margin: float = DEFAULT_MARGIN):
        if points.ndim != 3 or points.shape[-1] != 3:
            raise ValueError(f"FieldTable wants points (O, M, 3), got {tuple(points.shape)}")
        self.points, self.resolution, self.margin = points, resolution, margin
        self._fields: dict[int, DistanceField] = {}

    def field(self, index: int) -> DistanceField:
        """The field of object head ``index`` (built now if it is not yet)."""
        if index not in self._fields:
            f = build_distance_field(self.points[index], self.resolution, self.margin)
            dev = self.points.device            # kept where the clouds are (a GPU: once)
            self._fields[index] = DistanceField(f.grid.to(dev), f.lo.to(dev), f.hi.to(dev))
        return self._fields[index]

    def __call__(self, index: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        fields = [self.field(int(i)) for i in torch.as_tensor(index).reshape(-1).tolist()]
        return (torch.stack([f.grid for f in fields]), torch.stack([f.lo for f in fields]),
                torch.stack([f.hi for f in fields]))
