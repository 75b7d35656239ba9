"""Keypoints, model samples and the cached per-object table."""
import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from rede import keypoints as kp
from rede.core import bop
from tests.fixtures import bop as fixtures_bop


@pytest.fixture(scope="module")
def models_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("models_root")
    fixtures_bop.write_models(root)
    return root


def _surface_distance(points, mesh, n=50_000):
    dense = trimesh.sample.sample_surface(mesh, n, seed=123)[0]
    return cKDTree(dense).query(points)[0]


def test_fps_spreads_points_and_starts_far_from_centroid():
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(2000, 3)) * [3.0, 1.0, 0.5]
    sel = kp.farthest_point_sampling(pts, 8)
    assert sel.shape == (8, 3)
    # every chosen point is an input point
    assert cKDTree(pts).query(sel)[0].max() == 0
    far = pts[np.argmax(((pts - pts.mean(0)) ** 2).sum(1))]
    np.testing.assert_array_equal(sel[0], far)
    # the minimum pairwise distance beats that of random subsets
    def min_gap(p):
        d = np.linalg.norm(p[:, None] - p[None], axis=-1)
        return d[np.triu_indices(len(p), 1)].min()
    random_gaps = [min_gap(pts[rng.choice(len(pts), 8, replace=False)]) for _ in range(50)]
    assert min_gap(sel) > max(random_gaps)
    np.testing.assert_array_equal(sel, kp.farthest_point_sampling(pts, 8))


def test_fps_seed_breaks_ties_and_rejects_bad_k():
    corners = np.array(list(np.ndindex(2, 2, 2)), float)  # 8 equidistant corners
    firsts = {tuple(kp.farthest_point_sampling(corners, 1, seed=s)[0]) for s in range(20)}
    assert len(firsts) > 1
    assert kp.farthest_point_sampling(corners, 8, seed=3).shape == (8, 3)
    assert len({tuple(p) for p in kp.farthest_point_sampling(corners, 8, seed=3)}) == 8
    with pytest.raises(ValueError):
        kp.farthest_point_sampling(corners, 9)
    with pytest.raises(ValueError):
        kp.farthest_point_sampling(corners[:, :2], 2)


def test_sample_model_points_from_bop_ply_in_metres(models_root):
    ply = bop.load_ply(bop.model_path(models_root, fixtures_bop.CYL_ID))
    pts = kp.sample_model_points(ply, 3000, seed=1)
    mesh = fixtures_bop.object_meshes()[fixtures_bop.CYL_ID]
    assert pts.shape == (3000, 3)
    assert np.median(_surface_distance(pts, mesh)) < 1e-3  # metres, on the surface
    np.testing.assert_array_equal(pts, kp.sample_model_points(ply, 3000, seed=1))
    assert not np.allclose(pts, kp.sample_model_points(ply, 3000, seed=2))
    # area-weighted: the side of the cylinder holds 2 pi r h / (2 pi r h + 2 pi r^2) of the samples
    r, h = 0.025, 0.08
    side = (np.abs(pts[:, 2] - 0.0) > 1e-6) & (np.abs(pts[:, 2] - h) > 1e-6)
    assert side.mean() == pytest.approx(h / (h + r), abs=0.03)
    # vertices + faces in metres, and a point-cloud model
    same = kp.sample_model_points(mesh.vertices, 100, seed=0, faces=mesh.faces)
    assert np.abs(same).max() < 0.1
    cloud = kp.sample_model_points(mesh.vertices, 50, seed=0)
    assert cKDTree(mesh.vertices).query(cloud)[0].max() == 0


def test_model_keypoints_end_with_box_centre():
    mesh = fixtures_bop.object_meshes()[fixtures_bop.CYL_ID]
    pts = kp.sample_model_points(mesh, 4000, seed=0)
    k = kp.model_keypoints(pts, 8)
    assert k.shape == (9, 3)
    lo, hi = pts.min(0), pts.max(0)
    np.testing.assert_allclose(k[-1], (lo + hi) / 2)
    assert k[-1][2] == pytest.approx(0.04, abs=1e-3)   # the model origin is the base, not the centre
    assert _surface_distance(k[:8], mesh).max() < 2e-3


def test_object_table_is_cached_on_disk(models_root):
    kp._cached_object_info.cache_clear()
    table = kp.load_object_table(models_root, n_model_points=300)
    assert table.obj_ids == [1, 2] and [table.index_of(i) for i in (1, 2)] == [0, 1]
    box, cyl = table[1], table[2]
    assert box.model_points.shape == (300, 3) and box.model_points.dtype == np.float32
    assert box.keypoints.shape == (9, 3) and box.keypoints.dtype == np.float32
    assert not box.symmetric and cyl.symmetric
    assert cyl.sym_continuous == (((0.0, 0.0, 1.0), (0.0, 0.0, 0.0)),)
    assert box.diameter == pytest.approx(np.linalg.norm([0.06, 0.04, 0.09]), rel=1e-6)
    cache_files = sorted((models_root / "models" / ".rede_cache").glob("*.npz"))
    assert len(cache_files) == 2
    # a fresh process (empty in-memory cache) reads the disk cache instead of recomputing
    kp._cached_object_info.cache_clear()
    stamps = [f.stat().st_mtime_ns for f in cache_files]
    again = kp.load_object_table(models_root, n_model_points=300)
    assert [f.stat().st_mtime_ns for f in cache_files] == stamps
    np.testing.assert_array_equal(again[2].keypoints, cyl.keypoints)
    np.testing.assert_array_equal(again[1].model_points, box.model_points)
    assert again[2].symmetric and again[2].sym_continuous == cyl.sym_continuous
    # other parameters give other cache entries; filtering keeps the dense index compact
    only = kp.load_object_table(models_root, obj_ids=[2], n_model_points=100)
    assert only.obj_ids == [2] and only.index_of(2) == 0 and only[2].model_points.shape == (100, 3)
    assert len(list((models_root / "models" / ".rede_cache").glob("*.npz"))) == 3


def test_object_table_names_missing_models(models_root, tmp_path):
    with pytest.raises(bop.BOPFormatError, match="999"):
        kp.load_object_table(models_root, obj_ids=[999])
    (tmp_path / "models").mkdir()
    bop.save_json(tmp_path / "models" / "models_info.json", {5: {"diameter": 10.0}})
    with pytest.raises(bop.BOPFormatError, match="obj_000005.ply"):
        kp.load_object_table(tmp_path)


def _textured_square() -> dict:
    """A 10 cm square in z = 0 (mm) whose UV is (x, y) in [0, 1]."""
    return {"pts": np.array([[0, 0, 0], [100, 0, 0], [100, 100, 0], [0, 100, 0]], float),
            "faces": np.array([[0, 1, 2], [0, 2, 3]]),
            "texture_uv": np.array([[0, 0], [1, 0], [1, 1], [0, 1]], float)}


def test_texture_colors_at_reads_the_texel_under_each_point():
    ply = _textured_square()
    tex = np.array([[[255, 0, 0], [0, 255, 0]],          # row 0 is the top (v = 1): red, green
                    [[0, 0, 255], [255, 255, 0]]], np.uint8)   # bottom: blue, yellow
    pts = np.array([[0.02, 0.08, 0], [0.08, 0.08, 0], [0.02, 0.02, 0], [0.08, 0.02, 0]])
    faces = np.where(pts[:, 0] >= pts[:, 1], 0, 1)     # face 0 lies below the diagonal x = y
    got = kp.texture_colours_at(ply, tex, pts, faces)
    np.testing.assert_array_equal(got, [[255, 0, 0], [0, 255, 0], [0, 0, 255], [255, 255, 0]])
    no_uv = {k: v for k, v in ply.items() if k != "texture_uv"}
    assert kp.texture_colours_at(no_uv, tex, pts, faces) is None


def test_object_info_takes_surface_colours_from_the_texture():
    ply, entry = _textured_square(), {"diameter": 141.42}
    flat = np.zeros((4, 4, 3), np.uint8)
    flat[...] = (12, 34, 56)
    info = kp.compute_object_info(1, ply, entry, 100, texture=flat)
    assert info.surface_colours.shape == (len(info.surface_points), 3)
    assert (info.surface_colours == (12, 34, 56)).all()
    plain = kp.compute_object_info(1, ply, entry, 100)       # no texture, no vertex colours
    assert plain.surface_colours is None
    np.testing.assert_array_equal(plain.surface_points, info.surface_points)


def test_checkpoints_written_before_the_colour_rename_still_load():
    """Checkpoints from before 2026-12-17 store the colours under ``surface_colors``."""
    from rede.checkpoint import object_table_from_dict, object_table_to_dict
    ply, entry = _textured_square(), {"diameter": 141.42}
    tex = np.zeros((4, 4, 3), np.uint8)
    tex[...] = (12, 34, 56)
    table = kp.ObjectTable({1: kp.compute_object_info(1, ply, entry, 100, texture=tex)})
    data = object_table_to_dict(table)
    assert "surface_colours" in data[1]
    legacy = {1: {("surface_colors" if k == "surface_colours" else k): v
                  for k, v in data[1].items()}}
    back = object_table_from_dict(legacy)
    np.testing.assert_array_equal(back[1].surface_colours, table[1].surface_colours)
