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
- learning diagnostics - :func:`keypoint_error`, :func:`keypoint_spread_ratio` (how far and
  how collapsed the network's keypoints are), :func:`centroid_random_rotation` (the floor
  pose: true centroid, uniformly random rotation) and :func:`rotation_summary` (median and
  90th percentile rotation error of the objects that are not symmetric).  A network that
  finds the centroid but not the orientation scores close to the floor, and the rotation
  median of a uniformly random rotation is 132 degrees; these make that visible.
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

    Same shapes as :func:`add` -> (B,) metres.  Nearest neighbours by
    :func:`rede.geometry.nearest_neighbors` (cKDTree on CPU, chunked ``torch.cdist`` on GPU),
    exact distances.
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


# --------------------------------------------------------------------------------------------
# learning diagnostics
# --------------------------------------------------------------------------------------------

def posed_keypoints(R_gt, t_gt, keypoints):
    """Model keypoints placed by the true pose: R_gt (B, 3, 3), t_gt (B, 3), keypoints
    (B, K, 3) model frame -> (B, K, 3) camera frame (torch or numpy, like ``R_gt``)."""
    (R_gt, t_gt, kps), as_numpy = _to_torch(R_gt, t_gt, keypoints)
    return _out(transform_points(R_gt, t_gt, kps), as_numpy, True)


def keypoint_error(pred_kps, gt_kps):
    """Mean distance between predicted and true keypoints: (B, K, 3) each -> (B,) metres."""
    (p, g), as_numpy = _to_torch(pred_kps, gt_kps)
    return _out((p - g).norm(dim=-1).mean(-1), as_numpy, True)


def keypoint_spread_ratio(pred_kps, gt_kps):
    """RMS distance of the predicted keypoints from their mean over that of the true ones:
    (B, K, 3) each -> (B,).  1 for keypoints of the right size; votes that average over
    several orientation hypotheses collapse towards the centre and give a ratio well below 1.
    """
    (p, g), as_numpy = _to_torch(pred_kps, gt_kps)

    def rms(x):
        return (x - x.mean(-2, keepdim=True)).square().sum(-1).mean(-1).sqrt()

    return _out(rms(p) / rms(g).clamp_min(1e-12), as_numpy, True)


def centroid_random_rotation(R_gt, t_gt, points, seed: int = 0):
    """The floor pose: the model's centroid at its true place, a uniformly random rotation.

    R_gt (B, 3, 3), t_gt (B, 3), points (B, M, 3) or (M, 3) model points -> (R (B, 3, 3),
    t (B, 3)), the kind of ``R_gt``; rotations drawn by :func:`roma.random_rotmat` from a
    generator seeded with ``seed`` (the same poses for the same inputs).  Scored like an
    estimate, it is what a network that locates objects but guesses their orientation gets.
    """
    R_gt, t_gt, _, _, pts, as_numpy, batched = _batch_pose(R_gt, t_gt, R_gt, t_gt, points)
    gen = torch.Generator().manual_seed(int(seed))
    R = roma.random_rotmat(R_gt.shape[0], dtype=torch.float64, generator=gen)
    R = R.to(dtype=R_gt.dtype, device=R_gt.device)
    m0 = pts.mean(-2)                                                   # (B, 3)
    c_gt = (R_gt @ m0.unsqueeze(-1)).squeeze(-1) + t_gt
    t = c_gt - (R @ m0.unsqueeze(-1)).squeeze(-1)
    return _out(R, as_numpy, batched), _out(t, as_numpy, batched)


@dataclass
class RotationRow:
    """Rotation error of the samples of objects that are not symmetric (degrees), and the
    keypoint diagnostics of all samples; obj_id None for the summary row."""

    obj_id: int | None
    count: int                  # samples of this row with a finite rotation error
    rot_median_deg: float       # NaN for a symmetric object (its geodesic error means little)
    rot_p90_deg: float
    kp_err_mm: float            # mean keypoint error; NaN where none was given
    kp_spread_ratio: float      # median spread ratio


def rotation_summary(obj_id, rot_err_deg, symmetric, kp_err=None, kp_spread=None
                     ) -> tuple[list[RotationRow], RotationRow]:
    """Per-object and overall rotation / keypoint diagnostics of per-sample arrays.

    obj_id (S,), rot_err_deg (S,) degrees, symmetric (S,) bool, kp_err (S,) metres and
    kp_spread (S,) or None -> (rows per object id, the row over all samples).  Rotation
    percentiles only use samples of non-symmetric objects (finite errors); the overall row
    pools them (a median over samples, not a mean of medians).
    """
    obj = np.asarray(obj_id).astype(np.int64).ravel()
    rot = np.asarray(rot_err_deg, np.float64).ravel()
    sym = np.asarray(symmetric, bool).ravel()
    nan = np.full(obj.shape, np.nan)
    kpe = nan if kp_err is None else np.asarray(kp_err, np.float64).ravel()
    kps = nan if kp_spread is None else np.asarray(kp_spread, np.float64).ravel()

    def row(o, sel):
        r = rot[sel & ~sym & np.isfinite(rot)]
        e, s = kpe[sel & np.isfinite(kpe)], kps[sel & np.isfinite(kps)]
        return RotationRow(o, int(r.size),
                           float(np.median(r)) if r.size else float("nan"),
                           float(np.percentile(r, 90)) if r.size else float("nan"),
                           float(e.mean() * 1000.0) if e.size else float("nan"),
                           float(np.median(s)) if s.size else float("nan"))

    rows = [row(int(o), obj == o) for o in np.unique(obj)]
    return rows, row(None, np.ones(obj.shape, bool))


def format_rotation_table(rows: list[RotationRow], overall: RotationRow,
                          names: Mapping[int, str] | None = None) -> str:
    """Fixed-width text of :func:`rotation_summary`'s rows."""
    names = names or {}
    width = max([24] + [len(str(names.get(r.obj_id, r.obj_id))) for r in rows])
    head = (f"{'object':<{width}} {'n':>6} {'rot med':>9} {'rot p90':>9} {'kp err mm':>10} "
            f"{'kp spread':>10}")

    def line(label, r):
        return (f"{label:<{width}} {r.count:>6d} {r.rot_median_deg:>9.1f} {r.rot_p90_deg:>9.1f} "
                f"{r.kp_err_mm:>10.1f} {r.kp_spread_ratio:>10.2f}")

    return "\n".join([head, "-" * len(head)]
                     + [line(str(names.get(r.obj_id, r.obj_id)), r) for r in rows]
                     + ["-" * len(head), line("all (non-symmetric rotations)", overall)])
