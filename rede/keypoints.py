"""Per-object model facts for REDE: surface samples, keypoints, diameter, symmetries.

REDE (like PVN3D) votes for ``K = 9`` keypoints per object: 8 farthest-point-sampled points
on the model surface and the centre of the model's bounding box (last).  The model frame is
the BOP ``models/obj_%06d.ply`` frame; everything here is in metres.

:func:`load_object_table` computes an :class:`ObjectInfo` once per model and caches it on
disk under ``ROOT/models/.rede_cache/`` (keyed by a hash of the PLY's bytes, its
``models_info.json`` entry and the sampling parameters; written atomically), and in memory
per process, so that data-loader workers never recompute it.
"""
from __future__ import annotations

import hashlib
import io
import json
import logging
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

from rede.core import bop

log = logging.getLogger(__name__)

#: Bump when the cached content or its computation changes.
CACHE_VERSION = 3
CACHE_DIRNAME = ".rede_cache"
#: Surface samples the keypoints are chosen from (model points are a prefix of them).
N_DENSE = 4096


# --------------------------------------------------------------------------- pure functions
def farthest_point_sampling(points: np.ndarray, k: int, seed: int = 0) -> np.ndarray:
    """``k`` points of ``points`` (M, 3) -> (k, 3), greedily maximising the minimum distance.

    The first point is the one farthest from the centroid; each next one is the point
    farthest from those already chosen.  Points are visited in an order drawn from ``seed``,
    so that ties (e.g. the eight equidistant corners of a box) are broken by the seed and
    not by the file's vertex order.  Deterministic; O(k M).
    """
    pts = np.asarray(points, np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"farthest_point_sampling wants (M, 3) points, got {pts.shape}")
    k = int(k)
    if k < 0 or k > len(pts):
        raise ValueError(f"cannot pick {k} points out of {len(pts)}")
    if k == 0:
        return np.zeros((0, 3), pts.dtype)
    pts = pts[np.random.default_rng(seed).permutation(len(pts))]
    chosen = np.empty(k, np.int64)
    chosen[0] = np.argmax(((pts - pts.mean(0)) ** 2).sum(1))
    dist = ((pts - pts[chosen[0]]) ** 2).sum(1)
    for i in range(1, k):
        chosen[i] = np.argmax(dist)
        dist = np.minimum(dist, ((pts - pts[chosen[i]]) ** 2).sum(1))
    return pts[chosen]


def bbox_center(points: np.ndarray) -> np.ndarray:
    """Centre of the axis-aligned bounding box of ``points`` (M, 3) -> (3,)."""
    pts = np.asarray(points)
    return (pts.min(0) + pts.max(0)) / 2.0


def model_keypoints(model_points: np.ndarray, n_fps: int = 8, seed: int = 0) -> np.ndarray:
    """(M, 3) surface samples -> (n_fps + 1, 3): FPS keypoints, then the bounding-box centre."""
    pts = np.asarray(model_points)
    return np.concatenate([farthest_point_sampling(pts, n_fps, seed),
                           bbox_center(pts)[None].astype(np.float64)], 0)


def sample_model_points(model, n: int, seed: int = 0, *, faces: np.ndarray | None = None,
                        scale: float | None = None, return_faces: bool = False):
    """``n`` area-uniform samples of a mesh surface -> (n, 3) float64.

    ``model``: a :func:`rede.core.bop.load_ply` dict (BOP models are in mm: ``scale``
    defaults to 0.001, so the result is in metres), a ``trimesh.Trimesh``, or vertices
    (V, 3) with ``faces`` (F, 3) (``scale`` defaults to 1 for both).  A model without faces
    (a point cloud) is sampled from its vertices.  Deterministic given ``seed``.
    ``return_faces``: also return each sample's face index (n,) (-1 when sampled from
    vertices), for :func:`texture_colours_at`.
    """
    import trimesh

    if isinstance(model, dict):
        vertices, faces = model["pts"], model.get("faces")
        scale = 0.001 if scale is None else scale
    elif isinstance(model, trimesh.Trimesh):
        vertices, faces = model.vertices, model.faces
    else:
        vertices = model
    scale = 1.0 if scale is None else float(scale)
    vertices = np.asarray(vertices, np.float64) * scale
    rng = np.random.default_rng(seed)
    def out(pts, face_index):
        pts = np.asarray(pts, np.float64)
        return (pts, np.asarray(face_index, np.int64)) if return_faces else pts

    if faces is None or len(faces) == 0:
        if len(vertices) == 0:
            raise ValueError("cannot sample a model with no vertices")
        return out(vertices[rng.integers(0, len(vertices), int(n))], np.full(int(n), -1))
    mesh = trimesh.Trimesh(vertices, np.asarray(faces), process=False)
    if not mesh.area > 0:
        return out(vertices[rng.integers(0, len(vertices), int(n))], np.full(int(n), -1))
    return out(*trimesh.sample.sample_surface(mesh, int(n), seed=rng))


def texture_colours_at(model: dict, texture: np.ndarray, points: np.ndarray,
                      face_index: np.ndarray) -> np.ndarray | None:
    """Texture colours of surface samples of a :func:`rede.core.bop.load_ply` model (mm):
    points (P, 3) metres on faces ``face_index`` (P,), texture (H, W, 3) uint8 RGB ->
    (P, 3) uint8 (the texel at each point's interpolated UV, OBJ convention: v up), or None
    without UVs or faces."""
    import trimesh

    uv, faces = model.get("texture_uv"), model.get("faces")
    if uv is None or faces is None or not len(faces) or (np.asarray(face_index) < 0).any():
        return None
    tri = np.asarray(model["pts"], np.float64)[faces[face_index]] / 1000.0       # (P, 3, 3)
    bary = trimesh.triangles.points_to_barycentric(tri, np.asarray(points, np.float64))
    bary = np.nan_to_num(bary, nan=1.0 / 3.0)
    uv_p = (np.asarray(uv, np.float64)[faces[face_index]] * bary[..., None]).sum(1)
    H, W = texture.shape[:2]
    rows = np.clip(np.floor((1.0 - uv_p[:, 1] % 1.0) * H).astype(np.int64), 0, H - 1)
    cols = np.clip(np.floor((uv_p[:, 0] % 1.0) * W).astype(np.int64), 0, W - 1)
    return np.ascontiguousarray(texture[rows, cols, :3], np.uint8)


def load_texture(ply_path: Path, model: dict) -> np.ndarray | None:
    """The RGB texture (H, W, 3) uint8 a BOP model names (``comment TextureFile``, beside
    the PLY), or None when it names none or the file is missing or unreadable."""
    import cv2

    name = model.get("texture_file")
    if not name:
        return None
    img = cv2.imread(str(Path(ply_path).parent / name), cv2.IMREAD_COLOR)
    return None if img is None else np.ascontiguousarray(img[..., ::-1])


# --------------------------------------------------------------------------- object table
@dataclass(frozen=True, eq=False)
class ObjectInfo:
    """What the estimator knows about one object (model frame, metres)."""
    obj_id: int
    model_points: np.ndarray        # (M, 3) float32 surface samples, for the loss / residuals
    keypoints: np.ndarray           # (K, 3) float32, K = n_fps + 1, bounding-box centre last
    diameter: float                 # metres
    symmetric: bool                 # models_info gives a discrete or continuous symmetry
    sym_discrete: np.ndarray        # (S, 4, 4) float32 model -> model transforms, metres
    sym_continuous: tuple[tuple[tuple[float, ...], tuple[float, ...]], ...]  # ((axis), (offset m))
    #: (D, 3) float32 dense surface samples and their (D, 3) uint8 colours (None: the model
    #: has no colours), for verifying pose hypotheses (:mod:`rede.multistart`); optional.
    surface_points: np.ndarray | None = None
    surface_colours: np.ndarray | None = None


class ObjectTable(Mapping):
    """``obj_id -> ObjectInfo`` for the objects of one data set, with a dense index.

    ``index_of(obj_id)`` is the position of ``obj_id`` among the sorted ids (0..n-1), for
    per-object heads and embeddings.
    """

    def __init__(self, objects: Mapping[int, ObjectInfo]):
        self._objects = {int(k): objects[k] for k in sorted(objects)}
        self._index = {k: i for i, k in enumerate(self._objects)}

    def __getitem__(self, obj_id: int) -> ObjectInfo:
        return self._objects[int(obj_id)]

    def __iter__(self) -> Iterator[int]:
        return iter(self._objects)

    def __len__(self) -> int:
        return len(self._objects)

    @property
    def obj_ids(self) -> list[int]:
        return list(self._objects)

    def index_of(self, obj_id: int) -> int:
        return self._index[int(obj_id)]


def _symmetries(entry: dict) -> tuple[np.ndarray, tuple]:
    disc = np.asarray([np.asarray(s, float).reshape(4, 4) for s in entry.get("symmetries_discrete", [])
                       ], np.float64).reshape(-1, 4, 4)
    disc[:, :3, 3] /= 1000.0
    cont = tuple((tuple(float(a) for a in s["axis"]),
                  tuple(float(o) / 1000.0 for o in s.get("offset", (0, 0, 0))))
                 for s in entry.get("symmetries_continuous", []))
    return disc.astype(np.float32), cont


def vertex_colours_at(model: dict, points: np.ndarray) -> np.ndarray | None:
    """Colours of a :func:`rede.core.bop.load_ply` model (mm) at surface points (P, 3) metres:
    the nearest vertex's -> (P, 3) uint8, or None when the model has no vertex colours."""
    from scipy.spatial import cKDTree

    colors = model.get("colors")
    if colors is None or len(colors) != len(model["pts"]):
        return None
    _, nearest = cKDTree(np.asarray(model["pts"], np.float64) / 1000.0).query(points)
    return np.asarray(colors, np.uint8)[nearest]


def compute_object_info(obj_id: int, ply: dict, entry: dict, n_model_points: int = 500,
                        n_fps: int = 8, seed: int = 0, texture: np.ndarray | None = None
                        ) -> ObjectInfo:
    """An :class:`ObjectInfo` from a loaded PLY (mm) and its ``models_info`` entry (mm).
    Surface colours come from ``texture`` (H, W, 3) uint8 (:func:`load_texture`) when the
    model has UVs, else from its vertex colours."""
    dense, face_index = sample_model_points(ply, max(N_DENSE, n_model_points), seed,
                                            return_faces=True)
    kps = model_keypoints(dense, n_fps, seed)
    diameter = float(entry["diameter"]) / 1000.0 if "diameter" in entry else \
        bop.model_info(ply["pts"])["diameter"] / 1000.0
    disc, cont = _symmetries(entry)
    colors = None if texture is None else texture_colours_at(ply, texture, dense, face_index)
    if colors is None:
        colors = vertex_colours_at(ply, dense)
    return ObjectInfo(obj_id=int(obj_id), model_points=dense[:n_model_points].astype(np.float32),
                      keypoints=kps.astype(np.float32), diameter=diameter,
                      symmetric=bool(len(disc) or len(cont)), sym_discrete=disc, sym_continuous=cont,
                      surface_points=dense.astype(np.float32), surface_colours=colors)


def _to_npz(info: ObjectInfo) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, obj_id=info.obj_id, model_points=info.model_points, keypoints=info.keypoints,
             diameter=info.diameter, symmetric=info.symmetric, sym_discrete=info.sym_discrete,
             sym_continuous=json.dumps(info.sym_continuous),
             **({} if info.surface_points is None else {"surface_points": info.surface_points}),
             **({} if info.surface_colours is None else {"surface_colours": info.surface_colours}))
    return buf.getvalue()


def _from_npz(path: Path) -> ObjectInfo:
    with np.load(path) as z:
        cont = tuple((tuple(a), tuple(o)) for a, o in json.loads(str(z["sym_continuous"])))
        return ObjectInfo(obj_id=int(z["obj_id"]), model_points=z["model_points"],
                          keypoints=z["keypoints"], diameter=float(z["diameter"]),
                          symmetric=bool(z["symmetric"]), sym_discrete=z["sym_discrete"],
                          sym_continuous=cont,
                          surface_points=z["surface_points"] if "surface_points" in z else None,
                          surface_colours=next((z[k] for k in ("surface_colours",
                                                               "surface_colors") if k in z), None))


@lru_cache(maxsize=256)
def _cached_object_info(obj_id: int, ply_path: str, ply_stat: tuple, entry_json: str,
                        n_model_points: int, n_fps: int, seed: int) -> ObjectInfo:
    """One object's info: from the disk cache when there, else computed and stored.

    ``ply_stat`` (mtime, size) only keys the in-memory cache; the disk cache is keyed by content.
    """
    path = Path(ply_path)
    raw = path.read_bytes()
    texture = bop.ply_texture_file(raw)             # the texture's content keys it too
    if texture and (path.parent / texture).is_file():
        raw += (path.parent / texture).read_bytes()
    key = hashlib.sha1(raw + entry_json.encode()
                       + f"|v{CACHE_VERSION}|{n_model_points}|{n_fps}|{seed}|{N_DENSE}".encode())
    cache = path.parent / CACHE_DIRNAME / f"{path.stem}_{key.hexdigest()[:16]}.npz"
    if cache.is_file():
        try:
            return _frozen(_from_npz(cache))
        except Exception as e:  # corrupt cache: recompute and overwrite
            log.warning("ignoring unreadable object cache %s (%s)", cache, e)
    ply = bop.load_ply(path)
    info = compute_object_info(obj_id, ply, json.loads(entry_json), n_model_points, n_fps, seed,
                               load_texture(path, ply))
    try:
        cache.parent.mkdir(exist_ok=True)
        bop.atomic_write_bytes(cache, _to_npz(info))
    except OSError as e:  # read-only data set: keep the in-memory copy only
        log.info("cannot write object cache %s (%s); keeping it in memory", cache, e)
    return _frozen(info)


def _frozen(info: ObjectInfo) -> ObjectInfo:
    """Make the arrays of a cached (shared) info read-only."""
    for a in (info.model_points, info.keypoints, info.sym_discrete, info.surface_points,
              info.surface_colours):
        if a is not None:
            a.flags.writeable = False
    return info


def load_object_table(root: Path, obj_ids=None, n_model_points: int = 500, n_fps: int = 8,
                      seed: int = 0) -> ObjectTable:
    """The :class:`ObjectTable` of data set ``root`` (all of ``models_info.json``, or ``obj_ids``).

    Raises :class:`rede.core.bop.BOPFormatError` naming the file when a model or its
    ``models_info`` entry is missing.
    """
    root = Path(root)
    infos = bop.load_models_info(root)
    ids = sorted(infos) if obj_ids is None else sorted({int(i) for i in obj_ids})
    table = {}
    for obj_id in ids:
        if obj_id not in infos:
            raise bop.BOPFormatError(f"object {obj_id} has no entry in "
                                     f"{root / 'models' / 'models_info.json'}")
        path = bop.model_path(root, obj_id)
        try:
            st = path.stat()
        except FileNotFoundError:
            raise bop.BOPFormatError(f"missing model file: {path}") from None
        table[obj_id] = _cached_object_info(obj_id, str(path.resolve()), (st.st_mtime_ns, st.st_size),
                                            json.dumps(infos[obj_id], sort_keys=True),
                                            int(n_model_points), int(n_fps), int(seed))
    return ObjectTable(table)
