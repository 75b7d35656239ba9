"""6D pose metrics in the YCB-Video toolbox / PVN3D conventions.

Two kinds of function:

- per-sample distances - :func:`add`, :func:`adds`, :func:`add_or_adds`,
  :func:`rotation_error_deg`, :func:`translation_error`: batched torch code.  They take torch
  tensors *or* numpy arrays and return the same kind as ``R`` (numpy in -> float64 numpy out).
  Shapes: ``R (B, 3, 3)``, ``t (B, 3)``, model points ``(B, M, 3)`` or shared ``(M, 3)``;
  an unbatched pose ``R (3, 3)``, ``t (3,)`` gives a scalar.  Metres and degrees.
- summaries - :func:`auc`, :func:`accuracy_below`, :func:`accuracy_below_diameter`,
  :func:`per_object_table`, :func:`format_table`: numpy, any array-like in, floats out, in
  percent.
"""
from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass

import numpy as np
import roma
import torch

from rede.geometry import nearest_neighbors, transform_points


# --------------------------------------------------------------------------------------------
# per-sample distances
# --------------------------------------------------------------------------------------------

def _to_torch(*arrays):
    """Tensors of one dtype/device (numpy -> float64 CPU); also whether to return numpy."""
    as_numpy = not isinstance(arrays[0], torch.Tensor)
    ref = next((a for a in arrays if isinstance(a, torch.Tensor)), None)
    dtype = ref.dtype if ref is not None and ref.is_floating_point() else torch.float64
    device = ref.device if ref is not None else torch.device("cpu")
    return [a.to(dtype=dtype, device=device) if isinstance(a, torch.Tensor)
            else torch.from_numpy(np.array(a, dtype=np.float64)).to(dtype=dtype, device=device)
            for a in arrays], as_numpy   # np.array copies: read-only arrays are fine


def _out(x: torch.Tensor, as_numpy: bool, batched: bool):
    x = x if batched else x[0]
    return x.detach().cpu().numpy().astype(np.float64) if as_numpy else x


def _batch_pose(R, t, R_gt, t_gt, points):
    (R, t, R_gt, t_gt, points), as_numpy = _to_torch(R, t, R_gt, t_gt, points)
    batched = R.ndim == 3
    if not batched:
        R, t, R_gt, t_gt = R[None], t[None], R_gt[None], t_gt[None]
    if points.ndim == 2:
        points = points.expand(R.shape[0], *points.shape)
    return R, t, R_gt, t_gt, points, as_numpy, batched


def add(R, t, R_gt, t_gt, points):
    """ADD: mean distance between the model points under the estimate and under the truth.

    R (B, 3, 3), t (B, 3), R_gt, t_gt likewise, points (B, M, 3) or (M, 3) -> (B,) metres.
    """
    R, t, R_gt, t_gt, pts, as_numpy, batched = _batch_pose(R, t, R_gt, t_gt, points)
    d = (transform_points(R, t, pts) - transform_points(R_gt, t_gt, pts)).norm(dim=-1)
    return _out(d.mean(-1), as_numpy, batched)


def adds(R, t, R_gt, t_gt, points):
    """ADD-S: mean over the GT-placed points of the distance to the nearest estimated point.

    Same shapes as :func:`add` -> (B,) metres.  Brute-force nearest neighbours
    (:func:`rede.geometry.nearest_neighbors`, chunked ``torch.cdist``), exact distances.
    """
    R, t, R_gt, t_gt, pts, as_numpy, batched = _batch_pose(R, t, R_gt, t_gt, points)
    d, _ = nearest_neighbors(transform_points(R_gt, t_gt, pts), transform_points(R, t, pts))
    return _out(d.mean(-1), as_numpy, batched)


def add_or_adds(R, t, R_gt, t_gt, points, symmetric):
    """ADD(-S): ADD-S where ``symmetric`` (bool, or (B,) bools), ADD elsewhere -> (B,) metres."""
    a = add(R, t, R_gt, t_gt, points)
    s = adds(R, t, R_gt, t_gt, points)
    if isinstance(a, torch.Tensor):
        sym = torch.as_tensor(np.asarray(symmetric) if not isinstance(symmetric, torch.Tensor)
                              else symmetric, dtype=torch.bool, device=a.device)
        return torch.where(sym, s, a)
    return np.where(np.asarray(symmetric, dtype=bool), s, a)


def rotation_error_deg(R, R_gt):
    """Geodesic angle between rotations: R, R_gt (B, 3, 3) or (3, 3) -> (B,) or scalar, degrees."""
    (R, R_gt), as_numpy = _to_torch(R, R_gt)
    d = torch.rad2deg(roma.rotmat_geodesic_distance(R, R_gt))
    return d.detach().cpu().numpy().astype(np.float64) if as_numpy else d


def translation_error(t, t_gt):
    """Euclidean translation error: t, t_gt (B, 3) or (3,) -> (B,) or scalar, metres."""
    (t, t_gt), as_numpy = _to_torch(t, t_gt)
    d = (t - t_gt).norm(dim=-1)
    return d.detach().cpu().numpy().astype(np.float64) if as_numpy else d


# --------------------------------------------------------------------------------------------
# summaries
# --------------------------------------------------------------------------------------------

def _distances(distances) -> np.ndarray:
    if isinstance(distances, torch.Tensor):
        distances = distances.detach().cpu().numpy()
    d = np.asarray(distances, dtype=np.float64).ravel().copy()
    d[np.isnan(d)] = np.inf          # a failed estimate counts as wrong
    return d


def auc(distances, max_threshold: float = 0.1) -> float:
    """Area under the accuracy-threshold curve on [0, max_threshold], in percent.

    The YCB-Video toolbox / PVN3D computation: distances above the threshold become inf,
    sort, accuracy = cumulative fraction (of *all* samples), then the VOC-style area
    ``sum (rec_i - rec_{i-1}) * prec_i`` over ``rec = [0, d_finite..., max]``,
    ``prec = [0, acc..., acc_last]``, divided by ``max_threshold`` and times 100.
    100 when every distance is 0, 0 when none is <= max_threshold; NaN for no samples.
    """
    d = _distances(distances)
    n = d.size
    if n == 0:
        return float("nan")
    d[d > max_threshold] = np.inf
    d = np.sort(d)
    acc = np.arange(1, n + 1, dtype=np.float64) / n
    finite = np.isfinite(d)
    if not finite.any():
        return 0.0
    rec = np.concatenate([[0.0], d[finite], [max_threshold]])
    prec = np.concatenate([[0.0], acc[finite], [acc[finite][-1]]])
    prec = np.maximum.accumulate(prec)
    i = np.flatnonzero(rec[1:] != rec[:-1]) + 1
    return float(np.sum((rec[i] - rec[i - 1]) * prec[i]) / max_threshold * 100.0)


def accuracy_below(distances, threshold: float) -> float:
    """Percent of distances strictly below ``threshold`` (e.g. ADD-S < 0.02 m); NaN if none."""
    d = _distances(distances)
    return float(np.mean(d < threshold) * 100.0) if d.size else float("nan")


def accuracy_below_diameter(distances, diameters, frac: float = 0.1) -> float:
    """Percent of distances strictly below ``frac`` times the object diameter (ADD(-S) < 0.1 d).

    distances (S,), diameters (S,) or a scalar, metres.
    """
    d = _distances(distances)
    if not d.size:
        return float("nan")
    return float(np.mean(d < frac * np.broadcast_to(np.asarray(diameters, float), d.shape))
                 * 100.0)


@dataclass
class ObjectRow:
    """One line of :func:`per_object_table` (percentages); obj_id None for summary rows."""

    obj_id: int | None
    count: int
    adds_auc: float          # ADD-S AUC (0-10 cm)
    add_s_auc: float         # ADD(-S) AUC (0-10 cm)
    adds_below_2cm: float    # ADD-S < 2 cm
    add_s_below_01d: float   # ADD(-S) < 0.1 diameter


@dataclass
class ObjectTable:
    rows: list[ObjectRow]    # one per object id, ascending
    mean: ObjectRow          # unweighted mean of the rows (count: all samples)
    pooled: ObjectRow        # the metrics over all samples pooled ("ALL" in PVN3D tables)


def _row(obj_id, adds_d, add_s_d, diam) -> ObjectRow:
    return ObjectRow(obj_id, int(adds_d.size), auc(adds_d), auc(add_s_d),
                     accuracy_below(adds_d, 0.02), accuracy_below_diameter(add_s_d, diam))


def per_object_table(records: Iterable[Mapping]) -> ObjectTable:
    """Per-object ADD-S / ADD(-S) summary of per-sample records.

    Each record is a mapping with ``obj_id``, ``adds``, ``add``, ``diameter`` (metres),
    ``symmetric`` (bool) and optionally ``add_or_adds`` (else derived: ADD-S if symmetric,
    ADD otherwise).  Returns an :class:`ObjectTable`.
    """
    recs = list(records)
    if not recs:
        raise ValueError("per_object_table: no records")
    obj = np.array([int(r["obj_id"]) for r in recs])
    s = np.array([float(r["adds"]) for r in recs])
    a_s = np.array([float(r["add_or_adds"]) if "add_or_adds" in r else
                    (float(r["adds"]) if r["symmetric"] else float(r["add"])) for r in recs])
    diam = np.array([float(r["diameter"]) for r in recs])
    rows = [_row(int(o), s[obj == o], a_s[obj == o], diam[obj == o]) for o in np.unique(obj)]
    fields = ("adds_auc", "add_s_auc", "adds_below_2cm", "add_s_below_01d")
    mean = ObjectRow(None, len(recs), *[float(np.mean([getattr(r, f) for r in rows]))
                                        for f in fields])
    return ObjectTable(rows, mean, _row(None, s, a_s, diam))


def format_table(table: ObjectTable, names: Mapping[int, str] | None = None) -> str:
    """Fixed-width text of a :class:`ObjectTable`; ``names`` maps obj_id -> display name."""
    names = names or {}
    head = ("object", "n", "ADD-S AUC", "ADD(-S) AUC", "ADD-S<2cm", "ADD(-S)<0.1d")
    width = max([24] + [len(str(names.get(r.obj_id, r.obj_id))) for r in table.rows])

    def line(label, r: ObjectRow) -> str:
        return (f"{label:<{width}} {r.count:>6d} {r.adds_auc:>10.2f} {r.add_s_auc:>12.2f} "
                f"{r.adds_below_2cm:>10.2f} {r.add_s_below_01d:>13.2f}")

    out = [f"{head[0]:<{width}} {head[1]:>6} {head[2]:>10} {head[3]:>12} {head[4]:>10} "
           f"{head[5]:>13}"]
    out.append("-" * len(out[0]))
    out += [line(str(names.get(r.obj_id, r.obj_id)), r) for r in table.rows]
    out.append("-" * len(out[0]))
    out.append(line("mean over objects", table.mean))
    out.append(line("all samples", table.pooled))
    return "\n".join(out)
