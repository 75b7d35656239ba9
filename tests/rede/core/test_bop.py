"""The BOP writer and reader agree with each other and with the BOP format's conventions."""
import json

import numpy as np
import pytest

from rede.core import bop


def _frame(rng, H=48, W=64, n=2):
    rgb = rng.integers(0, 255, (H, W, 3), dtype=np.uint8)
    depth = rng.uniform(0.5, 1.5, (H, W)).astype(np.float32)
    depth[:5] = 0.0
    amodal = np.zeros((n, H, W), bool)
    amodal[0, 10:30, 10:40] = True
    amodal[1, 20:40, 30:60] = True
    visib = amodal.copy()
    visib[0, 20:30, 30:40] = False  # object 1 occludes object 0
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, 3] = [[0.1, -0.05, 0.8], [0.0, 0.02, 0.9]]
    return rgb, depth, amodal, visib, T


def test_scene_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    K = np.array([[500.0, 0, 32], [0, 500.0, 24], [0, 0, 1]])
    rgb, depth, amodal, visib, T = _frame(rng)
    T_cw = np.eye(4)
    T_cw[:3, 3] = [0.01, 0.02, 0.03]
    with bop.SceneWriter(tmp_path, "train", 3, rgb_format="png") as w:
        w.add_frame(0, rgb, depth, K, T_cw, [5, 7], T, amodal, visib)
        w.add_frame(1, rgb, depth, K, None, [5, 7], T, amodal, visib)
    assert bop.list_scenes(tmp_path, "train") == [3]
    scene = bop.load_scene(tmp_path, "train", 3)
    assert sorted(scene["gt"]) == [0, 1]
    a0, a1 = scene["gt"][0]
    assert (a0.obj_id, a1.obj_id) == (5, 7)
    np.testing.assert_allclose(a0.T_cam_model, T[0], atol=1e-9)
    assert a0.bbox_obj == [10, 10, 30, 20] and a0.px_count_all == 600
    assert a0.px_count_visib == 500 and a0.visib_fract == pytest.approx(500 / 600)
    valid = depth > 0
    assert a0.px_count_valid == int((amodal[0] & valid).sum())
    cam = scene["camera"][0]
    np.testing.assert_allclose(cam["K"], K)
    np.testing.assert_allclose(cam["T_cam_world"], T_cw, atol=1e-9)
    assert scene["camera"][1]["T_cam_world"] is None
    sdir = scene["dir"]
    np.testing.assert_array_equal(bop.load_rgb(bop.image_path(sdir, "rgb", 0)), rgb)
    d = bop.load_depth(bop.image_path(sdir, "depth", 0), cam["depth_scale"])
    assert np.abs(d - depth).max() < 1e-4 + 1e-7  # 0.1 mm quantisation
    np.testing.assert_array_equal(bop.load_mask(bop.image_path(sdir, "mask_visib", 0, 0)), visib[0])
    raw = json.loads((sdir / "scene_gt.json").read_text())
    assert raw["0"][0]["cam_t_m2c"] == pytest.approx([100.0, -50.0, 800.0])  # millimetres


def test_failed_scene_leaves_no_final_folder(tmp_path):
    rng = np.random.default_rng(1)
    rgb, depth, amodal, visib, T = _frame(rng)
    with pytest.raises(RuntimeError):
        with bop.SceneWriter(tmp_path, "train", 0) as w:
            w.add_frame(0, rgb, depth, np.eye(3), None, [1, 2], T, amodal, visib)
            raise RuntimeError("killed")
    assert not (tmp_path / "train" / "000000").exists()
    assert bop.list_scenes(tmp_path, "train") == []


def test_partial_scene_removed_and_ignored(tmp_path):
    rng = np.random.default_rng(2)
    rgb, depth, amodal, visib, T = _frame(rng)
    w = bop.SceneWriter(tmp_path, "train", 4)
    w.add_frame(0, rgb, depth, np.eye(3), None, [1, 2], T, amodal, visib)  # never committed
    assert bop.list_scenes(tmp_path, "train") == []
    removed = bop.remove_partial_scenes(tmp_path, "train")
    assert removed and not any((tmp_path / "train").iterdir())


def test_ply_round_trip_and_model_info(tmp_path):
    import trimesh
    box = trimesh.creation.box((40.0, 60.0, 80.0))
    colors = np.tile(np.array([[10, 200, 30]], np.uint8), (len(box.vertices), 1))
    uv = np.random.default_rng(0).uniform(0, 1, (len(box.vertices), 2))
    p = tmp_path / "obj_000001.ply"
    bop.save_ply(p, box.vertices, box.faces, box.vertex_normals, colors, uv, "obj_000001.png")
    m = bop.load_ply(p)
    np.testing.assert_allclose(m["pts"], box.vertices, atol=1e-4)
    np.testing.assert_array_equal(m["faces"], box.faces)
    np.testing.assert_array_equal(m["colors"], colors)
    np.testing.assert_allclose(m["texture_uv"], uv, atol=1e-6)
    assert m["texture_file"] == "obj_000001.png"
    info = bop.model_info(m["pts"])
    assert info["diameter"] == pytest.approx(np.sqrt(40**2 + 60**2 + 80**2), rel=1e-6)
    assert (info["size_x"], info["size_y"], info["size_z"]) == pytest.approx((40, 60, 80))
    assert info["min_x"] == pytest.approx(-20)


def test_ascii_ply_and_errors(tmp_path):
    p = tmp_path / "a.ply"
    p.write_text("ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
                 "property float z\nelement face 1\nproperty list uchar int vertex_indices\n"
                 "end_header\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n")
    m = bop.load_ply(p)
    assert m["pts"].shape == (3, 3) and m["faces"].tolist() == [[0, 1, 2]]
    bad = tmp_path / "bad.ply"
    bad.write_text("not a ply")
    with pytest.raises(bop.BOPFormatError, match="bad.ply"):
        bop.load_ply(bad)
    with pytest.raises(bop.BOPFormatError, match="missing"):
        bop.load_ply(tmp_path / "none.ply")
    (tmp_path / "broken.json").write_text("{")
    with pytest.raises(bop.BOPFormatError, match="broken.json"):
        bop.load_json(tmp_path / "broken.json")


def test_mask_bbox_empty():
    assert bop.mask_bbox(np.zeros((4, 4), bool)) == [-1, -1, -1, -1]


def test_depth_to_png_rounds_clips_and_zeroes_invalid():
    d = np.array([[0.0, 0.00004, 0.00005, 1.23456], [np.nan, np.inf, -np.inf, -0.5], [6.5535, 7.0, 1e-9, 0.1]],
                 np.float32)
    out = bop.depth_to_png(d, depth_scale=0.1)            # 0.1 mm steps
    assert out.dtype == np.uint16
    assert out.tolist() == [[0, 0, 0, 12346], [0, 0, 0, 0], [65535, 65535, 0, 1000]]


def test_gt_info_counts_match_full_frame_counts(tmp_path):
    """Counts are taken inside each mask's box; they must equal counts over the whole frame,
    also when the visible mask is not inside the amodal one and for empty masks."""
    rng = np.random.default_rng(3)
    H, W, n = 40, 50, 4
    amodal = rng.random((n, H, W)) < 0.05
    visib = rng.random((n, H, W)) < 0.03
    amodal[2] = False                                    # empty amodal, non-empty visible
    visib[3] = False
    depth = rng.uniform(0.5, 1.0, (H, W)).astype(np.float32)
    depth[rng.random((H, W)) < 0.3] = 0.0
    rgb = np.zeros((H, W, 3), np.uint8)
    with bop.SceneWriter(tmp_path, "train", 0) as w:
        w.add_frame(0, rgb, depth, np.eye(3), None, list(range(1, n + 1)), np.tile(np.eye(4), (n, 1, 1)),
                    amodal, visib)
    infos = bop.load_json(tmp_path / "train" / "000000" / "scene_gt_info.json")[0]
    valid = bop.depth_to_png(depth) > 0
    for i, info in enumerate(infos):
        assert info["px_count_all"] == int(amodal[i].sum())
        assert info["px_count_visib"] == int(visib[i].sum())
        assert info["px_count_valid"] == int((amodal[i] & valid).sum())
        assert info["bbox_obj"] == bop.mask_bbox(amodal[i]) and info["bbox_visib"] == bop.mask_bbox(visib[i])
