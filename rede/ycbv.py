"""YCB-Video in its native layout: a frame source for :class:`rede.data.PoseDataset`, and the
object table of its models in the YCB-Video model frame.

Layout (Xiang et al., PoseCNN, RSS 2018)::

    ROOT/data/NNNN/NNNNNN-color.png    (H, W, 3) RGB
    ROOT/data/NNNN/NNNNNN-depth.png    uint16; depth in metres = value / factor_depth
    ROOT/data/NNNN/NNNNNN-label.png    uint8 per-pixel object id (the YCB-Video id, 0 background)
    ROOT/data/NNNN/NNNNNN-meta.mat     poses (3, 4, n) [R|t] model -> camera, metres, YCB-Video
                                       model frame; intrinsic_matrix (3, 3); factor_depth (1, 1),
                                       typically 10000; cls_indexes (n, 1) 1-based object ids
    ROOT/image_sets/keyframe.txt       frame names, one a line: ``0048/000001`` (under data/)
    ROOT/image_sets/classes.txt        object names, one a line, in id order (optional)
    ROOT/models/<name>/points.xyz      model points, metres, YCB-Video model frame

Frames (:func:`resolve_frames`): a list file (``image_sets/keyframe.txt``, or a name such as
``keyframe`` for ``ROOT/image_sets/keyframe.txt``), a glob relative to ROOT
(``data/0048/*-color.png``), or a list of names.  A frame ``NNNN/NNNNNN`` has
``frame = (scene_id NNNN, im_id NNNNNN, gt_id)``, ``gt_id`` the object's position in
``cls_indexes``; an object's mask is ``label == obj_id`` (YCB-Video shows each object at
most once per frame).  YCB-Video has no amodal masks, hence no ``visib_fract``: instances
are kept or dropped by their visible pixel count (``min_pixels``, read from the label image).

Models (:func:`load_ycbv_models`), all in the YCB-Video model frame, metres:

- YCB-Video's ``models/<name>/points.xyz``; ids from ``ROOT/image_sets/classes.txt`` when
  there is one, else from the YCB-Video table shipped with :mod:`sim.scene.ycb_fetch`;
- a YCB objects folder (``<id>/google_16k/textured.obj`` + ``objects.json``, as
  ``rede assets fetch-ycb`` writes it), each mesh moved into the YCB-Video frame with its
  ``T_g16k_to_ycbv`` (``v_ycbv = T v_g16k``);
- a BOP ``models/`` folder (``models_info.json``, e.g. BOP's ycbv, or ``rede datagen
  --model-frame ycbv``): :func:`rede.keypoints.load_object_table`.

``symmetric`` follows YCB-Video's ADD-S protocol (``symmetric_for_adds``: bowl, wood block,
both clamps, foam brick) for the first two; no discrete symmetries are listed.
"""
from __future__ import annotations

import glob as globlib
import json
from functools import lru_cache
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np

from rede.core import bop
from rede.core.errors import UserError
from rede.data import AnnotatedFrame, DataError
from rede.keypoints import (
    N_DENSE,
    ObjectInfo,
    ObjectTable,
    load_object_table,
    model_keypoints,
    sample_model_points,
)

SUFFIXES = {"color": "-color.png", "depth": "-depth.png", "label": "-label.png",
            "meta": "-meta.mat"}
DEFAULT_FRAMES = "keyframe"
META_KEYS = ("poses", "intrinsic_matrix", "factor_depth", "cls_indexes")
#: bounding-box centres further apart than this (metres) mean another model frame
FRAME_TOLERANCE = 0.01


class YCBVFormatError(UserError):
    """A YCB-Video file is missing or malformed; the message names it."""


# --------------------------------------------------------------------------- frames
def resolve_frames(root: Path, frames: str | Path | Sequence[str] | None = None) -> list[Path]:
    """Frame path prefixes (``ROOT/data/0048/000001``) of ``frames`` (see the module docstring).

    ``None``: ``ROOT/image_sets/keyframe.txt``.  A list file may hold blank lines and
    ``#`` comments.  Raises :class:`YCBVFormatError` naming the file or pattern when nothing
    is found.
    """
    root = Path(root)
    if frames is None:
        frames = DEFAULT_FRAMES
    if isinstance(frames, (str, Path)):
        spec = str(frames)
        if any(c in spec for c in "*?["):
            hits = sorted(set(globlib.glob(str(Path(globlib.escape(str(root))) / spec),
                                           recursive=True)))
            prefixes = [_prefix_of(Path(h)) for h in hits]
            prefixes = sorted({p for p in prefixes if p is not None})
            if not prefixes:
                raise YCBVFormatError(f"no YCB-Video frames (*-meta.mat / *-color.png) match "
                                      f"{root / spec}")
            return prefixes
        names = _read_list(_list_file(root, spec))
    else:
        names = [str(n) for n in frames]
    if not names:
        raise YCBVFormatError(f"no frames given for {root}")
    return [_name_prefix(root, n) for n in names]


def _list_file(root: Path, spec: str) -> Path:
    for cand in (Path(spec), root / spec, root / "image_sets" / spec,
                 root / "image_sets" / f"{spec}.txt"):
        if cand.is_file():
            return cand
    raise YCBVFormatError(f"no frame list {spec!r}: neither {Path(spec)} nor "
                          f"{root / 'image_sets' / (spec + '.txt')} exists")


def _read_list(path: Path) -> list[str]:
    try:
        lines = path.read_text().splitlines()
    except (OSError, UnicodeDecodeError) as e:
        raise YCBVFormatError(f"cannot read frame list {path}: {e}") from None
    names = [ln.split("#", 1)[0].strip() for ln in lines]
    names = [n for n in names if n]
    if not names:
        raise YCBVFormatError(f"frame list {path} is empty")
    return names


def _name_prefix(root: Path, name: str) -> Path:
    """``0048/000001`` -> ROOT/data/0048/000001 (or ROOT/<name> when that frame exists)."""
    name = name.strip().strip("/")
    direct = root / name
    if Path(str(direct) + SUFFIXES["meta"]).is_file():
        return direct
    return root / "data" / name


def _prefix_of(path: Path) -> Path | None:
    for suffix in SUFFIXES.values():
        if path.name.endswith(suffix):
            return path.with_name(path.name[: -len(suffix)])
    return None


def frame_key(prefix: Path) -> tuple[int, int]:
    """``.../0048/000001`` -> (48, 1); a non-numeric folder or name counts as 0."""
    prefix = Path(prefix)
    scene, im = prefix.parent.name, prefix.name
    return (int(scene) if scene.isdigit() else 0, int(im) if im.isdigit() else 0)


def frame_file(prefix: Path, kind: str) -> Path:
    return Path(str(prefix) + SUFFIXES[kind])


# --------------------------------------------------------------------------- files
def load_meta(path: Path) -> dict:
    """``-meta.mat`` -> {"obj_ids" (n,) int64, "T_cam_model" (n, 4, 4) metres, "K" (3, 3),
    "factor_depth" float}."""
    import scipy.io

    path = Path(path)
    try:
        mat = scipy.io.loadmat(str(path), variable_names=META_KEYS)
    except FileNotFoundError:
        raise YCBVFormatError(f"missing YCB-Video file: {path}") from None
    except Exception as e:  # noqa: BLE001 - scipy raises several kinds on a bad file
        raise YCBVFormatError(f"cannot read {path}: {e}") from None
    missing = [k for k in META_KEYS if k not in mat]
    if missing:
        raise YCBVFormatError(f"{path} lacks {missing}")
    ids = np.asarray(mat["cls_indexes"]).reshape(-1).astype(np.int64)
    poses = np.asarray(mat["poses"], np.float64)
    if poses.ndim == 2:                        # scipy squeezes a single object's (3, 4, 1)
        poses = poses[:, :, None]
    K = np.asarray(mat["intrinsic_matrix"], np.float64)
    if poses.shape != (3, 4, len(ids)) or K.shape != (3, 3):
        raise YCBVFormatError(f"{path}: poses {poses.shape} and intrinsic_matrix {K.shape} "
                              f"do not fit {len(ids)} cls_indexes")
    if len(set(ids.tolist())) != len(ids):
        raise YCBVFormatError(f"{path}: an object appears twice in cls_indexes {ids.tolist()} "
                              f"(label masks cannot separate the two)")
    T = np.tile(np.eye(4), (len(ids), 1, 1))
    T[:, :3, :] = poses.transpose(2, 0, 1)
    return {"obj_ids": ids, "T_cam_model": T, "K": K,
            "factor_depth": float(np.asarray(mat["factor_depth"]).reshape(-1)[0])}


def load_depth(path: Path, factor_depth: float) -> np.ndarray:
    """(H, W) float32 metres, 0 where missing."""
    im = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if im is None:
        raise YCBVFormatError(f"cannot read depth image {path}")
    return im.astype(np.float32) / np.float32(factor_depth)


def load_label(path: Path) -> np.ndarray:
    """(H, W) uint8 object ids."""
    im = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if im is None:
        raise YCBVFormatError(f"cannot read label image {path}")
    if im.ndim == 3:
        im = im[..., 0]
    return im


# --------------------------------------------------------------------------- frame source
class YCBVFrameSource:
    """The annotated objects of some YCB-Video frames (a :class:`rede.data.FrameSource`).

    ``frames``: see :func:`resolve_frames`.  ``obj_ids``: keep these objects only.
    ``min_pixels``: drop objects with fewer visible (label) pixels; 0 keeps every listed
    object without reading the label images while indexing (an object hidden in the frame
    then gives an unusable sample - a failure in ``rede eval``).  The index is flat numpy
    arrays (cheap to fork); images are read in :meth:`load`.
    """

    def __init__(self, root: Path, frames=None, min_pixels: int = 0, obj_ids=None):
        self.root = Path(root)
        wanted = None if obj_ids is None else {int(i) for i in obj_ids}
        self.prefixes = resolve_frames(self.root, frames)
        refs, poses, Ks, factors = [], [], [], []
        for f, prefix in enumerate(self.prefixes):
            meta = load_meta(frame_file(prefix, "meta"))
            scene_id, im_id = frame_key(prefix)
            counts = None
            if min_pixels > 0:
                label = load_label(frame_file(prefix, "label"))
                counts = np.bincount(label.reshape(-1), minlength=256)
            for gt_id, (obj_id, T) in enumerate(zip(meta["obj_ids"], meta["T_cam_model"])):
                if wanted is not None and int(obj_id) not in wanted:
                    continue
                if counts is not None and counts[int(obj_id)] < min_pixels:
                    continue
                refs.append((scene_id, im_id, gt_id, int(obj_id), f))
                poses.append(T)
                Ks.append(meta["K"])
                factors.append(meta["factor_depth"])
        if not refs:
            raise DataError("no annotated object" + ("" if wanted is None else
                                                      f" among objects {sorted(wanted)}")
                            + (f" with {min_pixels}+ visible pixels" if min_pixels else "")
                            + f" in the {len(self.prefixes)} YCB-Video frames of {self.root}")
        self.refs = np.asarray(refs, np.int64).reshape(-1, 5)  # scene, im, gt, obj, frame index
        self.T_cam_model = np.asarray(poses, np.float64)
        self.K = np.asarray(Ks, np.float64)
        self.factor_depth = np.asarray(factors, np.float64)

    def __len__(self) -> int:
        return len(self.refs)

    def obj_id(self, i: int) -> int:
        return int(self.refs[i, 3])

    def load(self, i: int) -> AnnotatedFrame:
        scene_id, im_id, gt_id, obj_id, f = (int(v) for v in self.refs[i])
        prefix = self.prefixes[f]
        return AnnotatedFrame(
            rgb=bop.load_rgb(frame_file(prefix, "color")),
            depth=load_depth(frame_file(prefix, "depth"), self.factor_depth[i]),
            mask=load_label(frame_file(prefix, "label")) == obj_id,
            K=self.K[i], T_cam_model=self.T_cam_model[i], obj_id=obj_id,
            frame=(scene_id, im_id, gt_id))


# --------------------------------------------------------------------------- models
def object_info(obj_id: int, vertices: np.ndarray, faces: np.ndarray | None, symmetric: bool,
                n_model_points: int = 500, n_fps: int = 8, seed: int = 0) -> ObjectInfo:
    """An :class:`ObjectInfo` from a mesh (vertices (V, 3) metres, faces (F, 3)) or a point
    cloud (faces None), as :func:`rede.keypoints.compute_object_info` makes it from a PLY:
    area-uniform samples (a cloud: its points, shuffled), FPS keypoints + the box centre."""
    from rede.core.bop import mesh_diameter

    v = np.asarray(vertices, np.float64)
    rng = np.random.default_rng(seed)
    if faces is None or len(faces) == 0:
        from rede.data import sample_indices

        dense = v[sample_indices(len(v), max(len(v), n_model_points), rng)]
    else:
        dense = sample_model_points(v, max(N_DENSE, n_model_points), seed, faces=faces)
    return ObjectInfo(obj_id=int(obj_id), model_points=dense[:n_model_points].astype(np.float32),
                      keypoints=model_keypoints(dense, n_fps, seed).astype(np.float32),
                      diameter=mesh_diameter(v), symmetric=bool(symmetric),
                      sym_discrete=np.zeros((0, 4, 4), np.float32), sym_continuous=(),
                      surface_points=dense.astype(np.float32))


@lru_cache(maxsize=64)
def _mesh_in_ycbv(path: str, mtime_ns: int, T: tuple) -> tuple[np.ndarray, np.ndarray]:
    import trimesh

    try:
        with np.errstate(invalid="ignore"):
            mesh = trimesh.load(path, force="mesh", skip_materials=True)
    except Exception as e:  # noqa: BLE001 - trimesh raises many kinds
        raise YCBVFormatError(f"cannot read mesh {path}: {e}") from None
    M = np.asarray(T, np.float64).reshape(4, 4)
    v = np.asarray(mesh.vertices, np.float64) @ M[:3, :3].T + M[:3, 3]
    return v, np.asarray(mesh.faces)


def _read_xyz(path: Path) -> np.ndarray:
    try:
        pts = np.loadtxt(path, dtype=np.float64, ndmin=2)
    except (OSError, ValueError) as e:
        raise YCBVFormatError(f"cannot read model points {path}: {e}") from None
    if pts.shape[1] < 3 or len(pts) == 0:
        raise YCBVFormatError(f"{path}: expected rows of x y z, got shape {pts.shape}")
    return pts[:, :3]


def _ycbv_names(classes: Path | None) -> dict[str, tuple[int, bool]]:
    """name -> (YCB-Video id, symmetric_for_adds): classes.txt order when given, else (and for
    the symmetry) the table in rede.core.ycb."""
    from rede.core.ycb import ycbv_table

    table = ycbv_table()
    sym = {k: bool(v.get("symmetric_for_adds", False)) for k, v in table.items()}
    if classes is not None and Path(classes).is_file():
        names = _read_list(Path(classes))
        return {n: (i, sym.get(n, False)) for i, n in enumerate(names, start=1)}
    return {k: (int(v["ycbv_obj_id"]), sym[k]) for k, v in table.items()}


def load_ycbv_models(models: Path, obj_ids=None, n_model_points: int = 500, n_fps: int = 8,
                     seed: int = 0, classes: Path | None = None,
                     strict: bool = True) -> ObjectTable:
    """The :class:`ObjectTable` of YCB-Video models in the YCB-Video frame (see the module
    docstring for the three kinds of ``models`` folder): all of them, or those of
    ``obj_ids``; ``classes``: YCB-Video's ``image_sets/classes.txt`` (names in id order) for
    a points.xyz folder.

    Raises :class:`YCBVFormatError` naming the folder when an object of ``obj_ids`` has no
    model there (``strict``; else it is left out) or when there is no model at all.
    """
    from rede.core.ycb import is_ycb_layout

    models = Path(models)
    if not models.is_dir():
        raise YCBVFormatError(f"models folder not found: {models}")
    wanted = None if obj_ids is None else sorted({int(i) for i in obj_ids})
    for bop_root in (models, models.parent):
        info = bop_root / "models" / "models_info.json"
        if info.is_file():
            if wanted is not None and not strict:
                known = set(bop.load_models_info(bop_root))
                wanted = [i for i in wanted if i in known] or None
            return load_object_table(bop_root, wanted, n_model_points, n_fps, seed)
    found: dict[int, tuple] = {}          # obj_id -> (vertices, faces, symmetric)
    if is_ycb_layout(models) and (models / "objects.json").is_file():
        meta_path = models / "objects.json"
        try:
            meta = json.loads(meta_path.read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise YCBVFormatError(f"cannot read {meta_path}: {e}") from None
        for name, entry in meta.items():
            obj_id = entry.get("ycbv_obj_id")
            if obj_id is None or (wanted is not None and int(obj_id) not in wanted):
                continue
            T = entry.get("T_g16k_to_ycbv")
            if T is None:
                raise YCBVFormatError(f"{meta_path}: {name} has no T_g16k_to_ycbv (needed to "
                                      f"bring its google_16k mesh into the YCB-Video frame)")
            mesh = models / name / "google_16k" / "textured.obj"
            if not mesh.is_file():
                raise YCBVFormatError(f"YCB object mesh missing: {mesh}")
            v, f = _mesh_in_ycbv(str(mesh), mesh.stat().st_mtime_ns, tuple(float(x) for x in T))
            found[int(obj_id)] = (v, f, bool(entry.get("symmetric_for_adds", False)))
    else:
        names = _ycbv_names(classes)
        for sub in sorted(p for p in models.iterdir() if (p / "points.xyz").is_file()):
            if sub.name not in names:
                continue
            obj_id, sym = names[sub.name]
            if wanted is None or obj_id in wanted:
                found[obj_id] = (_read_xyz(sub / "points.xyz"), None, sym)
    if not found:
        raise YCBVFormatError("no YCB-Video models" + ("" if wanted is None else
                                                        f" of objects {wanted}")
                              + f" (<name>/points.xyz, objects.json with google_16k meshes, "
                                f"or models/models_info.json) in {models}")
    missing = [] if wanted is None else sorted(set(wanted) - set(found))
    if missing and strict:
        raise YCBVFormatError(f"objects {missing} have no model in {models}")
    return ObjectTable({i: object_info(i, v, f, s, n_model_points, n_fps, seed)
                        for i, (v, f, s) in found.items()})


def frame_offsets(a: ObjectTable, b: ObjectTable, obj_ids=None) -> dict[int, float]:
    """Per object of both tables (or of ``obj_ids``): the distance (metres) between the
    bounding-box centres of its two models (the last keypoint) - about 0 for models in the
    same frame, centimetres between the google_16k and the YCB-Video frame."""
    ids = sorted(set(a) & set(b)) if obj_ids is None else [int(i) for i in obj_ids]
    return {i: float(np.linalg.norm(np.asarray(a[i].keypoints[-1], np.float64)
                                    - np.asarray(b[i].keypoints[-1], np.float64)))
            for i in ids}
