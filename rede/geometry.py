"""Small batched geometry helpers shared by the DOE solver (``rede.doe``) and the metrics.

Conventions: torch tensors, points are row vectors ``(..., N, 3)``, a pose ``(R, t)`` maps a
model point ``m`` to ``R m + t``; everything works for float32/float64 on CPU and CUDA.
"""
from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch
from scipy.spatial import cKDTree
from torch import Tensor

#: Default budget (elements of one distance matrix chunk) for :func:`nearest_neighbors`:
#: 2**24 elements is 64 MiB in float32.
CHUNK_ELEMENTS = 1 << 24


def transform_points(R: Tensor, t: Tensor, points: Tensor) -> Tensor:
    """``R p + t`` for row-vector points.

    R (..., 3, 3), t (..., 3), points (..., N, 3) -> (..., N, 3) (leading dims broadcast).
    """
    return points @ R.transpose(-1, -2) + t.unsqueeze(-2)


def inverse_transform_points(R: Tensor, t: Tensor, points: Tensor) -> Tensor:
    """``R^T (p - t)``: points from the frame a pose maps into back to its source frame.

    R (..., 3, 3), t (..., 3), points (..., N, 3) -> (..., N, 3) (leading dims broadcast).
    """
    return (points - t.unsqueeze(-2)) @ R


def safe_norm(x: Tensor, dim: int = -1) -> Tensor:
    """Euclidean norm over ``dim`` whose gradient is 0 (not NaN) where the vector is 0."""
    sq = x.square().sum(dim)
    pos = sq > 0
    return torch.where(pos, torch.where(pos, sq, torch.ones_like(sq)).sqrt(), torch.zeros_like(sq))


class NeighbourIndex:
    """The nearest-neighbour index of the project: one fixed reference cloud per batch row,
    queried many times (DOE residuals, ICP iterations, normals, the multi-start search).

    ``refs``: a (B, P, D) tensor, or a sequence of B arrays / tensors (P_b, D) of different
    sizes (``"kdtree"`` only); any dimension D (3 for points, 6 for points with colour).
    ``backend``: ``"kdtree"`` one ``scipy.spatial.cKDTree`` per row, O(M log P) per query
    row, ~20x faster than brute force on CPU for P ~ 1000-2000; ``"cdist"`` brute force with
    ``torch.cdist`` in chunks of at most ``chunk_elements`` distances, the choice on GPUs;
    ``"auto"``: kdtree for CPU (and ragged) references, cdist otherwise. The k-d trees are
    queried with as many threads as torch uses (``torch.get_num_threads()``, the ``--threads``
    of the commands). No autograd: the index is piecewise constant; callers recompute
    distances they differentiate.
    """

    def __init__(self, refs: Tensor | Sequence, backend: str = "auto",
                 chunk_elements: int = CHUNK_ELEMENTS):
        ragged = not isinstance(refs, Tensor)
        if backend == "auto":
            backend = "kdtree" if ragged or refs.device.type == "cpu" else "cdist"
        if backend not in ("kdtree", "cdist"):
            raise ValueError(f"unknown nearest-neighbour backend {backend!r}: "
                             "choose auto, kdtree or cdist")
        if ragged and backend == "cdist":
            raise ValueError("the cdist backend needs one (B, P, D) tensor of references")
        self.backend, self.chunk_elements = backend, int(chunk_elements)
        if backend == "cdist":
            self.refs = refs.detach()
            self.sizes = [refs.shape[1]] * refs.shape[0]
        else:
            rows = refs.detach().cpu().double().numpy() if not ragged else \
                [r.detach().cpu().double().numpy() if isinstance(r, Tensor) else np.asarray(r, np.float64)
                 for r in refs]
            self.trees = [cKDTree(r) for r in rows]
            self.sizes = [len(r) for r in rows]

    def data(self, row: int) -> np.ndarray:
        """The reference points (P, D) of one row, float64 (kdtree backend)."""
        return self.trees[row].data

    def query(self, queries: Tensor, k: int = 1, rows: Tensor | Sequence[int] | None = None,
              bound: float = math.inf) -> tuple[Tensor, Tensor]:
        """queries (b, M, D) for the reference rows ``rows`` (b,) (None: all B)
        -> (dist (b, M), index (b, M) int64), with a trailing (k,) axis when ``k > 1``;
        beyond ``bound`` the distance is inf and the index a valid one (clipped)."""
        q = queries.detach()
        if rows is None:
            sel = list(range(len(self.sizes)))
        else:
            sel = [int(i) for i in (rows.tolist() if isinstance(rows, Tensor) else rows)]
        if self.backend == "kdtree":
            qn = q.cpu().double().numpy()
            workers = torch.get_num_threads()     # torch's thread budget, idle meanwhile
            res = [self.trees[r].query(qb, k=k, distance_upper_bound=bound, workers=workers)
                   for r, qb in zip(sel, qn)]
            d = torch.from_numpy(np.stack([x[0] for x in res])).to(q.device, q.dtype)
            i = np.stack([np.minimum(x[1], self.sizes[r] - 1) for r, x in zip(sel, res)])
            return d, torch.from_numpy(i).to(q.device, torch.long)
        refs = self.refs if rows is None else self.refs[sel]
        B, M = q.shape[:2]
        if M == 0:
            shape = (B, 0) if k == 1 else (B, 0, k)
            return q.new_zeros(shape), torch.zeros(shape, dtype=torch.long, device=q.device)
        step = max(1, self.chunk_elements // max(1, B * refs.shape[1]))
        parts = [torch.cdist(q[:, i:i + step], refs).topk(k, dim=-1, largest=False)
                 for i in range(0, M, step)]
        d, i = torch.cat([p.values for p in parts], 1), torch.cat([p.indices for p in parts], 1)
        if k == 1:
            d, i = d.squeeze(-1), i.squeeze(-1)
        return torch.where(d <= bound, d, torch.full_like(d, math.inf)), i


def nearest_neighbors(queries: Tensor, refs: Tensor, chunk_elements: int = CHUNK_ELEMENTS,
                      backend: str = "auto") -> tuple[Tensor, Tensor]:
    """Distance from every query to its nearest reference point, and that point's index.

    queries (B, Q, 3), refs (B, P, 3) -> (dist (B, Q), index (B, Q) int64).

    The nearest index is found without autograd by a one-off :class:`NeighbourIndex` of
    ``backend`` (``"cdist"``, ``"kdtree"`` or ``"auto"``; ``chunk_elements``: the brute-force
    chunk budget).

    The returned distance is then recomputed exactly from the chosen pair, so it is accurate
    to the dtype's precision and differentiable w.r.t. both ``queries`` and ``refs`` (the
    argmin is piecewise constant).
    """
    if queries.ndim != 3 or refs.ndim != 3 or queries.shape[-1] != 3 or refs.shape[-1] != 3:
        raise ValueError(f"nearest_neighbors wants (B, Q, 3) and (B, P, 3), "
                         f"got {tuple(queries.shape)} and {tuple(refs.shape)}")
    if backend not in ("auto", "cdist", "kdtree"):
        raise ValueError(f"nearest_neighbors: unknown backend {backend!r}")
    B, Q, _ = queries.shape
    P = refs.shape[1]
    if P == 0:
        raise ValueError("nearest_neighbors: no reference points")
    if backend == "auto":
        backend = "kdtree" if queries.device.type == "cpu" else "cdist"
    if Q == 0:
        index = torch.zeros(B, 0, dtype=torch.long, device=queries.device)
    else:
        _, index = NeighbourIndex(refs, backend, chunk_elements).query(queries)
    nearest = refs.gather(1, index.view(B, Q, 1).expand(B, Q, 3))
    return safe_norm(queries - nearest), index
