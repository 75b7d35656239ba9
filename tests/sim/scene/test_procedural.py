import numpy as np
import pytest
import trimesh
from PIL import Image

from sim.scene.objects import load_mesh, load_objects
from sim.scene.procedural import FILES, OBJECTS, VERSION, build_procedural_set


@pytest.fixture(scope="module")
def specs(tmp_path_factory):
    return build_procedural_set(tmp_path_factory.mktemp("proc_cache"))


def _texture(spec) -> np.ndarray:
    return np.asarray(Image.open(spec.mesh_path.parent / "texture_map.png").convert("RGB"),
                      np.float32)


def _collision_parts(spec) -> list[trimesh.Trimesh]:
    scene = trimesh.load(spec.collision_path, force="scene", split_objects=True,
                         group_material=False)
    return list(scene.geometry.values())


def test_set_is_numbered_and_sized_like_ycb(specs):
    assert [s.obj_id for s in specs] == list(range(1, len(OBJECTS) + 1))
    assert len({s.name for s in specs}) == len(specs) >= 8
    assert [s.name for s in specs if s.symmetric] == ["cylinder_plain"]
    for s in specs:
        mesh = load_mesh(s)
        assert 0.03 <= mesh.extents.min() and mesh.extents.max() <= 0.21, s.name
        assert np.allclose(mesh.bounds.mean(0), 0, atol=1e-6)            # centred
        assert 0.05 < s.mass < 1.0 and s.scale == 1.0 and s.T_to_ycbv is None


def test_meshes_load_with_their_texture(specs):
    for s in specs:
        assert all((s.mesh_path.parent / f).is_file() for f in FILES)
        mesh = load_mesh(s)
        assert isinstance(mesh.visual, trimesh.visual.TextureVisuals), s.name
        assert mesh.visual.uv.shape == (len(mesh.vertices), 2)
        assert mesh.visual.material.image.size == (512, 512)
        uv = mesh.visual.uv
        assert uv.min() >= 0 and uv.max() <= 1


def test_textures_differ_and_only_the_symmetric_one_is_uniform_around(specs):
    tex = {s.name: _texture(s) for s in specs}
    names = list(tex)
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            assert np.abs(tex[a] - tex[b]).mean() > 10, (a, b)
    for s in specs:
        # u (image columns) is the angle for lathes: a uniform texture varies by row only
        spread = np.abs(tex[s.name] - tex[s.name][:, :1]).max()
        assert (spread == 0) == s.symmetric, s.name


def _cell_colours(img: np.ndarray, cols: int, rows: int) -> np.ndarray:
    h, w = img.shape[0] // rows, img.shape[1] // cols
    return np.array([img[r * h:(r + 1) * h, c * w:(c + 1) * w].reshape(-1, 3).mean(0)
                     for r in range(rows) for c in range(cols)])


def test_colour_tells_a_shapes_geometric_twins_apart(specs):
    """Box faces differ in colour (a half-turn swaps a face with one of another colour), and
    a lathe's colour changes round its axis (opposite sides differ): the orientation reads
    from the colour of a few points, which a small model learns within the demo's budget."""
    tex = {s.name: _texture(s) for s in specs}
    for name, cols in (("box_tall", 3), ("box_medium", 3), ("box_flat", 3), ("l_block", 6)):
        c = _cell_colours(tex[name], cols, 2)
        d = np.linalg.norm(c[:, None] - c[None], axis=-1) + np.eye(len(c)) * 1e9
        assert d.min() > 25, name
    for name in ("can_soup", "can_tuna", "bottle", "mug"):
        column = tex[name].mean(0)                                   # (W, 3) mean over rows
        opposite = np.roll(column, column.shape[0] // 2, axis=0)
        assert np.linalg.norm(column - opposite, axis=-1).min() > 25, name


def test_collision_meshes_are_convex_parts_that_fit_the_visual(specs):
    import pybullet
    c = pybullet.connect(pybullet.DIRECT)
    try:
        for s in specs:
            parts = _collision_parts(s)
            assert all(p.is_convex for p in parts), s.name
            mesh = trimesh.Trimesh(load_mesh(s).vertices, load_mesh(s).faces)   # merged
            union = trimesh.util.concatenate(parts)
            assert np.allclose(union.bounds, mesh.bounds, atol=2e-3), s.name
            if mesh.is_watertight:
                ratio = sum(p.volume for p in parts) / mesh.volume
                assert 0.95 < ratio < 1.1, (s.name, ratio)
            shape = pybullet.createCollisionShape(pybullet.GEOM_MESH,
                                                  fileName=str(s.collision_path),
                                                  physicsClientId=c)
            body = pybullet.createMultiBody(s.mass, shape, physicsClientId=c)
            lo, hi = pybullet.getAABB(body, physicsClientId=c)
            assert np.allclose(lo, mesh.bounds[0], atol=5e-3), s.name
            assert np.allclose(hi, mesh.bounds[1], atol=5e-3), s.name
        by_name = {s.name: s for s in specs}
        assert len(_collision_parts(by_name["mug"])) > 10       # hollow: wall sectors
        assert len(_collision_parts(by_name["l_block"])) == 2
        assert len(_collision_parts(by_name["box_tall"])) == 1
    finally:
        pybullet.disconnect(c)


def test_mug_is_hollow(specs):
    from scipy.spatial import ConvexHull
    mug = next(s for s in specs if s.name == "mug")
    v = load_mesh(mug).vertices
    rim = v[v[:, 2] > v[:, 2].max() - 1e-6]                  # the cup's top rim
    inside = np.array([*rim[:, :2].mean(0), v[:, 2].mean()])   # on the axis, mid-height
    for p in _collision_parts(mug):
        eq = ConvexHull(p.vertices).equations
        assert (eq[:, :3] @ inside + eq[:, 3]).max() > 0        # outside this part


def test_build_is_deterministic_and_idempotent(specs, tmp_path):
    again = build_procedural_set(tmp_path)
    for a, b in zip(specs, again):
        for f in FILES:
            assert (a.mesh_path.parent / f).read_bytes() == (b.mesh_path.parent / f).read_bytes()
    stamps = {p: p.stat().st_mtime_ns for s in again for p in s.mesh_path.parent.iterdir()}
    build_procedural_set(tmp_path)
    assert stamps == {p: p.stat().st_mtime_ns for s in again for p in s.mesh_path.parent.iterdir()}
    root = tmp_path / "procedural" / VERSION
    assert sorted(p.name for p in root.iterdir()) == sorted(s.name for s in specs)  # no temp


def test_incomplete_object_is_rebuilt(tmp_path):
    first = build_procedural_set(tmp_path)
    (first[0].mesh_path.parent / "texture_map.png").unlink()
    second = build_procedural_set(tmp_path)
    assert (second[0].mesh_path.parent / "texture_map.png").is_file()


def test_load_objects_procedural(tmp_path):
    specs = load_objects("procedural", cache_dir=tmp_path)
    assert specs[0].mesh_path.is_relative_to(tmp_path / "procedural" / VERSION)
