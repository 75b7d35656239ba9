"""A tiny, exactly rendered BOP data set for the data-pipeline tests.

Two objects: a box (obj 1, no symmetry) and a cylinder (obj 2, continuous symmetry about z,
with its base at z = 0 so that its bounding-box centre is not the model origin).  Frames are
ray cast (Moller-Trumbore, numpy) through the pixel centres, so depth, masks and poses agree
to the 0.1 mm depth quantisation.  Colours follow a checker pattern in the model frame.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import trimesh
from scipy.spatial.transform import Rotation

from rede.core import bop

H, W = 120, 160
K = np.array([[240.0, 0.0, 80.0], [0.0, 240.0, 60.0], [0.0, 0.0, 1.0]])
BACKGROUND_Z = 0.8
BOX_ID, CYL_ID = 1, 2


def object_meshes() -> dict[int, trimesh.Trimesh]:
    """obj_id -> mesh in metres, model frame."""
    box = trimesh.creation.box(extents=(0.06, 0.04, 0.09))
    cyl = trimesh.creation.cylinder(radius=0.025, height=0.08, sections=24)
    cyl.apply_translation((0.0, 0.0, 0.04))
    return {BOX_ID: box, CYL_ID: cyl}


def pixel_rays(K: np.ndarray, h: int, w: int) -> np.ndarray:
    """(h*w, 3) ray directions with z = 1 through the pixel centres (integer coordinates)."""
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    uv1 = np.stack([u.ravel(), v.ravel(), np.ones(h * w)], 1)
    return uv1 @ np.linalg.inv(K).T


def raycast(vertices: np.ndarray, faces: np.ndarray, rays: np.ndarray, chunk: int = 2048) -> np.ndarray:
    """Nearest hit parameter (= depth, rays have z = 1) of rays from the origin -> (P,), inf on a miss."""
    tri = vertices[faces]                       # (F, 3, 3)
    v0, e1, e2 = tri[:, 0], tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    out = np.full(len(rays), np.inf)
    for s in range(0, len(rays), chunk):
        d = rays[s:s + chunk, None, :]          # (P, 1, 3)
        p = np.cross(d, e2[None])               # (P, F, 3)
        det = (e1[None] * p).sum(-1)
        ok = np.abs(det) > 1e-12
        inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
        tv = -v0[None]                          # origin - v0
        a = (tv * p).sum(-1) * inv
        q = np.cross(tv, e1[None])
        b = (d * q).sum(-1) * inv
        t = (e2[None] * q).sum(-1) * inv
        hit = ok & (a >= 0) & (b >= 0) & (a + b <= 1) & (t > 1e-6)
        out[s:s + chunk] = np.where(hit, t, np.inf).min(1)
    return out


def render_frame(meshes: dict, obj_ids: list[int], poses: np.ndarray, rng: np.random.Generator):
    """Ray cast one frame -> rgb (H, W, 3) uint8, depth (H, W) float32, amodal, visib (n, H, W)."""
    rays = pixel_rays(K, H, W)
    z_each = []
    for obj_id, T in zip(obj_ids, poses):
        m = meshes[obj_id]
        v_cam = m.vertices @ T[:3, :3].T + T[:3, 3]
        uv = v_cam[:, :2] / v_cam[:, 2:]        # z = 1 plane; cast only the rays near the object
        lo, hi = uv.min(0) - 1e-3, uv.max(0) + 1e-3
        near = np.all((rays[:, :2] >= lo) & (rays[:, :2] <= hi), 1)
        z = np.full(len(rays), np.inf)
        z[near] = raycast(v_cam, m.faces, rays[near])
        z_each.append(z)
    z_each = np.stack(z_each)                   # (n, P)
    amodal = np.isfinite(z_each)
    nearest = np.argmin(z_each, 0)
    z_min = z_each.min(0)
    hit_any = np.isfinite(z_min)
    visib = amodal & (np.arange(len(obj_ids))[:, None] == nearest[None]) & hit_any[None]
    depth = np.where(hit_any, z_min, BACKGROUND_Z)
    rgb = rng.integers(60, 120, (H * W, 3)).astype(np.uint8)
    for i, (obj_id, T) in enumerate(zip(obj_ids, poses)):
        sel = visib[i]
        p_cam = rays[sel] * depth[sel, None]
        p_model = (p_cam - T[:3, 3]) @ T[:3, :3]
        checker = (np.floor(p_model / 0.01).astype(int).sum(1) % 2).astype(bool)
        base = np.array([200, 40, 40]) if obj_id == BOX_ID else np.array([40, 60, 210])
        rgb[sel] = np.where(checker[:, None], base, 255 - base)
    return (rgb.reshape(H, W, 3), depth.reshape(H, W).astype(np.float32),
            amodal.reshape(-1, H, W), visib.reshape(-1, H, W))


def pose(rng: np.random.Generator, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.random(random_state=int(rng.integers(1 << 31))).as_matrix()
    T[:3, 3] = t
    return T


#: (box position, cylinder position) per frame, metres in the camera frame.
FRAME_LAYOUT = [
    ((-0.06, 0.0, 0.45), (0.06, 0.0, 0.50)),    # side by side
    ((0.00, 0.0, 0.50), (0.035, 0.0, 0.40)),    # cylinder partly hides the box
    ((0.00, 0.0, 0.70), (0.00, 0.0, 0.30)),     # box (almost) hidden behind the cylinder
    ((-0.15, 0.1, 0.45), (0.02, -0.02, 0.45)),  # box cut by the image border
]


def write_models(root: Path) -> dict[int, trimesh.Trimesh]:
    meshes = object_meshes()
    (Path(root) / "models").mkdir(parents=True, exist_ok=True)
    info = {}
    for obj_id, m in meshes.items():
        v_mm = m.vertices * 1000.0
        bop.save_ply(bop.model_path(root, obj_id), v_mm, m.faces, m.vertex_normals)
        info[obj_id] = bop.model_info(v_mm)
    info[CYL_ID]["symmetries_continuous"] = [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]
    bop.save_json(Path(root) / "models" / "models_info.json", info)
    bop.save_json(Path(root) / "camera.json", bop.camera_json(K, W, H))
    return meshes


def build_dataset(root: Path, split: str = "test", n_scenes: int = 2, seed: int = 0) -> Path:
    """Write models and ``n_scenes`` scenes of ``len(FRAME_LAYOUT)`` frames under ``root``."""
    root = Path(root)
    meshes = write_models(root)
    rng = np.random.default_rng(seed)
    for scene_id in range(n_scenes):
        with bop.SceneWriter(root, split, scene_id, rgb_format="png") as w:
            for im_id, (t_box, t_cyl) in enumerate(FRAME_LAYOUT):
                poses = np.stack([pose(rng, t_box), pose(rng, t_cyl)])
                rgb, depth, amodal, visib = render_frame(meshes, [BOX_ID, CYL_ID], poses, rng)
                w.add_frame(im_id, rgb, depth, K, None, [BOX_ID, CYL_ID], poses, amodal, visib)
    return root
