"""Parsed textured meshes kept on disk, so that each process does not parse the same OBJ again.

Parsing a 16k-face YCB ``textured.obj`` with trimesh takes ~0.15 s; a data generation worker
or a grasp environment loads up to 21 of them at start-up.  This stores the arrays trimesh
produced (vertices, faces, vertex normals, uv, the texture image and the simple material's
colours) in one uncompressed ``.npz`` per mesh under ``<cache>/meshes/``, keyed by the mesh
file's path, size and modification time and by the trimesh version; reading one back takes a
few milliseconds and gives the same arrays.  Only meshes with a ``SimpleMaterial`` texture (the
YCB layout) or no texture are stored; anything else is simply not cached.  Files are written
atomically and read with ``allow_pickle=False``; an unreadable cache file is ignored.
"""
from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np

from rede.core.atomic import atomic_path

FORMAT = 1
_COLOURS = ("ambient", "diffuse", "specular")


def cache_file(cache_dir: Path, mesh_path: str | Path) -> Path:
    """Where the parsed ``mesh_path`` is stored (the name changes when the file changes)."""
    import trimesh
    p = Path(mesh_path).resolve()
    st = p.stat()
    key = f"{FORMAT}|{trimesh.__version__}|{p}|{st.st_size}|{st.st_mtime_ns}"
    return Path(cache_dir) / "meshes" / f"{p.stem}-{hashlib.sha1(key.encode()).hexdigest()[:16]}.npz"


def save(mesh, file: Path) -> bool:
    """Store ``mesh`` (a ``trimesh.Trimesh``) in ``file``; False (and nothing written) when its
    visuals are of a kind this cache does not keep."""
    import trimesh
    arrays = {"vertices": np.asarray(mesh.vertices), "faces": np.asarray(mesh.faces),
              "vertex_normals": np.asarray(mesh.vertex_normals)}
    vis = mesh.visual
    if isinstance(vis, trimesh.visual.TextureVisuals):
        mat = vis.material
        if (not isinstance(mat, trimesh.visual.material.SimpleMaterial) or vis.uv is None
                or mat.image is None):
            return False
        arrays["uv"] = np.asarray(vis.uv)
        arrays["image"] = np.asarray(mat.image)
        arrays["glossiness"] = np.asarray(float(getattr(mat, "glossiness", 1.0) or 1.0))
        for name in _COLOURS:
            arrays[name] = np.asarray(getattr(mat, name))
    elif not (isinstance(vis, trimesh.visual.ColorVisuals) and not vis.defined):
        return False
    try:
        with atomic_path(file) as tmp:
            np.savez(tmp, **arrays)
    except OSError:
        return False
    return True


def load(file: Path):
    """The ``trimesh.Trimesh`` stored in ``file``, or None if there is none or it is unreadable."""
    import trimesh
    try:
        with np.load(file, allow_pickle=False) as z:
            a = {k: z[k] for k in z.files}
    except (OSError, ValueError, EOFError):
        return None
    visual = None
    if "uv" in a:
        from PIL import Image
        mat = trimesh.visual.material.SimpleMaterial(
            image=Image.fromarray(a["image"]), glossiness=float(a["glossiness"]),
            **{name: a[name] for name in _COLOURS})
        visual = trimesh.visual.TextureVisuals(uv=a["uv"], material=mat)
    return trimesh.Trimesh(a["vertices"], a["faces"], vertex_normals=a["vertex_normals"],
                           visual=visual, process=False)
