"""The ``models/`` folder of a BOP data set: one PLY per object in mm, and models_info.json.

Models are written in one of two frames:
- ``"mesh"``: the object's own mesh frame (for YCB: the google_16k frame);
- ``"ycbv"``: the YCB-Video model frame, via each object's ``T_g16k_to_ycbv`` from objects.json,
  so that a model trained on our data can be tested on real YCB-Video frames.
:func:`model_transform` gives the mesh -> written-model transform; the scene writer applies
its inverse to the poses, so that ``cam_R_m2c / cam_t_m2c`` always refer to the written PLY.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from rede.core import bop
from rede.core.atomic import atomic_path
from rede.core.errors import UserError
from rede.core.png import write_png
from sim.scene.objects import ObjectSpec

MODEL_FRAMES = ("mesh", "ycbv")


def model_transform(spec: ObjectSpec, frame: str) -> np.ndarray:
    """(4, 4) T_model_mesh: from the object's mesh frame (metres) to the written model frame."""
    if frame == "mesh":
        return np.eye(4)
    if frame == "ycbv":
        T = spec.transform_to_ycbv()
        if T is None:
            raise UserError(f"model frame 'ycbv' needs T_g16k_to_ycbv in objects.json, "
                            f"which object {spec.name!r} lacks")
        return T
    raise UserError(f"unknown model frame {frame!r}; choose one of {MODEL_FRAMES}")


def write_models(root: Path, objects: list[ObjectSpec], frame: str = "mesh") -> dict[int, dict]:
    """Write ROOT/models/obj_%06d.ply (+ texture) and models_info.json; returns models_info."""
    from sim.scene.objects import load_mesh
    from sim.scene.symmetry import bop_symmetries

    out = Path(root) / "models"
    out.mkdir(parents=True, exist_ok=True)
    info: dict[int, dict] = {}
    for spec in objects:
        mesh = load_mesh(spec)
        T = model_transform(spec, frame)
        v_mm = (np.asarray(mesh.vertices) @ T[:3, :3].T + T[:3, 3]) * 1000.0
        normals = np.asarray(mesh.vertex_normals) @ T[:3, :3].T
        uv, tex_name, colors = None, None, None
        visual = mesh.visual
        if getattr(visual, "kind", None) == "texture" and getattr(visual, "uv", None) is not None:
            image = getattr(visual.material, "image", None)
            if image is None and hasattr(visual.material, "baseColorTexture"):
                image = visual.material.baseColorTexture
            if image is not None:
                tex_name = f"obj_{spec.obj_id:06d}.png"
                with atomic_path(out / tex_name) as tmp:   # write_png: ~20x faster than Pillow's
                    write_png(tmp, np.asarray(image.convert("RGB")))
                uv = np.asarray(visual.uv, float)
            try:
                colors = np.asarray(visual.to_color().vertex_colors)[:, :3]
            except Exception:
                colors = None
        elif getattr(visual, "kind", None) == "vertex":
            colors = np.asarray(visual.vertex_colors)[:, :3]
        bop.save_ply(bop.model_path(root, spec.obj_id), v_mm, np.asarray(mesh.faces), normals,
                     colors, uv, tex_name)
        entry = bop.model_info(v_mm)
        entry.update(bop_symmetries(v_mm, spec.symmetric))
        info[spec.obj_id] = entry
    bop.save_json(out / "models_info.json", info)
    return info
