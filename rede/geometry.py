"""Small batched geometry helpers shared by the DOE solver (``rede.doe``) and the metrics.

Conventions: torch tensors, points are row vectors ``(..., N, 3)``, a pose ``(R, t)`` maps a
model point ``m`` to ``R m + t``; everything works for float32/float64 on CPU and CUDA.
"""
from __future__ import annotations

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


def nearest_neighbors(queries: Tensor, refs: Tensor, chunk_elements: int = CHUNK_ELEMENTS,
                      backend: str = "auto") -> tuple[Tensor, Tensor]:
    """Distance from every query to its nearest reference point, and that point's index.

    queries (B, Q, 3), refs (B, P, 3) -> (dist (B, Q), index (B, Q) int64).

    The nearest index is found without autograd by ``backend``:

    - ``"cdist"``: brute force, O(B Q P) distance evaluations with ``torch.cdist``
      (matrix-product mode) over chunks of queries, at most ``chunk_elements`` distances per
      chunk (memory ~ 4 bytes each in float32); the choice on GPUs;
    - ``"kdtree"``: one ``scipy.spatial.cKDTree`` per batch element, O(Q log P) per element;
      ~20x faster than brute force on CPU for P ~ 1000-2000 (CPU tensors only);
    - ``"auto"``: ``"kdtree"`` for CPU tensors, ``"cdist"`` otherwise.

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
    with torch.no_grad():
        q, r = queries.detach(), refs.detach()
        if Q == 0:
            index = torch.zeros(B, 0, dtype=torch.long, device=queries.device)
        elif backend == "kdtree":
            qn, rn = q.cpu().double().numpy(), r.cpu().double().numpy()
            index = torch.stack([torch.from_numpy(cKDTree(rn[b]).query(qn[b])[1])
                                 for b in range(B)]).to(device=queries.device, dtype=torch.long)
        else:
            rows = max(1, int(chunk_elements) // max(1, B * P))
            index = torch.cat([torch.cdist(q[:, i:i + rows], r).argmin(-1)
                               for i in range(0, Q, rows)], dim=1)
    nearest = refs.gather(1, index.view(B, Q, 1).expand(B, Q, 3))
    return safe_norm(queries - nearest), index
