"""Object sets: what an object is to the simulator, the renderer and the data writer.

An :class:`ObjectSpec` names one rigid object: a textured visual mesh, a collision mesh (a
convex decomposition) in the same frame, the scale that turns mesh units into metres, and the
physical / annotation facts (mass, BOP object id, ADD-S symmetry, the transform to the
YCB-Video model frame).  Every other module works on ``ObjectSpec`` lists and never on folder
layouts.

Sources (see :func:`load_objects`):
- a folder in the official YCB layout (``<id>/google_16k/textured.obj`` ...), with an optional
  ``objects.json`` (mass, ``ycbv_obj_id``, ``symmetric_for_adds``, ``T_g16k_to_ycbv``);
- any folder of OBJ/PLY meshes (``units`` option);
- ``"procedural"``: a built-in set generated on first use (no download);
- ``"ycb"``: the folder ``rede assets fetch-ycb`` downloads to (``<cache>/ycb``).

Collision meshes are always OBJ files with one ``o`` group per convex part, which is what
``pybullet.createCollisionShape(GEOM_MESH)`` turns into a compound of convex hulls (an STL
would become a single hull).  YCB's ``textured_vhacd.stl`` is converted once, meshes without
a decomposition get one from ``pybullet.vhacd``; both are cached under
:func:`default_cache_dir` keyed by a hash of the file's content.
"""
from __future__ import annotations

import hashlib
import json
import logging
import os
import re
import tempfile
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

from rede.core.atomic import atomic_write_text
from rede.core.bop import mesh_diameter
from rede.core.errors import UserError
from rede.core.ycb import YCB_SUBDIR, is_ycb_layout

log = logging.getLogger(__name__)

UNITS = {"m": 1.0, "cm": 0.01, "mm": 0.001}
MESH_SUFFIXES = (".obj", ".ply")
COLLISION_SUFFIXES = ("_vhacd", "_collision")   # <stem>_vhacd.obj beside <stem>.obj
DEFAULT_DENSITY = 500.0        # kg/m^3, for meshes without a given mass (YCB objects: 200-1200)
FALLBACK_MASS = 0.2            # kg, when the mesh is not watertight (volume undefined)
VHACD_RESOLUTION = 50_000      # voxels; pybullet's range is 10,000-16,000,000


class ObjectSetError(UserError):
    """An object folder or mesh is unusable; the message names the file."""


@dataclass(frozen=True)
class ObjectSpec:
    name: str                       # e.g. "002_master_chef_can"
    obj_id: int                     # BOP object id (YCB-Video id when objects.json gives one)
    mesh_path: Path                 # textured visual mesh (OBJ with MTL+texture, or PLY)
    collision_path: Path            # convex decomposition, same frame and units as mesh_path
    scale: float = 1.0              # mesh units -> metres
    mass: float = 0.2               # kg
    symmetric: bool = False         # treated as symmetric under ADD-S
    T_to_ycbv: tuple[float, ...] | None = None  # 16 floats, row-major, metres: v_ycbv = T v_mesh

    def transform_to_ycbv(self) -> np.ndarray | None:
        """(4, 4) float64 transform from the mesh frame to the YCB-Video frame, or None."""
        return None if self.T_to_ycbv is None else np.asarray(self.T_to_ycbv, float).reshape(4, 4)


# ----------------------------------------------------------------------------- public API


def default_cache_dir() -> Path:
    """``$REDE_CACHE_DIR`` if set, else ``~/.cache/rede-sim``."""
    env = os.environ.get("REDE_CACHE_DIR")
    return Path(env).expanduser() if env else Path.home() / ".cache" / "rede-sim"


def load_objects(source: str | Path | None = None, units: str = "m",
                 cache_dir: Path | None = None, *,
                 vhacd_resolution: int = VHACD_RESOLUTION,
                 density: float = DEFAULT_DENSITY) -> list[ObjectSpec]:
    """The object set named by ``source``, sorted by ``obj_id``.

    ``source``: ``None`` (``$REDE_YCB_DIR`` if set, else ``"procedural"``), ``"procedural"``,
    ``"ycb"`` (the ``fetch-ycb`` download folder), or a folder (YCB layout, detected, or a
    flat folder of ``*.obj`` / ``*.ply`` meshes in ``units`` "m" | "cm" | "mm").
    Missing collision meshes are computed with V-HACD (``vhacd_resolution`` voxels) and
    cached; masses not given are ``volume * density`` (``FALLBACK_MASS`` if not watertight).
    """
    cache_dir = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    if source is None:
        source = os.environ.get("REDE_YCB_DIR") or "procedural"
    if units not in UNITS:
        raise ObjectSetError(f"unknown units {units!r} for {source}; expected one of "
                             f"{', '.join(UNITS)}")
    if str(source) == "procedural":
        from sim.scene.procedural import build_procedural_set
        return sorted(build_procedural_set(cache_dir), key=lambda s: s.obj_id)
    folder = Path(source).expanduser()
    if str(source) == "ycb" and not folder.is_dir():
        folder = cache_dir / "ycb"
        if not folder.is_dir():
            raise ObjectSetError(f"no downloaded YCB models at {folder}; run "
                                 f"'rede assets fetch-ycb' first")
    if not folder.is_dir():
        raise ObjectSetError(f"object folder not found: {folder}")
    opts = dict(cache_dir=cache_dir, vhacd_resolution=vhacd_resolution, density=density)
    if is_ycb_layout(folder):
        specs = _load_ycb_folder(folder, **opts)
    else:
        specs = _load_mesh_folder(folder, UNITS[units], **opts)
    return sorted(specs, key=lambda s: s.obj_id)


def select_objects(objects: list[ObjectSpec], wanted: list[str | int]) -> list[ObjectSpec]:
    """The specs named in ``wanted`` (in that order, without repeats).

    Each entry is an ``obj_id`` (int or digit string), a full name, or a YCB name without
    its numeric prefix (``"mustard_bottle"`` for ``"006_mustard_bottle"``).
    """
    by_id = {s.obj_id: s for s in objects}
    by_name = {s.name: s for s in objects}
    short = {}
    for s in objects:
        m = re.fullmatch(r"\d+_(.+)", s.name)
        if m:
            short.setdefault(m.group(1), s)
    out: list[ObjectSpec] = []
    for w in wanted:
        key = str(w).strip()
        spec = (by_id.get(int(key)) if key.isdigit() else None) or by_name.get(key) \
            or short.get(key)
        if spec is None:
            names = ", ".join(f"{s.obj_id}:{s.name}" for s in objects)
            raise ObjectSetError(f"unknown object {w!r}; available: {names}")
        if spec not in out:
            out.append(spec)
    return out


def load_mesh(spec: ObjectSpec) -> "trimesh.Trimesh":  # noqa: F821
    """The visual mesh of ``spec`` in metres, texture kept (``TextureVisuals`` with uv+image).

    Loaded once per process (keyed by path, modification time and scale); each call returns
    a cheap copy, so callers may modify it.
    """
    path = Path(spec.mesh_path)
    try:
        mtime = path.stat().st_mtime_ns
    except FileNotFoundError:
        raise ObjectSetError(f"mesh file not found: {path}") from None
    return _load_mesh_cached(str(path), mtime, float(spec.scale)).copy()


def sample_surface_points(spec: ObjectSpec, n: int, seed: int = 0) -> np.ndarray:
    """(n, 3) float32 points on the visual surface of ``spec``, metres, area-uniform.

    Deterministic: the same ``(spec, n, seed)`` gives the same points.
    """
    return sample_surface(spec, n, seed)[0]


def sample_surface(spec: ObjectSpec, n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Points (n, 3) float32 on the visual surface of ``spec`` (metres, area-uniform) and the
    outward normals (n, 3) of the faces they lie on; deterministic in ``(spec, n, seed)``."""
    import trimesh
    mesh = load_mesh(spec)
    pts, faces = trimesh.sample.sample_surface(mesh, int(n), seed=seed)
    return np.asarray(pts, dtype=np.float32), np.asarray(mesh.face_normals[faces], np.float32)


def object_diameter(spec: ObjectSpec) -> float:
    """Largest distance between two vertices of the visual mesh, metres (BOP's diameter)."""
    return mesh_diameter(load_mesh(spec).vertices)


def obj_material_files(obj_path: Path) -> list[Path]:
    """The MTL files and texture images an OBJ references (MTLs first), resolved to paths.

    Raises :class:`ObjectSetError` naming the file when an MTL or texture is missing.
    """
    obj_path = Path(obj_path)
    out: list[Path] = []
    for line in obj_path.read_bytes().splitlines():
        if not line.startswith(b"mtllib"):
            continue
        name = line[len(b"mtllib"):].decode("utf-8", "replace").strip()
        if not name:
            continue
        mtl = obj_path.parent / name
        if not mtl.is_file():
            raise ObjectSetError(f"material file missing: {mtl} (referenced by {obj_path})")
        out.append(mtl)
        for mline in mtl.read_text(errors="replace").splitlines():
            tokens = mline.split()
            if tokens and tokens[0].lower().startswith("map_") and len(tokens) > 1:
                tex = mtl.parent / tokens[-1]
                if not tex.is_file():
                    raise ObjectSetError(f"texture missing: {tex} (referenced by {mtl})")
                out.append(tex)
    return out


def collision_mesh_for(mesh_path: Path, cache_dir: Path | None = None,
                       vhacd_resolution: int = VHACD_RESOLUTION) -> Path:
    """A cached V-HACD decomposition of ``mesh_path`` (OBJ, one ``o`` group per hull).

    Keyed by the SHA-1 of the file and the parameters: a second call (in this process or
    another) returns the cached file without recomputing.
    """
    cache_dir = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    mesh_path = Path(mesh_path)
    key = _file_hash(mesh_path, f"vhacd-r{vhacd_resolution}")
    out = cache_dir / "vhacd" / f"{key}.obj"
    if out.is_file():
        return out
    out.parent.mkdir(parents=True, exist_ok=True)
    log.info("computing convex decomposition of %s (cached as %s)", mesh_path, out)
    with tempfile.TemporaryDirectory(dir=out.parent, prefix=".vhacd-") as tmp:
        src = mesh_path
        if mesh_path.suffix.lower() != ".obj":   # pybullet's V-HACD reads OBJ only
            src = Path(tmp) / "input.obj"
            _write_parts_obj(src, [_load_geometry(mesh_path)])
        dst = Path(tmp) / "out.obj"
        _run_vhacd(src, dst, Path(tmp) / "log.txt", vhacd_resolution)
        if not dst.is_file() or dst.stat().st_size == 0:
            raise ObjectSetError(f"convex decomposition (V-HACD) failed for {mesh_path}")
        os.replace(dst, out)
    return out


def collision_obj_from_soup(soup_path: Path, cache_dir: Path | None = None) -> Path:
    """A cached multi-part OBJ of a convex-hull soup (e.g. YCB's ``textured_vhacd.stl``).

    Each connected component becomes one ``o`` group, so PyBullet builds a compound of
    convex hulls rather than one hull around everything.
    """
    cache_dir = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    soup_path = Path(soup_path)
    if soup_path.suffix.lower() == ".obj":
        return soup_path
    out = cache_dir / "collision" / f"{_file_hash(soup_path, 'parts-v1')}.obj"
    if out.is_file():
        return out
    mesh = _load_geometry(soup_path)
    parts = [p for p in mesh.split(only_watertight=False) if len(p.faces) >= 4]
    _write_parts_obj(out, parts or [mesh])
    return out


# ----------------------------------------------------------------------------- loaders


def _load_ycb_folder(folder: Path, cache_dir: Path, vhacd_resolution: int,
                     density: float) -> list[ObjectSpec]:
    meta = _read_objects_json(folder)
    dirs = sorted(d.name for d in folder.iterdir() if d.is_dir() and (d / YCB_SUBDIR).is_dir())
    if meta is not None:
        unlisted = sorted(set(dirs) - set(meta))
        if unlisted:
            raise ObjectSetError(f"{folder / 'objects.json'} does not list object folder(s) "
                                 f"{', '.join(unlisted)}")
        names = sorted(meta)
    else:
        names = dirs
    if not names:
        raise ObjectSetError(f"no objects in YCB folder {folder}")
    entries = []                      # validate everything before any slow work
    for index, name in enumerate(names, start=1):
        sub = folder / name / YCB_SUBDIR
        mesh_path = sub / "textured.obj"
        if not mesh_path.is_file():
            raise ObjectSetError(f"YCB object mesh missing: {mesh_path}")
        if not (sub / "textured.mtl").is_file():
            raise ObjectSetError(f"material file missing: {sub / 'textured.mtl'}")
        if not any(p.suffix.lower() != ".mtl" for p in obj_material_files(mesh_path)):
            raise ObjectSetError(f"texture missing for {mesh_path} (textured.mtl names none)")
        entry = (meta or {}).get(name, {})
        entries.append((name, int(entry.get("ycbv_obj_id", index)), mesh_path, entry))
    _check_unique_ids([(name, obj_id) for name, obj_id, _, _ in entries], folder)
    specs = []
    for name, obj_id, mesh_path, entry in entries:
        stl = mesh_path.parent / "textured_vhacd.stl"
        if stl.is_file():
            collision = collision_obj_from_soup(stl, cache_dir)
        else:
            collision = collision_mesh_for(mesh_path, cache_dir, vhacd_resolution)
        mass = entry.get("mass_kg")
        T = entry.get("T_g16k_to_ycbv")
        specs.append(ObjectSpec(
            name=name, obj_id=obj_id, mesh_path=mesh_path, collision_path=collision, scale=1.0,
            mass=float(mass) if mass is not None else _mass_from_volume(mesh_path, 1.0, density),
            symmetric=bool(entry.get("symmetric_for_adds", False)),
            T_to_ycbv=tuple(float(x) for x in T) if T is not None else None))
    return specs


def _load_mesh_folder(folder: Path, scale: float, cache_dir: Path, vhacd_resolution: int,
                      density: float) -> list[ObjectSpec]:
    files = sorted(p for p in folder.iterdir()
                   if p.is_file() and p.suffix.lower() in MESH_SUFFIXES
                   and not p.stem.endswith(COLLISION_SUFFIXES))
    if not files:
        raise ObjectSetError(f"no meshes (*.obj, *.ply) or YCB objects in {folder}")
    for path in files:                        # missing MTL / texture -> clear error, early
        if path.suffix.lower() == ".obj":
            obj_material_files(path)
    specs = []
    for index, path in enumerate(files, start=1):
        collision = _sibling_collision(path)
        if collision is not None:
            collision = collision_obj_from_soup(collision, cache_dir)
        else:
            collision = collision_mesh_for(path, cache_dir, vhacd_resolution)
        specs.append(ObjectSpec(name=path.stem, obj_id=index, mesh_path=path,
                                collision_path=collision, scale=scale,
                                mass=_mass_from_volume(path, scale, density)))
    return specs


def _sibling_collision(path: Path) -> Path | None:
    for suffix in COLLISION_SUFFIXES:
        for ext in (".obj", ".stl", ".ply"):
            cand = path.with_name(path.stem + suffix + ext)
            if cand.is_file():
                return cand
    return None


def _read_objects_json(folder: Path) -> dict | None:
    path = folder / "objects.json"
    if not path.is_file():
        return None
    try:
        data = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ObjectSetError(f"malformed {path}: not valid JSON ({e})") from None
    if not isinstance(data, dict) or not all(isinstance(v, dict) for v in data.values()):
        raise ObjectSetError(f"malformed {path}: expected a mapping of object id -> mapping")
    for name, entry in data.items():
        bad = None
        if "ycbv_obj_id" in entry and not (isinstance(entry["ycbv_obj_id"], int)
                                           and entry["ycbv_obj_id"] >= 1):
            bad = "ycbv_obj_id must be an integer >= 1"
        elif "mass_kg" in entry and not (isinstance(entry["mass_kg"], (int, float))
                                         and entry["mass_kg"] > 0):
            bad = "mass_kg must be a positive number"
        elif "symmetric_for_adds" in entry and not isinstance(entry["symmetric_for_adds"], bool):
            bad = "symmetric_for_adds must be true or false"
        elif "T_g16k_to_ycbv" in entry and not _is_matrix16(entry["T_g16k_to_ycbv"]):
            bad = "T_g16k_to_ycbv must be 16 numbers (row-major 4x4)"
        if bad:
            raise ObjectSetError(f"malformed {path}: {name}: {bad}")
    return data


def _is_matrix16(value) -> bool:
    return (isinstance(value, list) and len(value) == 16
            and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in value))


def _check_unique_ids(named_ids: list[tuple[str, int]], folder: Path) -> None:
    seen: dict[int, str] = {}
    for name, obj_id in named_ids:
        if obj_id in seen:
            raise ObjectSetError(f"duplicate object id {obj_id} in {folder} "
                                 f"({seen[obj_id]} and {name})")
        seen[obj_id] = name


# ----------------------------------------------------------------------------- helpers


@lru_cache(maxsize=256)
def _load_mesh_cached(path: str, mtime_ns: int, scale: float):
    import trimesh

    from sim.scene import mesh_cache
    stored = mesh_cache.cache_file(default_cache_dir(), path)
    mesh = mesh_cache.load(stored) if stored.is_file() else None
    if mesh is None:
        try:
            with np.errstate(invalid="ignore"):     # trimesh casts NaN uv while merging
                mesh = trimesh.load(path, force="mesh")
        except Exception as e:  # noqa: BLE001 - trimesh raises many kinds
            raise ObjectSetError(f"cannot read mesh {path}: {e}") from None
        if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
            raise ObjectSetError(f"mesh {path} has no triangles")
        mesh_cache.save(mesh, stored)
    if scale != 1.0:
        mesh.apply_scale(scale)
    return mesh


def _load_geometry(path: Path):
    """Geometry only (positions merged, no visuals): for volumes and decompositions."""
    import trimesh
    try:
        mesh = trimesh.load(str(path), force="mesh", skip_materials=True)
    except Exception as e:  # noqa: BLE001
        raise ObjectSetError(f"cannot read mesh {path}: {e}") from None
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise ObjectSetError(f"mesh {path} has no triangles")
    return trimesh.Trimesh(mesh.vertices, mesh.faces, process=True)


def _mass_from_volume(path: Path, scale: float, density: float) -> float:
    mesh = _load_geometry(path)
    if not mesh.is_watertight or mesh.volume <= 0:
        return FALLBACK_MASS
    return float(mesh.volume * scale ** 3 * density)


def _file_hash(path: Path, salt: str) -> str:
    h = hashlib.sha1(salt.encode())
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()[:20]


def _write_parts_obj(path: Path, parts) -> None:
    """Write meshes as one OBJ, one ``o part_i`` group each; temp name + rename."""
    lines, offset = [], 1
    for i, part in enumerate(parts):
        lines.append(f"o part_{i}")
        lines.extend(f"v {x:.6g} {y:.6g} {z:.6g}" for x, y, z in np.asarray(part.vertices))
        lines.extend(f"f {a + offset} {b + offset} {c + offset}"
                     for a, b, c in np.asarray(part.faces))
        offset += len(part.vertices)
    atomic_write_text(path, "\n".join(lines) + "\n")


def _run_vhacd(src: Path, dst: Path, log_path: Path, resolution: int) -> None:
    from sim.scene.quiet import import_pybullet, quiet_fds
    pybullet = import_pybullet()
    with quiet_fds(1):
        pybullet.vhacd(str(src), str(dst), str(log_path), resolution=int(resolution),
                       maxNumVerticesPerCH=64, depth=10)


