"""The BOP data set format (https://github.com/thodan/bop_toolkit/blob/master/docs/bop_datasets_format.md):
writing and reading, in one place.

Layout::

    ROOT/camera.json                         {cx, cy, fx, fy, width, height, depth_scale}
    ROOT/models/obj_%06d.ply                 model in mm (+ texture obj_%06d.png when textured)
    ROOT/models/models_info.json             {obj_id: {diameter, min_x.., size_x.., symmetries_*}}
    ROOT/SPLIT/%06d/scene_camera.json        {im_id: {cam_K, depth_scale, cam_R_w2c, cam_t_w2c}}
    ROOT/SPLIT/%06d/scene_gt.json            {im_id: [{obj_id, cam_R_m2c, cam_t_m2c}]}
    ROOT/SPLIT/%06d/scene_gt_info.json       {im_id: [{bbox_obj, bbox_visib, px_count_*, visib_fract}]}
    ROOT/SPLIT/%06d/scene_gt_coco.json       COCO instances of the visible masks (rede.core.coco)
    ROOT/SPLIT/%06d/{rgb,depth,mask,mask_visib}/  %06d.{png,jpg}, %06d.png, %06d_%06d.png

Units follow BOP: translations and models in millimetres, depth PNG value * depth_scale = mm.
Bounding boxes are ``[x, y, w, h]`` in pixels, ``[-1, -1, -1, -1]`` for an empty mask.
The in-memory API uses metres and (4, 4) transforms; conversion happens only here.
"""
from __future__ import annotations

import json
import os
import shutil
import uuid
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rede.core.atomic import atomic_write_bytes
from rede.core.errors import UserError
from rede.core.jsonio import write_json
from rede.core.png import write_png


def _cv2():
    """OpenCV, imported on first image read or write: the BOP JSON and model files need
    none, and the core layer imports only the standard library, numpy and yaml."""
    import cv2
    return cv2


DEPTH_SCALE = 0.1  # BOP depth_scale: PNG value * 0.1 = mm (0.1 mm steps, up to 6.5 m)

class BOPFormatError(UserError):
    """A BOP file is missing or malformed; the message names it."""


# --------------------------------------------------------------------------- small helpers
def save_json(path: Path, obj) -> None:
    """BOP-style JSON (sorted int keys, compact lists), written atomically."""
    write_json(path, obj, indent=1, sort_key=_key)


def load_json(path: Path, int_keys: bool = True):
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise BOPFormatError(f"missing BOP file: {path}") from None
    except json.JSONDecodeError as e:
        raise BOPFormatError(f"malformed JSON in {path}: {e}") from None
    if int_keys and isinstance(data, dict):
        try:
            data = {int(k): v for k, v in data.items()}
        except ValueError:
            pass
    return data


def _key(k):
    return (0, int(k), "") if str(k).lstrip("-").isdigit() else (1, 0, str(k))


def mask_bbox(mask: np.ndarray) -> list[int]:
    """(H, W) bool -> BOP bbox [x, y, w, h], or [-1, -1, -1, -1] when empty."""
    rows, cols = np.flatnonzero(np.any(mask, axis=1)), np.flatnonzero(np.any(mask, axis=0))
    if rows.size == 0:
        return [-1, -1, -1, -1]
    return [int(cols[0]), int(rows[0]), int(cols[-1] - cols[0] + 1), int(rows[-1] - rows[0] + 1)]


def _box_slices(bbox: list[int]) -> tuple[slice, slice]:
    """Row and column slices of a BOP bbox [x, y, w, h] (empty for [-1, -1, -1, -1])."""
    x, y, w, h = bbox
    return (slice(0, 0), slice(0, 0)) if w < 0 else (slice(y, y + h), slice(x, x + w))


def pose_to_bop(T_cam_model: np.ndarray) -> dict:
    """(4, 4) metres -> {cam_R_m2c: 9 floats, cam_t_m2c: 3 floats in mm}."""
    T = np.asarray(T_cam_model, float)
    return {"cam_R_m2c": T[:3, :3].reshape(-1).tolist(), "cam_t_m2c": (T[:3, 3] * 1000.0).tolist()}


def pose_from_bop(R: list, t: list) -> np.ndarray:
    """BOP rotation (9) and translation in mm (3) -> (4, 4) float64 in metres."""
    T = np.eye(4)
    T[:3, :3] = np.asarray(R, float).reshape(3, 3)
    T[:3, 3] = np.asarray(t, float).reshape(3) / 1000.0
    return T


# --------------------------------------------------------------------------- PLY models
_PLY_TYPES = {"float": "f4", "float32": "f4", "double": "f8", "float64": "f8", "uchar": "u1",
              "uint8": "u1", "char": "i1", "int8": "i1", "ushort": "u2", "uint16": "u2",
              "short": "i2", "int16": "i2", "uint": "u4", "uint32": "u4", "int": "i4", "int32": "i4"}


def save_ply(path: Path, vertices_mm: np.ndarray, faces: np.ndarray, normals: np.ndarray | None = None,
             colors: np.ndarray | None = None, uv: np.ndarray | None = None,
             texture_file: str | None = None) -> None:
    """Binary little-endian PLY as BOP's models use it.

    vertices_mm (V, 3), faces (F, 3) int, normals (V, 3), colors (V, 3) uint8, uv (V, 2) in [0, 1]
    (stored as texture_u / texture_v with a ``comment TextureFile`` line, like BOP's ycbv models).
    """
    V = len(vertices_mm)
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if normals is not None:
        fields += [("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4")]
    if colors is not None:
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    if uv is not None:
        fields += [("texture_u", "<f4"), ("texture_v", "<f4")]
    vert = np.empty(V, dtype=fields)
    vert["x"], vert["y"], vert["z"] = np.asarray(vertices_mm, np.float32).T
    if normals is not None:
        vert["nx"], vert["ny"], vert["nz"] = np.asarray(normals, np.float32).T
    if colors is not None:
        vert["red"], vert["green"], vert["blue"] = np.asarray(colors, np.uint8)[:, :3].T
    if uv is not None:
        vert["texture_u"], vert["texture_v"] = np.asarray(uv, np.float32).T
    face = np.empty(len(faces), dtype=[("n", "u1"), ("idx", "<i4", (3,))])
    face["n"] = 3
    face["idx"] = np.asarray(faces, np.int32)
    type_name = {"<f4": "float", "u1": "uchar"}
    header = ["ply", "format binary_little_endian 1.0"]
    if texture_file:
        header.append(f"comment TextureFile {texture_file}")
    header.append(f"element vertex {V}")
    header += [f"property {type_name[t]} {n}" for n, t in fields]
    header += [f"element face {len(faces)}", "property list uchar int vertex_indices", "end_header"]
    data = ("\n".join(header) + "\n").encode() + vert.tobytes() + face.tobytes()
    atomic_write_bytes(Path(path), data)


def ply_texture_file(raw: bytes) -> str | None:
    """The texture file a PLY's header names (``comment TextureFile NAME``), or None."""
    end = raw.find(b"end_header")
    for line in raw[:end if end >= 0 else len(raw)].decode("ascii", "replace").splitlines():
        tok = line.split()
        if len(tok) >= 3 and tok[0] == "comment" and tok[1] == "TextureFile":
            return tok[2]
    return None


def load_ply(path: Path) -> dict:
    """Read a PLY model (ASCII or binary little-endian, triangles) as bop_toolkit's inout.load_ply.

    Returns {"pts": (V, 3) float64, "faces": (F, 3) int, and when present "normals" (V, 3),
    "colors" (V, 3) uint8, "texture_uv" (V, 2), "texture_file" str}.
    """
    path = Path(path)
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise BOPFormatError(f"missing model file: {path}") from None
    end = raw.find(b"end_header")
    if not raw.startswith(b"ply") or end < 0:
        raise BOPFormatError(f"{path} is not a PLY file")
    header = raw[:end].decode("ascii", "replace").splitlines()
    body = raw[raw.index(b"\n", end) + 1:]
    fmt, elements, texture_file = None, [], ply_texture_file(raw)
    for line in header:
        tok = line.split()
        if not tok:
            continue
        if tok[0] == "format":
            fmt = tok[1]
        elif tok[0] == "element":
            elements.append([tok[1], int(tok[2]), []])
        elif tok[0] == "property" and elements:
            elements[-1][2].append(tok[1:])
    out: dict = {}
    try:
        if fmt == "ascii":
            _parse_ply_ascii(body, elements, out)
        elif fmt == "binary_little_endian":
            _parse_ply_binary(body, elements, out)
        else:
            raise BOPFormatError(f"{path}: unsupported PLY format {fmt!r}")
    except (ValueError, IndexError) as e:
        raise BOPFormatError(f"{path}: malformed PLY ({e})") from None
    if texture_file:
        out["texture_file"] = texture_file
    return out


def _store_vertex(vert: dict, out: dict) -> None:
    out["pts"] = np.stack([vert["x"], vert["y"], vert["z"]], 1).astype(np.float64)
    if "nx" in vert:
        out["normals"] = np.stack([vert["nx"], vert["ny"], vert["nz"]], 1).astype(np.float64)
    if "red" in vert:
        out["colors"] = np.stack([vert["red"], vert["green"], vert["blue"]], 1).astype(np.uint8)
    if "texture_u" in vert:
        out["texture_uv"] = np.stack([vert["texture_u"], vert["texture_v"]], 1).astype(np.float64)


def _parse_ply_binary(body: bytes, elements, out: dict) -> None:
    offset = 0
    for name, count, props in elements:
        if name == "vertex":
            dt = np.dtype([(p[-1], "<" + _PLY_TYPES[p[0]]) for p in props])
            arr = np.frombuffer(body, dt, count, offset)
            offset += dt.itemsize * count
            _store_vertex({k: arr[k] for k in dt.names}, out)
        elif name == "face":
            p = props[0]
            if p[0] != "list" or len(props) != 1:
                raise ValueError("only 'list' face properties are supported")
            ct, it = "<" + _PLY_TYPES[p[1]], "<" + _PLY_TYPES[p[2]]
            dt = np.dtype([("n", ct), ("idx", it, (3,))])
            arr = np.frombuffer(body, dt, count, offset)
            if count and not np.all(arr["n"] == 3):
                raise ValueError("only triangle faces are supported")
            offset += dt.itemsize * count
            out["faces"] = arr["idx"].astype(np.int64)
        else:
            raise ValueError(f"unsupported element {name!r}")


def _parse_ply_ascii(body: bytes, elements, out: dict) -> None:
    lines = body.decode("ascii").split("\n")
    pos = 0
    for name, count, props in elements:
        rows = [lines[pos + i].split() for i in range(count)]
        pos += count
        if name == "vertex":
            arr = np.asarray(rows, float).reshape(count, len(props))
            _store_vertex({p[-1]: arr[:, j] for j, p in enumerate(props)}, out)
        elif name == "face":
            out["faces"] = np.asarray([r[1:4] for r in rows], np.int64).reshape(count, 3)


# --------------------------------------------------------------------------- camera and models
def camera_json(K: np.ndarray, width: int, height: int, depth_scale: float = DEPTH_SCALE) -> dict:
    K = np.asarray(K, float)
    return {"cx": K[0, 2], "cy": K[1, 2], "depth_scale": depth_scale, "fx": K[0, 0],
            "fy": K[1, 1], "height": int(height), "width": int(width)}


def load_camera(root: Path) -> dict:
    """ROOT/camera.json -> dict with an added "K" (3, 3)."""
    cam = load_json(Path(root) / "camera.json", int_keys=False)
    cam["K"] = np.array([[cam["fx"], 0, cam["cx"]], [0, cam["fy"], cam["cy"]], [0, 0, 1.0]])
    return cam


def mesh_diameter(vertices: np.ndarray, max_hull_points: int | None = None) -> float:
    """Largest distance between two of the ``(V, 3)`` points, over their convex hull's
    vertices (all points when the hull is degenerate, e.g. flat); ``max_hull_points``: a
    fixed random subset of the hull when it has more (the BOP models_info's bound on cost).
    scipy is imported here, on first use."""
    from scipy.spatial import ConvexHull
    from scipy.spatial.distance import pdist

    v = np.asarray(vertices, dtype=np.float64)
    if len(v) < 2:
        return 0.0
    try:
        hull = v[ConvexHull(v).vertices]
    except Exception:  # noqa: BLE001 - degenerate (flat) point sets: use all points
        hull = v
    if max_hull_points is not None and len(hull) > max_hull_points:
        hull = hull[np.random.default_rng(0).choice(len(hull), max_hull_points, replace=False)]
    return float(pdist(hull).max()) if len(hull) > 1 else 0.0


def model_info(vertices_mm: np.ndarray) -> dict:
    """(V, 3) mm -> BOP models_info entry without symmetries (diameter: max vertex distance,
    over at most 4000 hull vertices)."""
    v = np.asarray(vertices_mm, float)
    d = mesh_diameter(v, max_hull_points=4000)
    lo, hi = v.min(0), v.max(0)
    return {"diameter": float(d), "min_x": float(lo[0]), "min_y": float(lo[1]), "min_z": float(lo[2]),
            "size_x": float(hi[0] - lo[0]), "size_y": float(hi[1] - lo[1]), "size_z": float(hi[2] - lo[2])}


def load_models_info(root: Path) -> dict[int, dict]:
    return load_json(Path(root) / "models" / "models_info.json")


def model_path(root: Path, obj_id: int) -> Path:
    return Path(root) / "models" / f"obj_{obj_id:06d}.ply"


# --------------------------------------------------------------------------- scenes
def scene_dir(root: Path, split: str, scene_id: int) -> Path:
    return Path(root) / split / f"{scene_id:06d}"


def list_scenes(root: Path, split: str) -> list[int]:
    """Ids of the complete scenes of a split (temporary, half-written folders are ignored)."""
    d = Path(root) / split
    if not d.is_dir():
        raise BOPFormatError(f"no split folder {d}")
    return sorted(int(p.name) for p in d.iterdir()
                  if p.is_dir() and p.name.isdigit() and (p / "scene_gt.json").is_file())


@dataclass
class FrameAnnotation:
    """One annotated object instance in one frame (metres)."""
    obj_id: int
    T_cam_model: np.ndarray           # (4, 4)
    bbox_obj: list[int]
    bbox_visib: list[int]
    px_count_all: int
    px_count_valid: int
    px_count_visib: int
    visib_fract: float


def load_scene(root: Path, split: str, scene_id: int) -> dict:
    """All annotations of one scene.

    Returns {"dir": Path, "camera": {im_id: {"K" (3,3), "depth_scale", "T_cam_world" (4,4) or None}},
    "gt": {im_id: [FrameAnnotation]}} (gt_info fields are -1 / 0 when scene_gt_info.json is absent).
    """
    sdir = scene_dir(root, split, scene_id)
    cams = load_json(sdir / "scene_camera.json")
    gts = load_json(sdir / "scene_gt.json")
    info_path = sdir / "scene_gt_info.json"
    infos = load_json(info_path) if info_path.is_file() else {}
    camera = {}
    for im_id, c in cams.items():
        T_cw = None
        if "cam_R_w2c" in c:
            T_cw = pose_from_bop(c["cam_R_w2c"], c["cam_t_w2c"])
        camera[im_id] = {"K": np.asarray(c["cam_K"], float).reshape(3, 3),
                         "depth_scale": float(c.get("depth_scale", 1.0)), "T_cam_world": T_cw}
    gt = {}
    for im_id, objs in gts.items():
        info = infos.get(im_id, [{}] * len(objs))
        gt[im_id] = [FrameAnnotation(
            obj_id=int(o["obj_id"]), T_cam_model=pose_from_bop(o["cam_R_m2c"], o["cam_t_m2c"]),
            bbox_obj=list(i.get("bbox_obj", [-1] * 4)), bbox_visib=list(i.get("bbox_visib", [-1] * 4)),
            px_count_all=int(i.get("px_count_all", 0)), px_count_valid=int(i.get("px_count_valid", 0)),
            px_count_visib=int(i.get("px_count_visib", 0)), visib_fract=float(i.get("visib_fract", 1.0)))
            for o, i in zip(objs, info)]
    return {"dir": sdir, "camera": camera, "gt": gt}


def image_path(sdir: Path, kind: str, im_id: int, gt_id: int | None = None) -> Path:
    """Path of rgb / depth / mask / mask_visib image ``im_id`` (rgb: .png or .jpg, whichever exists)."""
    sdir = Path(sdir)
    if kind in ("mask", "mask_visib"):
        return sdir / kind / f"{im_id:06d}_{gt_id:06d}.png"
    if kind == "rgb":
        for ext in (".png", ".jpg"):
            p = sdir / "rgb" / f"{im_id:06d}{ext}"
            if p.is_file():
                return p
        return sdir / "rgb" / f"{im_id:06d}.png"
    return sdir / kind / f"{im_id:06d}.png"


def load_rgb(path: Path) -> np.ndarray:
    """(H, W, 3) uint8 RGB."""
    cv2 = _cv2()
    im = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if im is None:
        raise BOPFormatError(f"cannot read image {path}")
    return cv2.cvtColor(im, cv2.COLOR_BGR2RGB)


def depth_to_png(depth: np.ndarray, depth_scale: float = DEPTH_SCALE) -> np.ndarray:
    """(H, W) depth in metres -> (H, W) uint16 BOP depth PNG values (mm / ``depth_scale``,
    rounded; NaN, inf and negative depths become 0, beyond 65535 clips)."""
    d = np.asarray(depth, np.float32) * np.float32(1000.0 / depth_scale)
    d[~np.isfinite(d)] = 0.0
    return np.clip(np.rint(d, out=d), 0, 65535, out=d).astype(np.uint16)


def load_depth(path: Path, depth_scale: float) -> np.ndarray:
    """(H, W) float32 depth in metres, 0 where missing."""
    cv2 = _cv2()
    im = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if im is None:
        raise BOPFormatError(f"cannot read depth image {path}")
    return im.astype(np.float32) * np.float32(depth_scale / 1000.0)


def load_mask(path: Path) -> np.ndarray:
    """(H, W) bool."""
    cv2 = _cv2()
    im = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if im is None:
        raise BOPFormatError(f"cannot read mask {path}")
    return im > 0


class SceneWriter:
    """Writes one BOP scene into a temporary folder; :meth:`commit` renames it into place.

    Use as a context manager: on an exception (or a kill) the temporary folder is left under a
    ``.tmp-`` name that readers ignore and ``--resume`` removes; nothing half-written ever has
    the final name.
    """

    def __init__(self, root: Path, split: str, scene_id: int, rgb_format: str = "jpg",
                 depth_scale: float = DEPTH_SCALE, jpg_quality: int = 95, coco: bool = True,
                 coco_min_visib_fract: float = 0.1, category_ids=None):
        if rgb_format not in ("jpg", "png"):
            raise UserError(f"rgb_format must be 'jpg' or 'png', got {rgb_format!r}")
        self.final = scene_dir(root, split, scene_id)
        self.tmp = self.final.parent / f".tmp-{self.final.name}-{uuid.uuid4().hex[:8]}"
        for sub in ("rgb", "depth", "mask", "mask_visib"):
            (self.tmp / sub).mkdir(parents=True, exist_ok=True)
        self.rgb_format, self.depth_scale, self.jpg_quality = rgb_format, depth_scale, jpg_quality
        self.scene_camera: dict = {}
        self.scene_gt: dict = {}
        self.scene_gt_info: dict = {}
        # scene_gt_coco.json (rede.core.coco): images, annotations, categories
        self.coco, self.coco_min_visib_fract = bool(coco), float(coco_min_visib_fract)
        self.category_ids = None if category_ids is None else [int(i) for i in category_ids]
        self.coco_images: list = []
        self.coco_annotations: list = []

    def add_frame(self, im_id: int, rgb: np.ndarray, depth: np.ndarray, K: np.ndarray,
                  T_cam_world: np.ndarray | None, obj_ids: list[int], T_cam_models: np.ndarray,
                  amodal: np.ndarray, visib: np.ndarray) -> None:
        """Write one frame.

        rgb (H, W, 3) uint8; depth (H, W) float32 metres (0 = missing, as the sensor gives it);
        T_cam_world (4, 4) or None; obj_ids (n,); T_cam_models (n, 4, 4) metres;
        amodal, visib (n, H, W) bool — the full and the visible mask of each object.
        """
        n = len(obj_ids)
        if not (len(T_cam_models) == len(amodal) == len(visib) == n):
            raise ValueError("obj_ids, T_cam_models, amodal and visib must have the same length")
        stem = f"{im_id:06d}"
        if self.rgb_format == "jpg":
            cv2 = _cv2()
            cv2.imwrite(str(self.tmp / "rgb" / f"{stem}.jpg"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR),
                        [cv2.IMWRITE_JPEG_QUALITY, self.jpg_quality])
        else:
            write_png(self.tmp / "rgb" / f"{stem}.png", np.asarray(rgb, np.uint8))
        d_png = depth_to_png(depth, self.depth_scale)
        write_png(self.tmp / "depth" / f"{stem}.png", d_png, "sub")
        valid = d_png > 0
        cam = {"cam_K": np.asarray(K, float).reshape(-1).tolist(), "depth_scale": self.depth_scale}
        if T_cam_world is not None:
            T = np.asarray(T_cam_world, float)
            cam["cam_R_w2c"] = T[:3, :3].reshape(-1).tolist()
            cam["cam_t_w2c"] = (T[:3, 3] * 1000.0).tolist()
        self.scene_camera[im_id] = cam
        gts, infos = [], []
        for gt_id in range(n):
            m_all, m_vis = np.asarray(amodal[gt_id], bool), np.asarray(visib[gt_id], bool)
            write_png(self.tmp / "mask" / f"{stem}_{gt_id:06d}.png", m_all.view(np.uint8) * 255, "none")
            write_png(self.tmp / "mask_visib" / f"{stem}_{gt_id:06d}.png", m_vis.view(np.uint8) * 255,
                      "none")
            box_all, box_vis = mask_bbox(m_all), mask_bbox(m_vis)
            crop_all, crop_vis = _box_slices(box_all), _box_slices(box_vis)  # counts inside the boxes
            px_all, px_vis = int(np.count_nonzero(m_all[crop_all])), int(np.count_nonzero(m_vis[crop_vis]))
            gts.append({**pose_to_bop(T_cam_models[gt_id]), "obj_id": int(obj_ids[gt_id])})
            infos.append({"bbox_obj": box_all, "bbox_visib": box_vis,
                          "px_count_all": px_all,
                          "px_count_valid": int(np.count_nonzero(m_all[crop_all] & valid[crop_all])),
                          "px_count_visib": px_vis,
                          "visib_fract": float(px_vis / px_all) if px_all > 0 else 0.0})
        self.scene_gt[im_id] = gts
        self.scene_gt_info[im_id] = infos
        if self.coco:
            from rede.core import coco
            H, W = np.asarray(rgb).shape[:2]
            self.coco_images.append(coco.image_entry(im_id, f"rgb/{stem}.{self.rgb_format}", W, H))
            for gt_id in range(n):
                self.coco_annotations.append(coco.annotation_entry(
                    len(self.coco_annotations) + 1, im_id, int(obj_ids[gt_id]), visib[gt_id],
                    infos[gt_id]["visib_fract"], self.coco_min_visib_fract))

    def commit(self) -> Path:
        """Write the scene JSONs and rename the folder to its final name (replacing a stale one)."""
        save_json(self.tmp / "scene_camera.json", self.scene_camera)
        save_json(self.tmp / "scene_gt_info.json", self.scene_gt_info)
        if self.coco:
            from rede.core import coco
            ids = self.category_ids if self.category_ids is not None else [
                a["category_id"] for a in self.coco_annotations]
            atomic_write_bytes(self.tmp / "scene_gt_coco.json", json.dumps(
                coco.scene_coco(self.coco_images, self.coco_annotations, ids),
                separators=(",", ":")).encode())
        save_json(self.tmp / "scene_gt.json", self.scene_gt)  # last: its presence marks completeness
        if self.final.exists():
            shutil.rmtree(self.final)
        os.replace(self.tmp, self.final)
        return self.final

    def abort(self) -> None:
        shutil.rmtree(self.tmp, ignore_errors=True)

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        if exc_type is None:
            self.commit()
        else:
            self.abort()
        return False


def remove_partial_scenes(root: Path, split: str) -> list[Path]:
    """Delete the temporary folders that an interrupted run left in a split; returns them."""
    d = Path(root) / split
    removed = []
    if d.is_dir():
        for p in d.iterdir():
            if p.name.startswith(".tmp-") or (p.is_dir() and p.name.isdigit()
                                              and not (p / "scene_gt.json").is_file()):
                shutil.rmtree(p, ignore_errors=True)
                removed.append(p)
    return removed
