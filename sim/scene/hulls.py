"""Convex decompositions for fast physics: read the parts, merge them, mass properties.

A V-HACD decomposition of a YCB object has 60-150 convex parts; a pile of eight such compounds
costs PyBullet ~2 s of CPU per simulated second, twelve times as much as single hulls. Most
parts can be merged without changing the shape much (a can or a box is convex as a whole), so
:func:`merge_hulls` clusters the parts top-down: a cluster is kept as the convex hull of its
parts when that hull adds less than ``max_concavity`` (a fraction of the object's volume) of
empty space, otherwise it is split in two along its principal axis and both halves are tried
again. Empty space is measured on a voxel grid (points inside the hull but inside no part).

All functions are pure; :func:`load_hulls` caches per process.
"""
from __future__ import annotations

import functools
import hashlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy import ndimage
from scipy.spatial import ConvexHull, QhullError

from rede.core.atomic import atomic_path
from sim.scene.objects import ObjectSetError, default_cache_dir


@dataclass(frozen=True)
class HullSet:
    """A collision shape as convex parts in mesh units, with its mass properties."""
    hulls: tuple[np.ndarray, ...]     # each (V_i, 3) vertices of one convex part, mesh units
    com: np.ndarray                   # (3,) centre of mass, mesh units (uniform density)
    axes: np.ndarray                  # (3, 3) principal axes of inertia as columns, det +1
    inertia: np.ndarray               # (3,) principal moments per unit mass, mesh units^2
    radius: float                     # max distance of a hull vertex from com, mesh units
    n_parts: int                      # parts in the file before merging

    @property
    def vertices(self) -> np.ndarray:
        """(V, 3) all hull vertices, mesh units."""
        return np.concatenate(self.hulls)

    def to_obj(self) -> str:
        """The hulls as OBJ text, one ``o`` object (the faces of its convex hull) per part."""
        lines, base = [], 1
        for i, v in enumerate(self.hulls):
            hull = ConvexHull(v)
            pts = hull.points[hull.vertices]
            remap = np.full(len(hull.points), -1)
            remap[hull.vertices] = np.arange(len(hull.vertices))
            lines.append(f"o hull_{i}")
            lines += [f"v {x:.9g} {y:.9g} {z:.9g}" for x, y, z in pts]
            lines += [f"f {a + base} {b + base} {c + base}" for a, b, c in remap[hull.simplices]]
            base += len(pts)
        return "\n".join(lines) + "\n"


def _hull(points: np.ndarray) -> ConvexHull | None:
    try:
        return ConvexHull(points)
    except (QhullError, ValueError):     # fewer than 4 points or coplanar
        return None


def read_parts(path: str | Path) -> list[np.ndarray]:
    """Convex parts (vertices, (V_i, 3) each) of a collision mesh file: its connected
    components (an STL soup of hulls or a multi-part OBJ alike); flat fragments are dropped."""
    import trimesh
    path = Path(path)
    try:
        with np.errstate(invalid="ignore", divide="ignore"):   # degenerate soup triangles
            mesh = trimesh.load(path, force="mesh")
            pieces = mesh.split(only_watertight=False)
    except Exception as e:  # trimesh raises many types for unreadable files
        raise ObjectSetError(f"cannot read collision mesh {path}: {e}") from None
    parts = []
    size = float(np.ptp(mesh.vertices, axis=0).max()) if len(mesh.vertices) else 0.0
    for part in pieces:
        h = _hull(np.asarray(part.vertices, float))
        if h is not None and h.volume > 1e-9 * size ** 3:
            parts.append(h.points[h.vertices])
    if not parts:
        raise ObjectSetError(f"collision mesh {path} has no convex part with a volume")
    return parts


def _inside(eq: np.ndarray, pts: np.ndarray, tol: float) -> np.ndarray:
    """(N,) points (N, 3) inside the hull with facet equations eq (F, 4)."""
    return np.all(pts @ eq[:, :3].T + eq[:, 3] <= tol, axis=1)


def merge_hulls(parts: list[np.ndarray], max_depth: float, surface: np.ndarray | None = None,
                max_cells: int = 40) -> list[np.ndarray]:
    """Merge convex parts (V_i, 3) into fewer convex hulls such that no point of a merged hull
    lies deeper than ``max_depth`` (mesh units) outside the object; 0 returns the parts.

    The object is the union of the parts and, when ``surface`` (S, 3) points densely sampled
    on the visual mesh are given, the solid they enclose (decompositions leave cracks and
    notches the merged hulls may fill). Measured on a voxel grid of at most ``max_cells``
    cells along the longest side.
    """
    parts = [np.asarray(p, float) for p in parts]
    if max_depth <= 0 or len(parts) == 1:
        return parts
    allv = np.concatenate(parts)
    lo, hi = allv.min(0), allv.max(0)
    step = max(float((hi - lo).max()) / max_cells, max_depth / 4)
    lo, hi = lo - 2 * step, hi + 2 * step
    axes = [np.arange(a + step / 2, b, step) for a, b in zip(lo, hi)]
    shape = tuple(len(a) for a in axes)
    pts = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    tol = 1e-9 * step
    solid = np.zeros(len(pts), bool)
    vols, cents = np.empty(len(parts)), np.empty((len(parts), 3))
    for i, p in enumerate(parts):
        h = ConvexHull(p)
        vols[i], cents[i] = h.volume, p.mean(0)
        box = np.all((pts >= p.min(0) - tol) & (pts <= p.max(0) + tol), axis=1)
        solid[box] |= _inside(h.equations, pts[box], tol)
    grid = solid.reshape(shape)
    if surface is not None and len(surface):
        cells = np.floor((np.asarray(surface, float) - lo) / step).astype(int)
        cells = cells[np.all((cells >= 0) & (cells < shape), axis=1)]
        grid[tuple(cells.T)] = True
    # close one-cell cracks, fill enclosed space (the inside of the visual surface)
    grid = ndimage.binary_fill_holes(ndimage.binary_closing(grid, iterations=1))
    depth = ndimage.distance_transform_edt(~grid, sampling=step)
    deep = pts[depth.reshape(-1) > max_depth]        # cells no merged hull may contain

    def ok(h: ConvexHull) -> bool:
        box = np.all((deep >= h.min_bound - tol) & (deep <= h.max_bound + tol), axis=1)
        return not _inside(h.equations, deep[box], tol).any()

    out: list[np.ndarray] = []
    todo = [np.arange(len(parts))]
    while todo:
        idx = todo.pop()
        h = _hull(np.concatenate([parts[i] for i in idx])) if len(idx) > 1 else None
        if len(idx) == 1 or h is None or ok(h):
            out.append(h.points[h.vertices] if h is not None else parts[idx[0]])
            continue
        todo += _split(cents[idx], vols[idx], idx)
    return out


def surface_points(mesh_path: str | Path, spacing: float) -> np.ndarray:
    """(S, 3) points on a mesh's surface, at most ``spacing`` apart: a barycentric lattice on
    every triangle, fine enough for its longest edge."""
    import trimesh
    try:
        with np.errstate(invalid="ignore", divide="ignore"):   # degenerate triangles
            mesh = trimesh.load(Path(mesh_path), force="mesh")
    except Exception as e:  # trimesh raises many types for unreadable files
        raise ObjectSetError(f"cannot read mesh {mesh_path}: {e}") from None
    tri = np.asarray(mesh.vertices, float)[np.asarray(mesh.faces)]          # (F, 3, 3)
    edges = np.linalg.norm(tri - np.roll(tri, 1, axis=1), axis=2).max(1)
    k = np.maximum(1, np.ceil(edges / spacing)).astype(int)
    out = [np.asarray(mesh.vertices, float)]
    for kk in np.unique(k[k > 1]):
        i, j = np.meshgrid(np.arange(kk + 1), np.arange(kk + 1), indexing="ij")
        keep = i + j <= kk
        w = np.stack([i[keep], j[keep], kk - i[keep] - j[keep]], 1) / kk     # (L, 3)
        out.append(np.einsum("lk,fkd->fld", w, tri[k == kk]).reshape(-1, 3))
    return np.concatenate(out)


def _split(c: np.ndarray, w: np.ndarray, idx: np.ndarray) -> list[np.ndarray]:
    """Two groups of ``idx`` by weighted 2-means of the centroids c (n, 3), weights w (n,),
    started from the extremes along the principal axis (deterministic)."""
    mean = np.average(c, axis=0, weights=w)
    _, _, vt = np.linalg.svd((c - mean) * np.sqrt(w)[:, None], full_matrices=False)
    proj = (c - mean) @ vt[0]
    centers = c[[np.argmin(proj), np.argmax(proj)]]
    label = None
    for _ in range(20):
        new = np.argmin(((c[:, None] - centers[None]) ** 2).sum(-1), axis=1)
        if label is not None and np.array_equal(new, label):
            break
        label = new
        if label.min() == label.max():
            break
        centers = np.stack([np.average(c[label == k], axis=0, weights=w[label == k]) for k in (0, 1)])
    if label.min() == label.max():              # all centroids equal: split the list in half
        order = np.argsort(proj, kind="stable")
        return [idx[order[: len(idx) // 2]], idx[order[len(idx) // 2:]]]
    return [idx[label == 0], idx[label == 1]]


def mass_properties(parts: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Centre of mass (3,), principal axes (3, 3) (columns, det +1) and principal moments per
    unit mass (3,) of the union of convex parts at uniform density (overlaps counted twice)."""
    import trimesh
    union = trimesh.util.concatenate([trimesh.convex.convex_hull(p) for p in parts])
    com = np.asarray(union.center_mass, float)
    moments, axes = np.linalg.eigh(np.asarray(union.moment_inertia, float) / union.volume)
    if np.linalg.det(axes) < 0:
        axes[:, 2] *= -1
    return com, axes, np.clip(moments, 1e-12, None)


_CACHE_VERSION = "hulls-v1"


def _digest(*paths: Path, extra: str) -> str:
    h = hashlib.sha1(f"{_CACHE_VERSION}|{extra}".encode())
    for path in paths:
        with open(path, "rb") as f:
            for chunk in iter(lambda: f.read(1 << 20), b""):
                h.update(chunk)
    return h.hexdigest()[:24]


def _compute(collision_path: Path, mesh_path: Path | None, max_depth: float) -> HullSet:
    parts = read_parts(collision_path)
    com, axes, inertia = mass_properties(parts)
    surface = None
    if mesh_path is not None and max_depth > 0:
        size = float(np.ptp(np.concatenate(parts), axis=0).max())
        surface = surface_points(mesh_path, size / 80)
    hulls = merge_hulls(parts, max_depth, surface)
    radius = float(np.linalg.norm(np.concatenate(hulls) - com, axis=1).max())
    return HullSet(hulls=tuple(hulls), com=com, axes=axes, inertia=inertia, radius=radius,
                   n_parts=len(parts))


@functools.lru_cache(maxsize=256)
def load_hulls(collision_path: str | Path, mesh_path: str | Path | None = None,
               max_depth: float = 0.0, cache_dir: str | Path | None = None) -> HullSet:
    """The collision shape of an object for PyBullet, cached per process and on disk.

    ``collision_path``: convex decomposition (STL soup or multi-part OBJ); ``mesh_path``: the
    visual mesh in the same frame, which tells the merging what is inside the object;
    ``max_depth`` (mesh units): how deep a merged hull may reach outside the object (0 keeps
    the parts as they are). Mass properties are those of the parts as given. The result is
    stored under ``<cache_dir>/hulls`` (default :func:`sim.scene.objects.default_cache_dir`), keyed
    by the files' content and ``max_depth``.
    """
    collision_path = Path(collision_path)
    mesh_path = Path(mesh_path) if mesh_path is not None and max_depth > 0 else None
    for path in (collision_path, mesh_path):
        if path is not None and not path.is_file():
            raise ObjectSetError(f"mesh file not found: {path}")
    folder = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    key = _digest(*[p for p in (collision_path, mesh_path) if p is not None], extra=f"{max_depth:.9g}")
    out = folder / "hulls" / f"{key}.npz"
    if out.is_file():
        try:
            with np.load(out) as z:
                splits = np.cumsum(z["counts"])[:-1]
                return HullSet(hulls=tuple(np.split(z["vertices"], splits)), com=z["com"], axes=z["axes"],
                               inertia=z["inertia"], radius=float(z["radius"]), n_parts=int(z["n_parts"]))
        except (OSError, KeyError, ValueError):
            pass                                        # unreadable cache entry: recompute
    hs = _compute(collision_path, mesh_path, max_depth)
    with atomic_path(out, ".npz") as tmp:
        np.savez(tmp, vertices=hs.vertices, counts=[len(h) for h in hs.hulls], com=hs.com, axes=hs.axes,
                 inertia=hs.inertia, radius=hs.radius, n_parts=hs.n_parts)
    return hs
