"""End-to-end data generation: geometry of the written annotations, determinism, crash safety,
bad input."""
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from rede.core import bop

SMALL = ["--width", "320", "--height", "240", "--views", "2", "--objects-per-scene", "3", "4",
         "--quiet"]


def rede(*args, check=True, env=None, **kw):
    """Run the rede CLI in a subprocess (as a user would); returns the CompletedProcess."""
    e = dict(os.environ, PYOPENGL_PLATFORM="egl", **(env or {}))
    proc = subprocess.run([sys.executable, "-m", "rede.cli", *map(str, args)], env=e,
                          capture_output=True, text=True, **kw)
    if check and proc.returncode != 0:
        raise AssertionError(f"rede {' '.join(map(str, args))} failed:\n{proc.stderr[-3000:]}")
    return proc


def _json(path):
    return json.loads(Path(path).read_text())


def _backproject(depth, K, mask):
    v, u = np.nonzero(mask & (depth > 0))
    z = depth[v, u]
    return np.stack([(u - K[0, 2]) * z / K[0, 0], (v - K[1, 2]) * z / K[1, 1], z], 1)


@pytest.fixture(scope="module")
def ycb_set(tmp_path_factory, ycb_dir, cache_dir):
    """A small clean-depth YCB data set (noise off) in the mesh frame."""
    out = tmp_path_factory.mktemp("ycb_set")
    rede("datagen", "--objects", ycb_dir, "--select", "003_cracker_box", "005_tomato_soup_can",
         "006_mustard_bottle", "025_mug", "011_banana", "--out", out, "--split", "train",
         "--scenes", "2", "--views", "2", "--seed", "3", "--workers", "1", "--no-noise",
         "--objects-per-scene", "4", "5", "--quiet")
    return out


def test_coco_annotations_decode_to_the_visible_masks(ycb_set):
    from rede.core.coco import rle_decode
    for scene in sorted((ycb_set / "train").iterdir()):
        coco = _json(scene / "scene_gt_coco.json")
        gt, info = _json(scene / "scene_gt.json"), _json(scene / "scene_gt_info.json")
        cats = {c["id"] for c in coco["categories"]}       # the five selected objects' ids
        assert len(cats) == 5 and {a["category_id"] for a in coco["annotations"]} <= cats
        images = {im["id"]: im for im in coco["images"]}
        assert sorted(images) == sorted(int(k) for k in gt)
        anns = {}
        for a in coco["annotations"]:
            anns.setdefault(a["image_id"], []).append(a)
        assert len({a["id"] for a in coco["annotations"]}) == len(coco["annotations"])
        for im_id, insts in gt.items():
            im = images[int(im_id)]
            assert (scene / im["file_name"]).is_file()
            mine = anns.get(int(im_id), [])
            assert len(mine) == len(insts)
            for gt_id, (inst, a) in enumerate(zip(insts, mine)):
                assert isinstance(a["segmentation"]["counts"], str)     # compressed RLE
                mask = rle_decode(a["segmentation"])
                ref = cv2.imread(str(scene / "mask_visib" / f"{int(im_id):06d}_{gt_id:06d}.png"),
                                 cv2.IMREAD_UNCHANGED) > 0
                assert mask.shape == (im["height"], im["width"]) == ref.shape
                assert np.array_equal(mask, ref)
                assert a["category_id"] == inst["obj_id"] and a["area"] == ref.sum()
                if ref.any():
                    ys, xs = np.nonzero(ref)
                    assert a["bbox"] == [xs.min(), ys.min(), xs.max() - xs.min() + 1,
                                         ys.max() - ys.min() + 1]
                visib = info[im_id][gt_id]["visib_fract"]
                assert a["ignore"] == (visib < 0.1) and a["iscrowd"] == 0


def test_uncompressed_rle_without_pycocotools(monkeypatch, caplog):
    import builtins

    from rede.core import coco
    real_import = builtins.__import__

    def no_pycocotools(name, *args, **kw):
        if name.startswith("pycocotools"):
            raise ImportError(name)
        return real_import(name, *args, **kw)
    rng = np.random.default_rng(0)
    masks = [rng.random((7, 9)) > 0.5, np.zeros((4, 5), bool), np.ones((3, 2), bool)]
    compressed = [coco.rle_encode(m) for m in masks]
    monkeypatch.setattr(builtins, "__import__", no_pycocotools)
    monkeypatch.setattr(coco, "_NOTED", False)
    with caplog.at_level("WARNING"):
        plain = [coco.rle_encode(m) for m in masks]
    assert "pycocotools is not installed" in caplog.text
    monkeypatch.setattr(builtins, "__import__", real_import)
    for m, p, c in zip(masks, plain, compressed):
        assert isinstance(p["counts"], list) and sum(p["counts"]) == m.size
        assert np.array_equal(coco.rle_decode(p), m) and np.array_equal(coco.rle_decode(c), m)
        from pycocotools import mask as mask_utils  # the COCO API reads ours too
        obj = mask_utils.frPyObjects(p, *p["size"])
        assert np.array_equal(mask_utils.decode(obj).astype(bool), m)


def test_depth_agrees_with_models_and_poses(ycb_set):
    """Back-projected mask_visib depth lies on the posed model surface (median < 2 mm)."""
    import trimesh
    from scipy.spatial import cKDTree

    cam = bop.load_camera(ycb_set)
    assert (cam["width"], cam["height"]) == (640, 480)
    info = bop.load_models_info(ycb_set)
    checked = 0
    for sid in bop.list_scenes(ycb_set, "train"):
        scene = bop.load_scene(ycb_set, "train", sid)
        for im_id, gts in scene["gt"].items():
            c = scene["camera"][im_id]
            depth = bop.load_depth(bop.image_path(scene["dir"], "depth", im_id), c["depth_scale"])
            for gt_id, g in enumerate(gts):
                assert g.visib_fract == pytest.approx(g.px_count_visib / max(g.px_count_all, 1))
                if g.px_count_visib < 200:
                    continue
                mask = bop.load_mask(bop.image_path(scene["dir"], "mask_visib", im_id, gt_id))
                assert mask.sum() == g.px_count_visib
                pts = _backproject(depth, c["K"], mask)
                model = bop.load_ply(bop.model_path(ycb_set, g.obj_id))
                mesh = trimesh.Trimesh(model["pts"] / 1000.0, model["faces"], process=False)
                surf = trimesh.sample.sample_surface(mesh, 60000, seed=0)[0]
                surf = surf @ g.T_cam_model[:3, :3].T + g.T_cam_model[:3, 3]
                d, _ = cKDTree(surf).query(pts)
                assert np.median(d) < 0.002, (sid, im_id, g.obj_id, np.median(d))
                assert g.obj_id in info
                checked += 1
    assert checked >= 4


def test_silhouette_matches_mask_for_unoccluded_objects(ycb_set):
    """Projecting the written model with its pose reproduces the mask (IoU > 0.9)."""
    checked = 0
    for sid in bop.list_scenes(ycb_set, "train"):
        scene = bop.load_scene(ycb_set, "train", sid)
        for im_id, gts in scene["gt"].items():
            K = scene["camera"][im_id]["K"]
            for gt_id, g in enumerate(gts):
                mask = bop.load_mask(bop.image_path(scene["dir"], "mask", im_id, gt_id))
                model = bop.load_ply(bop.model_path(ycb_set, g.obj_id))
                p = model["pts"] / 1000.0 @ g.T_cam_model[:3, :3].T + g.T_cam_model[:3, 3]
                uv = p[:, :2] / p[:, 2:] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
                sil = np.zeros(mask.shape, np.uint8)
                for tri in np.round(uv[model["faces"]] * 16).astype(np.int32):
                    cv2.fillConvexPoly(sil, tri, 1, shift=4)  # union of the triangles
                sil = sil.astype(bool)
                iou = (sil & mask).sum() / max((sil | mask).sum(), 1)
                assert iou > 0.9, (sid, im_id, g.obj_id, iou)
                if g.visib_fract > 0.999:
                    visib = bop.load_mask(bop.image_path(scene["dir"], "mask_visib", im_id, gt_id))
                    iou_v = (sil & visib).sum() / max((sil | visib).sum(), 1)
                    assert iou_v > 0.9
                checked += 1
    assert checked >= 8


def test_models_carry_the_source_textures(ycb_set, ycb_dir):
    """The written PLY names its texture PNG, and the PNG holds the YCB texture's pixels."""
    import imageio.v3 as iio
    from PIL import Image

    objs = json.loads((Path(ycb_dir) / "objects.json").read_text())
    for name in ("003_cracker_box", "025_mug"):
        obj_id = objs[name]["ycbv_obj_id"]
        ply = bop.load_ply(bop.model_path(ycb_set, obj_id))
        assert ply["texture_file"] == f"obj_{obj_id:06d}.png"
        written = iio.imread(ycb_set / "models" / ply["texture_file"])
        source = np.asarray(Image.open(Path(ycb_dir) / name / "google_16k" / "texture_map.jpg").convert("RGB"))
        np.testing.assert_array_equal(written, source)


def test_ycbv_frame_poses_refer_to_ycbv_models(tmp_path, ycb_dir, cache_dir):
    """--model-frame ycbv: the written model posed by the written pose is the same world surface."""
    args = ["--objects", ycb_dir, "--select", "003_cracker_box", "036_wood_block", "--scenes", "1",
            "--seed", "5", "--workers", "1", "--objects-per-scene", "2", "2", "--views", "1",
            "--width", "160", "--height", "120", "--quiet", "--no-noise"]
    rede("datagen", "--out", tmp_path / "g", *args)
    rede("datagen", "--out", tmp_path / "y", "--model-frame", "ycbv", *args)
    objs = json.loads((Path(ycb_dir) / "objects.json").read_text())
    T_by_id = {o["ycbv_obj_id"]: np.array(o["T_g16k_to_ycbv"]).reshape(4, 4) for o in objs.values()}
    g = bop.load_scene(tmp_path / "g", "train", 0)["gt"][0]
    y = bop.load_scene(tmp_path / "y", "train", 0)["gt"][0]
    for a, b in zip(g, y):
        assert a.obj_id == b.obj_id
        np.testing.assert_allclose(b.T_cam_model @ T_by_id[a.obj_id], a.T_cam_model, atol=1e-5)
        mg = bop.load_ply(bop.model_path(tmp_path / "g", a.obj_id))["pts"] / 1000
        my = bop.load_ply(bop.model_path(tmp_path / "y", a.obj_id))["pts"] / 1000
        T = T_by_id[a.obj_id]
        np.testing.assert_allclose(mg @ T[:3, :3].T + T[:3, 3], my, atol=1e-5)


def _annotations(root, split="train"):
    out = {}
    for sid in bop.list_scenes(root, split):
        d = bop.scene_dir(root, split, sid)
        out[sid] = ((d / "scene_gt.json").read_text(), (d / "scene_camera.json").read_text())
    return out


def test_same_annotations_whatever_the_number_of_workers(tmp_path, cache_dir):
    base = ["--objects", "procedural", "--scenes", "3", "--seed", "11", *SMALL]
    rede("datagen", "--out", tmp_path / "w1", "--workers", "1", *base)
    rede("datagen", "--out", tmp_path / "w2", "--workers", "2", *base)
    a, b = _annotations(tmp_path / "w1"), _annotations(tmp_path / "w2")
    assert sorted(a) == [0, 1, 2] and a == b
    other = ["--objects", "procedural", "--scenes", "1", "--seed", "12", *SMALL]
    rede("datagen", "--out", tmp_path / "s12", "--workers", "1", *other)
    assert _annotations(tmp_path / "s12")[0] != a[0]


def _start_datagen(out, args) -> subprocess.Popen:
    """``rede datagen --out OUT ARGS`` in the background (output discarded)."""
    e = dict(os.environ, PYOPENGL_PLATFORM="egl")
    return subprocess.Popen([sys.executable, "-m", "rede.cli", "datagen", "--out", str(out),
                             *map(str, args)], env=e, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)


def test_resume_after_sigkill(tmp_path, cache_dir):
    args = ["--objects", "procedural", "--scenes", "4", "--seed", "7", "--workers", "1", *SMALL]
    out = tmp_path / "killed"
    proc = _start_datagen(out, args)
    deadline = time.time() + 240
    while time.time() < deadline and proc.poll() is None:
        if (out / "train").is_dir() and len(bop.list_scenes(out, "train")) >= 1:
            break
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    made = bop.list_scenes(out, "train")
    assert 1 <= len(made) < 4, "the kill should land mid-run"
    # every scene that carries a final name is complete
    for sid in made:
        d = bop.scene_dir(out, "train", sid)
        n_frames = len(json.loads((d / "scene_gt.json").read_text()))
        assert n_frames == 2 and len(list((d / "rgb").iterdir())) == 2
    refused = rede("datagen", "--out", out, *args, check=False)
    assert refused.returncode == 2 and "--resume" in refused.stderr
    rede("datagen", "--out", out, "--resume", *args)
    assert not [p for p in (out / "train").iterdir() if p.name.startswith(".tmp")]
    rede("datagen", "--out", tmp_path / "clean", *args)
    assert _annotations(out) == _annotations(tmp_path / "clean")


def _one_error_line(proc):
    lines = [ln for ln in proc.stderr.strip().splitlines() if ln.strip()]
    assert proc.returncode == 2, proc.stderr[-2000:]
    assert len(lines) == 1 and lines[0].startswith("rede datagen: error:"), proc.stderr[-2000:]
    return lines[0]


def _no_scenes(out):
    split = Path(out) / "train"
    return not split.exists() or not [p for p in split.iterdir() if p.name.isdigit()]


def test_bad_inputs_give_one_clear_line(tmp_path, cache_dir):
    out = tmp_path / "out"
    empty = tmp_path / "empty"
    empty.mkdir()
    line = _one_error_line(rede("datagen", "--objects", empty, "--out", out, check=False))
    assert str(empty) in line and _no_scenes(out)

    ycbish = tmp_path / "ycbish" / "001_thing" / "google_16k"
    ycbish.mkdir(parents=True)
    (ycbish / "textured.mtl").write_text("newmtl m\nmap_Kd texture_map.jpg\n")
    line = _one_error_line(rede("datagen", "--objects", tmp_path / "ycbish", "--out", out, check=False))
    assert "textured.obj" in line and _no_scenes(out)

    import trimesh
    trimesh.creation.box((0.05, 0.05, 0.05)).export(ycbish / "textured.obj")
    (ycbish / "textured.mtl").unlink()
    line = _one_error_line(rede("datagen", "--objects", tmp_path / "ycbish", "--out", out, check=False))
    assert "textur" in line.lower() and _no_scenes(out)

    for bad in (["--objects-per-scene", "5", "2"], ["--scenes", "0"], ["--views", "-1"]):
        line = _one_error_line(rede("datagen", "--objects", "procedural", "--out", out, *bad,
                                    check=False))
        assert _no_scenes(out), bad

    if os.geteuid() != 0:  # root can write anywhere: make the folder unwritable another way
        ro = tmp_path / "ro"
        ro.mkdir()
        ro.chmod(0o500)
        target = ro / "out"
    else:
        blocker = tmp_path / "blocker"
        blocker.write_text("a file, not a folder")
        target = blocker / "out"
    line = _one_error_line(rede("datagen", "--objects", "procedural", "--out", target, "--scenes",
                                "1", check=False))
    assert str(target.parent) in line or "writable" in line


@pytest.mark.ray
def test_ray_backend_matches_local(tmp_path, cache_dir):
    pytest.importorskip("ray")
    base = ["--objects", "procedural", "--scenes", "2", "--seed", "21", *SMALL]
    rede("datagen", "--out", tmp_path / "local", "--workers", "1", *base)
    rede("datagen", "--out", tmp_path / "ray", "--workers", "2", "--backend", "ray", *base,
         timeout=600)
    assert _annotations(tmp_path / "local") == _annotations(tmp_path / "ray")


def test_inspect_writes_a_sheet_per_scene(tmp_path, cache_dir):
    out = tmp_path / "ds"
    rede("datagen", "--objects", "procedural", "--out", out, "--scenes", "2", "--seed", "1",
         "--workers", "1", *SMALL)
    rede("inspect", out, "--split", "train")
    sheets = sorted((out / "inspect" / "train").glob("scene_*.png"))
    assert [p.name for p in sheets] == ["scene_000000.png", "scene_000001.png"]
    img = cv2.imread(str(sheets[0]))
    assert img.shape[0] >= 2 * 200 and img.shape[1] > 320 * 2  # 2 rows: rgb | depth | bars
    assert img.std() > 10  # not blank


def test_scene_size_predicts_the_object_count(cache_dir):
    """The scheduler's cost estimate is the object count of the scene's first drop."""
    from datagen.generate import DatagenConfig, plan_scene, scene_size
    from datagen.runner import resolve_objects

    cfg = DatagenConfig(objects="procedural", views=1)
    cfg.scene.objects_per_scene = (2, 5)
    objects = resolve_objects(cfg)
    sizes, checked = [], 0
    for i in range(6):
        state, _ = plan_scene(objects, cfg, i)
        if state.attempts == 1:            # a redrawn scene draws its count again
            assert len(state.objects) == scene_size(objects, cfg, i)
            checked += 1
        sizes.append(scene_size(objects, cfg, i))
    assert checked >= 3 and len(set(sizes)) > 1 and all(2 <= n <= 5 for n in sizes)


def _children(pid: int) -> list[int]:
    """PIDs whose parent is ``pid`` (Linux /proc)."""
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            out.append(int(stat.parent.name))
    return out


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


@pytest.mark.skipif(not Path("/proc/self/stat").is_file(), reason="needs Linux /proc")
def test_workers_stop_when_the_run_is_killed(tmp_path, cache_dir):
    args = ["--objects", "procedural", "--scenes", "12", "--seed", "7", "--workers", "2", *SMALL]
    out = tmp_path / "killed"
    proc = _start_datagen(out, args)
    deadline = time.time() + 240
    workers = []
    while time.time() < deadline and proc.poll() is None:
        workers = [c for c in _children(proc.pid)
                   if "spawn" in Path(f"/proc/{c}/cmdline").read_bytes().decode(errors="replace")]
        if len(workers) >= 2 and (out / "train").is_dir() and bop.list_scenes(out, "train"):
            break
        time.sleep(0.05)
    assert len(workers) >= 2, "the pool should have started"
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    deadline = time.time() + 20
    while time.time() < deadline and any(_alive(w) for w in workers):
        time.sleep(0.1)
    assert not any(_alive(w) for w in workers), "workers outlived the killed run"
    made = len(bop.list_scenes(out, "train"))
    time.sleep(2)
    assert len(bop.list_scenes(out, "train")) == made < 12        # nothing written after


def test_a_second_run_on_a_folder_in_use_is_refused(tmp_path, cache_dir):
    args = ["--objects", "procedural", "--scenes", "6", "--seed", "7", "--workers", "1", *SMALL]
    out = tmp_path / "busy"
    proc = _start_datagen(out, args)
    try:
        deadline = time.time() + 120
        while time.time() < deadline and not (out / ".datagen.lock").is_file():
            time.sleep(0.05)
        assert (out / ".datagen.lock").is_file()
        second = rede("datagen", "--out", out, "--resume", *args, check=False)
        lines = second.stderr.strip().splitlines()
        assert second.returncode == 2 and len(lines) == 1
        assert f"PID {proc.pid}" in lines[0] and "another rede datagen" in lines[0]
    finally:
        proc.kill()
        proc.wait()
    # the holder is gone: its lock is stale, and a new run takes the folder over
    rede("datagen", "--out", out, "--resume", *args)
    assert len(bop.list_scenes(out, "train")) == 6 and not (out / ".datagen.lock").exists()
