"""A built-in object set that needs no download: nine textured household-like shapes.

Boxes of three aspect ratios, two cans, a bottle (lathe profile), a mug (hollow lathe with a
handle), an L-shaped block and one plain cylinder whose texture depends on height only (the
one object marked ``symmetric``). Sizes are 3.5-21 cm, like YCB objects.

Most of these shapes have geometric twins: a box looks the same after a half-turn about any
of its axes, a can after any turn about its own. Only the texture tells the twins apart, so
the textures are made to be read at a small model's 64 px crops: each box face has its own
hue, and a lathe's hue runs once round the colour wheel with the angle about its axis (its
lower part pale). A stripes, checkers or noise pattern modulates the brightness, and
off-centre dark marks stand for logos. (With v1's finer patterns in one hue per object, the
demo's model, trained for 7 minutes, could not read the twins apart: docs/learning.md.)

Each object is written once to ``<cache>/procedural/<VERSION>/<name>/`` as ``textured.obj`` +
``textured.mtl`` + ``texture_map.png`` (mesh frame: metres, centred on the bounding box)
and ``collision.obj``, an exact convex decomposition (one ``o`` group per convex part:
the hull for convex shapes, frustums for lathes, wall sectors for the mug, two boxes for
the L). Everything is seeded, so the files are the same on every machine; each object is
written into a temporary folder and renamed into place.
"""
from __future__ import annotations

import os
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from sim.scene.objects import ObjectSpec, _write_parts_obj, default_cache_dir

VERSION = "v2"          # v2: textures whose colour gives the orientation
TEX_SIZE = 512
N_SEG = 48                   # angular segments of lathe shapes

Piece = tuple[np.ndarray, np.ndarray, np.ndarray]   # vertices (V, 3), uv (V, 2), faces (F, 3)
Rect = tuple[float, float, float, float]             # u0, v0, u1, v1 in the texture atlas


# ----------------------------------------------------------------------------- geometry


def box_piece(extents, rect: Rect = (0, 0, 1, 1), center=(0, 0, 0)) -> Piece:
    """A box with its six faces mapped to a 3x2 grid of cells of ``rect`` (24 vertices)."""
    ext = np.asarray(extents, float) / 2
    c = np.asarray(center, float)
    verts, uvs, faces = [], [], []
    cells = [(i % 3, i // 3) for i in range(6)]
    cw, ch = (rect[2] - rect[0]) / 3, (rect[3] - rect[1]) / 2
    pad = 2.0 / TEX_SIZE
    for k, (axis, sign) in enumerate([(a, s) for a in range(3) for s in (1, -1)]):
        b, d = [i for i in range(3) if i != axis]
        quad = []
        for sb, sd in ((-1, -1), (1, -1), (1, 1), (-1, 1)):
            p = np.zeros(3)
            p[axis], p[b], p[d] = sign * ext[axis], sb * ext[b], sd * ext[d]
            quad.append(p)
        quad = np.array(quad)
        normal = np.cross(quad[1] - quad[0], quad[2] - quad[0])
        order = [0, 1, 2, 3] if normal[axis] * sign > 0 else [0, 3, 2, 1]
        col, row = cells[k]
        u0, v0 = rect[0] + col * cw + pad, rect[1] + row * ch + pad
        u1, v1 = rect[0] + (col + 1) * cw - pad, rect[1] + (row + 1) * ch - pad
        quv = np.array([[u0, v0], [u1, v0], [u1, v1], [u0, v1]])
        base = len(verts) * 4
        verts.append(quad[order] + c)
        uvs.append(quv[order])
        faces += [[base, base + 1, base + 2], [base, base + 2, base + 3]]
    return np.concatenate(verts), np.concatenate(uvs), np.array(faces)


def lathe_piece(profile, rect: Rect = (0, 0, 1, 1), n_seg: int = N_SEG) -> Piece:
    """Surface of revolution about z of a ``(P, 2)`` (r, z) profile; u = angle, v = arclength.

    A profile that starts and ends at r = 0 gives a closed surface (pole triangles of zero
    area are dropped). Faces point outward for a profile that goes up the outside.
    """
    prof = np.asarray(profile, float)
    seg = np.linalg.norm(np.diff(prof, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)]) / seg.sum()
    theta = np.linspace(0, 2 * np.pi, n_seg + 1)
    r = prof[:, :1] * np.ones(n_seg + 1)                       # (P, n_seg + 1)
    z = prof[:, 1:] * np.ones(n_seg + 1)
    verts = np.stack([r * np.cos(theta), r * np.sin(theta), z], axis=-1).reshape(-1, 3)
    pad = 2.0 / TEX_SIZE
    uu = rect[0] + pad + (rect[2] - rect[0] - 2 * pad) * theta / (2 * np.pi)
    vv = rect[1] + pad + (rect[3] - rect[1] - 2 * pad) * s
    uv = np.stack(np.meshgrid(uu, vv), axis=-1).reshape(-1, 2)
    i, j = np.meshgrid(np.arange(len(prof) - 1), np.arange(n_seg), indexing="ij")
    a = (i * (n_seg + 1) + j).ravel()
    b, c, d = a + 1, a + n_seg + 2, a + n_seg + 1
    faces = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    tri = verts[faces]
    area = np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    return verts, uv, faces[area > 1e-12]


def sweep_piece(path_pts, half_w: float, half_d: float, rect: Rect) -> Piece:
    """A tube of rectangular section swept along a ``(K, 3)`` path in the x-z plane (open ends)."""
    path_pts = np.asarray(path_pts, float)
    tang = np.gradient(path_pts, axis=0)
    tang /= np.linalg.norm(tang, axis=1, keepdims=True)
    side = np.array([0.0, 1.0, 0.0])
    normal = np.cross(side, tang)
    corners = [(-1, -1), (1, -1), (1, 1), (-1, 1), (-1, -1)]
    ring = np.stack([path_pts + a * half_w * side + b * half_d * normal for a, b in corners],
                    axis=1)                                   # (K, 5, 3), last = first
    K = len(path_pts)
    verts = ring.reshape(-1, 3)
    uu, vv = np.meshgrid(np.linspace(rect[0], rect[2], K), np.linspace(rect[1], rect[3], 5),
                         indexing="ij")                       # (K, 5): along path, around
    uv = np.stack([uu, vv], axis=-1).reshape(-1, 2)
    i, j = np.meshgrid(np.arange(K - 1), np.arange(4), indexing="ij")
    a = (i * 5 + j).ravel()
    faces = np.concatenate([np.stack([a, a + 5, a + 6], 1), np.stack([a, a + 6, a + 1], 1)])
    return verts, uv, faces


def frustum_parts(profile, n_seg: int = 24) -> list[np.ndarray]:
    """Convex parts of a solid lathe: one ``(2 n_seg, 3)`` point set per rising profile step."""
    prof = np.asarray(profile, float)
    theta = np.linspace(0, 2 * np.pi, n_seg, endpoint=False)
    circle = np.stack([np.cos(theta), np.sin(theta), np.zeros_like(theta)], 1)
    parts = []
    for (r0, z0), (r1, z1) in zip(prof[:-1], prof[1:]):
        if z1 - z0 > 1e-9:
            parts.append(np.concatenate([circle * max(r0, 1e-4) + [0, 0, z0],
                                         circle * max(r1, 1e-4) + [0, 0, z1]]))
    return parts


def box_corners(extents, center=(0, 0, 0)) -> np.ndarray:
    """(8, 3) corners of an axis-aligned box."""
    signs = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float)
    return signs * np.asarray(extents, float) / 2 + np.asarray(center, float)


# ----------------------------------------------------------------------------- textures


def _palette(rng: np.random.Generator, hue: float, n: int = 4) -> np.ndarray:
    """(n, 3) uint8 colours around ``hue`` (0-1) with varied saturation and value."""
    import colorsys
    values = rng.permutation(np.linspace(0.3, 1.0, n))         # contrast between colours
    cols = []
    for k in range(n):
        h = (hue + rng.uniform(-0.08, 0.08) + (0.5 if k == n - 1 else 0.0)) % 1.0
        cols.append(colorsys.hsv_to_rgb(h, rng.uniform(0.45, 1.0), values[k]))
    return (np.array(cols) * 255).astype(np.uint8)


def _smooth_noise(rng, size: int, cells: int) -> np.ndarray:
    """(size, size) float noise in [0, 1], bicubic upsampling of a ``cells``^2 random grid."""
    from PIL import Image
    small = (rng.random((cells, cells)) * 255).astype(np.uint8)
    big = Image.fromarray(small).resize((size, size), Image.BICUBIC)
    return np.asarray(big, np.float32) / 255.0


def pattern(kind: str, rng: np.random.Generator, hue: float, size: int = TEX_SIZE,
            n_blocks: int = 6) -> np.ndarray:
    """A (size, size, 3) uint8 texture: ``kind`` in stripes | checkers | noise | bands.

    All but ``bands`` get ``n_blocks`` random colour rectangles on top (text-free "logos"),
    so that the image has no rotational symmetry. ``bands`` varies with the row only.
    """
    pal = _palette(rng, hue)
    yy, xx = np.mgrid[0:size, 0:size].astype(np.float32) / size
    if kind == "stripes":
        ang = rng.uniform(0, np.pi)
        period = rng.uniform(0.06, 0.15)
        idx = (np.floor((xx * np.cos(ang) + yy * np.sin(ang)) / period) % 3).astype(int)
    elif kind == "checkers":
        n = int(rng.integers(4, 9))
        idx = ((np.floor(xx * n) + np.floor(yy * n)) % 2).astype(int)
    elif kind == "noise":
        idx = np.clip((_smooth_noise(rng, size, 6) * 3).astype(int), 0, 2)
    elif kind == "bands":
        edges = np.sort(rng.uniform(0, 1, 7))
        idx = (np.searchsorted(edges, yy[:, :1]) % 3).repeat(size, 1)
        n_blocks = 0
    else:
        raise ValueError(f"unknown pattern {kind!r}")
    img = pal[idx]
    for _ in range(n_blocks):
        h, w = rng.uniform(0.06, 0.3, 2)
        y0, x0 = rng.uniform(0, 1 - h), rng.uniform(0, 1 - w)
        colour = pal[3] if rng.random() < 0.5 else rng.integers(0, 256, 3)
        img[int(y0 * size):int((y0 + h) * size), int(x0 * size):int((x0 + w) * size)] = colour
    return img


# ----------------------------------------------------------------------------- the set


@dataclass(frozen=True)
class ProceduralObject:
    name: str
    mass: float                                   # kg
    build: Callable[[], tuple[list[Piece], list[np.ndarray]]]  # visual pieces, convex parts
    texture: Callable[[np.random.Generator], np.ndarray]
    symmetric: bool = False


def _convex(pieces: list[Piece]) -> list[np.ndarray]:
    return [np.concatenate([p[0] for p in pieces])]


def _box(extents):
    def build():
        pieces = [box_piece(extents)]
        return pieces, _convex(pieces)
    return build


def _lathe(profile):
    def build():
        return [lathe_piece(profile)], frustum_parts(profile)
    return build


def _can_profile(r, h, bevel=0.004):
    return [(0, 0), (r - bevel, 0), (r, bevel), (r, h - bevel), (r - bevel, h), (0, h)]


def _bottle_profile():
    return [(0, 0), (0.034, 0), (0.036, 0.006), (0.036, 0.11), (0.032, 0.13), (0.022, 0.148),
            (0.013, 0.158), (0.012, 0.172), (0.014, 0.172), (0.014, 0.195), (0, 0.195)]


def _mug():
    R, H, t, n = 0.042, 0.095, 0.005, 12
    cup = lathe_piece([(0, 0), (R, 0), (R, H), (R - t, H), (R - t, t), (0, t)],
                      rect=(0, 0, 1, 0.8))
    # handle: a rectangular tube along a half circle on the +x side, ends inside the wall
    rh, zc = 0.028, H * 0.52
    ang = np.linspace(-np.pi / 2, np.pi / 2, 13)
    path = np.stack([R - t / 2 + rh * np.cos(ang), np.zeros_like(ang), zc + rh * np.sin(ang)], 1)
    handle = sweep_piece(path, 0.008, 0.0045, rect=(0, 0.82, 1, 1))
    # convex parts: bottom disc, n wall sectors, one block per handle segment
    parts = frustum_parts([(R, 0), (R, t)])
    th = np.linspace(0, 2 * np.pi, n + 1)
    for a0, a1 in zip(th[:-1], th[1:]):
        a = np.linspace(a0, a1, 4)
        ring = [np.stack([rr * np.cos(a), rr * np.sin(a), np.full_like(a, zz)], 1)
                for rr in (R - t, R) for zz in (t * 0.5, H)]
        parts.append(np.concatenate(ring))
    hv = handle[0].reshape(len(path), 5, 3)[:, :4]
    parts += [np.concatenate([hv[k], hv[k + 1]]) for k in range(len(path) - 1)]
    return [cup, handle], parts


def _l_block():
    base, post = (0.12, 0.05, 0.04), (0.04, 0.05, 0.08)
    cb, cp = (0, 0, 0.02), (0.04, 0, 0.08)
    pieces = [box_piece(base, (0, 0, 0.5, 1), cb), box_piece(post, (0.5, 0, 1, 1), cp)]
    return pieces, [box_corners(base, cb), box_corners(post, cp)]


def _hsv(h, s, v) -> np.ndarray:
    """(H, W, 3) uint8 RGB from hue, saturation and value arrays in [0, 1]."""
    from PIL import Image
    hsv = np.stack(np.broadcast_arrays(h % 1.0, s, v), axis=-1)
    return np.array(Image.fromarray((np.clip(hsv, 0, 1) * 255).astype(np.uint8), "HSV")
                      .convert("RGB"))


def _value(kind: str, rng: np.random.Generator, size: int = TEX_SIZE) -> np.ndarray:
    """(size, size) brightness in [0.6, 1]: ``kind``'s pattern as light and dark levels."""
    levels = pattern(kind, rng, 0.0, size, n_blocks=0).astype(np.float32).mean(-1)
    span = np.ptp(levels)
    return 0.6 + 0.4 * (levels - levels.min()) / (span if span > 0 else 1.0)


def _marks(img: np.ndarray, rng: np.random.Generator, cells: tuple[int, int]) -> np.ndarray:
    """A dark off-centre mark in each cell of a ``cells`` = (columns, rows) grid (a "logo")."""
    h, w = img.shape[0] // cells[1], img.shape[1] // cells[0]
    for r in range(cells[1]):
        for c in range(cells[0]):
            y0 = r * h + int(rng.integers(h // 8, h // 2))
            x0 = c * w + int(rng.integers(w // 8, w // 2))
            img[y0:y0 + h // 5, x0:x0 + w // 4] = (img[y0:y0 + h // 5, x0:x0 + w // 4] * 0.25
                                                   ).astype(np.uint8)
    return img


def _wheel_tex(kind, hue):
    """A lathe's texture whose colour says where a point is: the hue runs once round the
    colour wheel with the angle about the axis (u) and the lower 40 % (v) is pale, so one
    point's colour gives its angle and its half even at the demo's 64 px crops; ``kind``'s
    pattern modulates the brightness."""
    def make(rng):
        yy, xx = np.mgrid[0:TEX_SIZE, 0:TEX_SIZE].astype(np.float32) / TEX_SIZE
        sat = np.where(yy > 0.4, 0.9, 0.35)
        return _marks(_hsv(hue + xx, sat, _value(kind, rng)), rng, (4, 1))
    return make


def _cells_tex(kind, hue, cols: int = 3, rows: int = 2):
    """An atlas of ``cols`` x ``rows`` face cells (:func:`box_piece`'s 3 x 2 layout), each
    face its own hue spread round the colour wheel: which faces are in view, and so which
    of a box's geometric twins it is, reads from colour alone; ``kind``'s pattern
    modulates the brightness, and each face has an off-centre dark mark."""
    def make(rng):
        yy, xx = np.mgrid[0:TEX_SIZE, 0:TEX_SIZE].astype(np.float32) / TEX_SIZE
        cell = np.floor(xx * cols) + cols * np.floor(yy * rows)
        order = rng.permutation(cols * rows)            # neighbouring cells, distant hues
        return _marks(_hsv(hue + order[cell.astype(int)] / (cols * rows), 0.85,
                           _value(kind, rng)), rng, (cols, rows))
    return make


def _tex(kind, hue):
    return lambda rng: pattern(kind, rng, hue)


OBJECTS: tuple[ProceduralObject, ...] = (
    ProceduralObject("box_tall", 0.41, _box((0.06, 0.16, 0.21)), _cells_tex("stripes", 0.0)),
    ProceduralObject("box_medium", 0.51, _box((0.045, 0.09, 0.175)), _cells_tex("checkers", 0.6)),
    ProceduralObject("box_flat", 0.19, _box((0.09, 0.11, 0.035)), _cells_tex("noise", 0.3)),
    ProceduralObject("can_soup", 0.35, _lathe(_can_profile(0.033, 0.10)),
                     _wheel_tex("stripes", 0.08)),
    ProceduralObject("can_tuna", 0.17, _lathe(_can_profile(0.043, 0.033)), _wheel_tex("noise", 0.5)),
    ProceduralObject("bottle", 0.60, _lathe(_bottle_profile()), _wheel_tex("checkers", 0.15)),
    ProceduralObject("mug", 0.12, _mug, _wheel_tex("noise", 0.8)),
    ProceduralObject("l_block", 0.15, _l_block, _cells_tex("stripes", 0.4, cols=6)),
    ProceduralObject("cylinder_plain", 0.25, _lathe(_can_profile(0.028, 0.12)),
                     _tex("bands", 0.7), symmetric=True),
)


def build_procedural_set(cache_dir: Path | None = None) -> list[ObjectSpec]:
    """The built-in set (obj_ids 1..9), written under ``<cache>/procedural/<VERSION>/`` on first use."""
    root = (Path(cache_dir) if cache_dir is not None else default_cache_dir()) \
        / "procedural" / VERSION
    specs = []
    for obj_id, obj in enumerate(OBJECTS, start=1):
        folder = root / obj.name
        if not _complete(folder):
            _write_object(obj, obj_id, folder)
        specs.append(ObjectSpec(name=obj.name, obj_id=obj_id,
                                mesh_path=folder / "textured.obj",
                                collision_path=folder / "collision.obj", scale=1.0,
                                mass=obj.mass, symmetric=obj.symmetric))
    return specs


FILES = ("textured.obj", "textured.mtl", "texture_map.png", "collision.obj")


def _complete(folder: Path) -> bool:
    return all((folder / f).is_file() for f in FILES)


def _write_object(obj: ProceduralObject, seed: int, folder: Path) -> None:
    import trimesh
    from PIL import Image
    pieces, parts = obj.build()
    verts = np.concatenate([p[0] for p in pieces])
    lo, hi = verts.min(0), verts.max(0)
    shift = -(lo + hi) / 2                        # mesh frame: centred on the bounding box
    lines = ["mtllib textured.mtl", "usemtl material_0"]
    v_lines, vt_lines, f_lines, offset = [], [], [], 1
    for v, uv, f in pieces:
        v_lines += [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in v + shift]
        vt_lines += [f"vt {a:.6f} {b:.6f}" for a, b in uv]
        f_lines += [f"f {a}/{a} {b}/{b} {c}/{c}" for a, b, c in f + offset]
        offset += len(v)
    folder.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=folder.parent, prefix=f".{obj.name}-"))
    try:
        (tmp / "textured.obj").write_text("\n".join(lines + v_lines + vt_lines + f_lines) + "\n")
        (tmp / "textured.mtl").write_text("newmtl material_0\nKa 1 1 1\nKd 1 1 1\nKs 0 0 0\n"
                                          "map_Kd texture_map.png\n")
        img = obj.texture(np.random.default_rng(1000 + seed))
        Image.fromarray(img).save(tmp / "texture_map.png", optimize=False)
        # parts shrunk by 1e-4 about their centroids so that no two share a vertex
        # position: readers that split a collision mesh into connected components (or
        # merge close vertices) still see each part on its own
        hulls = [trimesh.convex.convex_hull(p.mean(0) + (p - p.mean(0)) * (1 - 1e-4) + shift)
                 for p in parts]
        _write_parts_obj(tmp / "collision.obj", hulls)
        if folder.exists():                       # a stale, incomplete folder
            shutil.rmtree(folder, ignore_errors=True)
        for f in tmp.iterdir():
            f.chmod(0o644)
        tmp.chmod(0o755)
        try:
            os.rename(tmp, folder)
        except OSError:                           # another process finished it first
            if not _complete(folder):
                raise
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
