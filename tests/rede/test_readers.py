"""Real-data readers: YCB-Video's native layout and BOP test targets, on frames of our own
generator converted to those formats, and ``rede eval --format ycbv|bop --targets``."""
import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import scipy.io
import torch
from scipy.spatial import cKDTree

from rede import ycbv
from rede.bop_targets import (
    BOPTargetSource,
    load_targets,
    targets_of_split,
    write_targets,
)
from rede.checkpoint import save_checkpoint
from rede.cli import main
from rede.core import bop
from rede.core.config import to_dict
from rede.data import DataConfig, DataError, PoseDataset
from rede.keypoints import load_object_table
from rede.network import REDENet
from tests import REPO
from tests.fixtures import rede as fixtures_rede

SPLIT = "test"
SELECT = ("003_cracker_box", "005_tomato_soup_can")   # YCB-Video ids 2 and 4
FIRST_SCENE = 48                                      # YCB-Video's test scenes are 48-59
CFG = DataConfig(num_points=128, crop_size=32, min_valid_points=20)


@pytest.fixture(scope="module")
def generated(ycb_dir, cache_dir, tmp_path_factory):
    """One generated scene (2 views, cracker box + soup can) in the google_16k mesh frame."""
    out = tmp_path_factory.mktemp("gen")
    subprocess.run([sys.executable, "-m", "rede.cli", "datagen", "--objects", str(ycb_dir),
                    "--select", *SELECT, "--out", str(out), "--split", SPLIT, "--scenes", "1",
                    "--views", "2", "--workers", "1", "--width", "320", "--height", "240",
                    "--no-noise", "--objects-per-scene", "2", "2", "--rgb-format", "png",
                    "--quiet"], cwd=REPO, check=True, capture_output=True, timeout=300)
    return out


def _transforms(ycb_dir) -> dict[int, np.ndarray]:
    """YCB-Video id -> T_g16k_to_ycbv (4, 4)."""
    meta = json.loads((Path(ycb_dir) / "objects.json").read_text())
    return {e["ycbv_obj_id"]: np.asarray(e["T_g16k_to_ycbv"], float).reshape(4, 4)
            for e in meta.values()}


def _bop_frames(root):
    """(scene_id, im_id) -> (scene dict, annotations) of the generated split."""
    out = {}
    for sid in bop.list_scenes(root, SPLIT):
        scene = bop.load_scene(root, SPLIT, sid)
        for im_id, anns in scene["gt"].items():
            out[sid, im_id] = (scene, anns)
    return out


@pytest.fixture(scope="module")
def ycbv_root(generated, ycb_dir, tmp_path_factory):
    """The generated frames written in YCB-Video's layout: color / depth / label PNGs and
    meta.mat with the poses moved into the YCB-Video model frame, T_cam_ycbv = T_cam_g16k
    inv(T_g16k_to_ycbv); keyframe.txt, classes.txt and points.xyz models."""
    root = tmp_path_factory.mktemp("ycbv")
    T = _transforms(ycb_dir)
    names = []
    for (sid, im_id), (scene, anns) in sorted(_bop_frames(generated).items()):
        cam = scene["camera"][im_id]
        assert cam["depth_scale"] == pytest.approx(0.1)   # 0.1 mm steps = 1 / 10000 m
        name = f"{FIRST_SCENE + sid:04d}/{im_id + 1:06d}"
        prefix = root / "data" / name
        prefix.parent.mkdir(parents=True, exist_ok=True)
        sdir = scene["dir"]
        rgb = bop.load_rgb(bop.image_path(sdir, "rgb", im_id))
        cv2.imwrite(f"{prefix}-color.png", rgb[:, :, ::-1])
        depth = cv2.imread(str(bop.image_path(sdir, "depth", im_id)), cv2.IMREAD_UNCHANGED)
        cv2.imwrite(f"{prefix}-depth.png", depth)
        label = np.zeros(depth.shape, np.uint8)
        for g, a in enumerate(anns):
            label[bop.load_mask(bop.image_path(sdir, "mask_visib", im_id, g))] = a.obj_id
        cv2.imwrite(f"{prefix}-label.png", label)
        poses = np.stack([(a.T_cam_model @ np.linalg.inv(T[a.obj_id]))[:3] for a in anns], -1)
        scipy.io.savemat(f"{prefix}-meta.mat", {
            "poses": poses, "intrinsic_matrix": cam["K"], "factor_depth": np.array([[10000.0]]),
            "cls_indexes": np.array([[a.obj_id] for a in anns], np.float64)})
        names.append(name)
    (root / "image_sets").mkdir()
    (root / "image_sets" / "keyframe.txt").write_text("\n".join(names) + "\n")
    meta = json.loads((Path(ycb_dir) / "objects.json").read_text())
    order = sorted(meta, key=lambda k: meta[k]["ycbv_obj_id"])
    (root / "image_sets" / "classes.txt").write_text("\n".join(order) + "\n")
    import trimesh
    for name in SELECT:                     # YCB-Video's points.xyz: metres, YCB-Video frame
        mesh = trimesh.load(Path(ycb_dir) / name / "google_16k" / "textured.obj", force="mesh",
                            skip_materials=True)
        pts, _ = trimesh.sample.sample_surface(mesh, 30_000, seed=1)
        M = T[meta[name]["ycbv_obj_id"]]
        (root / "models" / name).mkdir(parents=True)
        np.savetxt(root / "models" / name / "points.xyz", pts @ M[:3, :3].T + M[:3, 3],
                   fmt="%.6f")
    return root


# --------------------------------------------------------------------------- YCB-Video
def test_ycbv_reader_recovers_poses_masks_and_depth(generated, ycbv_root, ycb_dir):
    T = _transforms(ycb_dir)
    frames = _bop_frames(generated)
    source = ycbv.YCBVFrameSource(ycbv_root)              # image_sets/keyframe.txt
    assert len(source) == sum(len(a) for _, a in frames.values()) == 4
    for i in range(len(source)):
        f = source.load(i)
        scene_id, im_id, gt_id = f.frame
        scene, anns = frames[scene_id - FIRST_SCENE, im_id - 1]
        a, sdir = anns[gt_id], scene["dir"]
        assert f.obj_id == a.obj_id == source.obj_id(i) and f.obj_id in (2, 4)
        np.testing.assert_allclose(f.T_cam_model, a.T_cam_model @ np.linalg.inv(T[a.obj_id]),
                                   atol=1e-12)
        # the YCB-Video frame is centimetres away from the mesh frame
        assert np.linalg.norm(f.T_cam_model[:3, 3] - a.T_cam_model[:3, 3]) > 0.02
        mask = bop.load_mask(bop.image_path(sdir, "mask_visib", im_id - 1, gt_id))
        assert mask.sum() > 1000 and np.array_equal(f.mask, mask)
        depth = bop.load_depth(bop.image_path(sdir, "depth", im_id - 1), 0.1)
        np.testing.assert_allclose(f.depth, depth, atol=1e-6)
        np.testing.assert_array_equal(f.rgb, bop.load_rgb(bop.image_path(sdir, "rgb", im_id - 1)))
        np.testing.assert_allclose(f.K, scene["camera"][im_id - 1]["K"])
    assert {tuple(r[:2]) for r in source.refs} == {(48, 1), (48, 2)}


@pytest.fixture(scope="module")
def tables(generated, ycbv_root, ycb_dir):
    """Dense model tables: YCB-Video frame from the google_16k meshes + objects.json, from
    points.xyz, and the generator's own (mesh-frame) BOP models."""
    n = 20_000
    return {"g16k": ycbv.load_ycbv_models(ycb_dir, (2, 4), n),
            "xyz": ycbv.load_ycbv_models(ycbv_root / "models", None, n,
                                         classes=ycbv_root / "image_sets" / "classes.txt"),
            "mesh": load_object_table(generated, None, n)}


def test_samples_lie_on_the_ycbv_frame_models(ycbv_root, tables):
    g16k, xyz, mesh = tables["g16k"], tables["xyz"], tables["mesh"]
    assert g16k.obj_ids == xyz.obj_ids == mesh.obj_ids == [2, 4]
    assert not any(g16k[i].symmetric or xyz[i].symmetric for i in (2, 4))
    for i in (2, 4):
        assert g16k[i].diameter == pytest.approx(mesh[i].diameter, rel=0.01)
        assert xyz[i].diameter == pytest.approx(mesh[i].diameter, rel=0.02)
    offsets = ycbv.frame_offsets(g16k, xyz)
    assert max(offsets.values()) < 0.003
    assert min(ycbv.frame_offsets(g16k, mesh).values()) > 0.02
    source = ycbv.YCBVFrameSource(ycbv_root)
    for name, table in (("g16k", g16k), ("xyz", xyz)):
        ds = PoseDataset(source, table, dataclasses.replace(CFG, n_model_points=20_000))
        trees = {i: cKDTree(table[i].model_points) for i in table}
        far = cKDTree(mesh[2].model_points)
        for j in range(len(ds)):
            item = ds[j]
            R, t = item["R"].double(), item["t"].double()
            local = ((item["points"].double() - t) @ R).numpy()     # R^T (p - t)
            d, _ = trees[int(item["obj_id"])].query(local)
            assert np.median(d) < 2e-3, (name, j, np.median(d))
            if int(item["obj_id"]) == 2:        # not on the mesh-frame model
                assert np.median(far.query(local)[0]) > 1e-2


def test_frame_lists_globs_and_errors(ycbv_root):
    root = ycbv_root
    every = ycbv.resolve_frames(root)
    assert every == ycbv.resolve_frames(root, "keyframe") \
        == ycbv.resolve_frames(root, root / "image_sets" / "keyframe.txt") \
        == ycbv.resolve_frames(root, "data/0048/*-color.png") \
        == ycbv.resolve_frames(root, ["0048/000001", "0048/000002"])
    assert [ycbv.frame_key(p) for p in every] == [(48, 1), (48, 2)]
    one = ycbv.YCBVFrameSource(root, ["0048/000002"], obj_ids=[4])
    assert len(one) == 1 and one.obj_id(0) == 4 and one.load(0).frame[:2] == (48, 2)
    label = ycbv.load_label(root / "data" / "0048" / "000001-label.png")
    fewest = min(int((label == i).sum()) for i in (2, 4))
    assert len(ycbv.YCBVFrameSource(root, ["0048/000001"], min_pixels=fewest + 1)) == 1
    with pytest.raises(DataError, match="visible pixels"):
        ycbv.YCBVFrameSource(root, ["0048/000001"], min_pixels=10 ** 6)
    with pytest.raises(ycbv.YCBVFormatError, match="trainval"):
        ycbv.resolve_frames(root, "trainval")
    with pytest.raises(ycbv.YCBVFormatError, match="0049"):
        ycbv.resolve_frames(root, "data/0049/*-color.png")
    with pytest.raises(ycbv.YCBVFormatError, match="000009-meta.mat"):
        ycbv.YCBVFrameSource(root, ["0048/000009"])
    with pytest.raises(ycbv.YCBVFormatError, match=r"objects \[7\]"):
        ycbv.load_ycbv_models(root / "models", [2, 7])


def _ycbv_checkpoint(table, path: Path) -> Path:
    """An untrained tiny network over ``table`` (its obj ids, its model frame)."""
    cfg = fixtures_rede.tiny_config()
    cfg = dataclasses.replace(cfg, network=dataclasses.replace(
        cfg.network, n_objects=len(table), num_keypoints=cfg.data.n_fps_keypoints + 1))
    torch.manual_seed(0)
    return save_checkpoint(path, REDENet(cfg.network), None, 0, to_dict(cfg), table)


def test_rede_eval_on_ycbv_frames(ycbv_root, ycb_dir, generated, tmp_path, capsys):
    d = fixtures_rede.tiny_config().data
    table = ycbv.load_ycbv_models(ycb_dir, (2, 4), d.n_model_points, d.n_fps_keypoints)
    ckpt = _ycbv_checkpoint(table, tmp_path / "ycbv.pt")
    reports = {}
    for models in (ycb_dir, None):          # objects.json meshes, then DATA/models (points.xyz)
        path = tmp_path / f"report_{models is None}.json"
        argv = ["eval", "--format", "ycbv", "--data", str(ycbv_root), "--ckpt", str(ckpt),
                "--json", str(path), "--workers", "0", "--quiet"]
        assert main(argv + (["--models", str(models)] if models else [])) == 0
        reports[models is None] = json.loads(path.read_text())
    printed = capsys.readouterr().out
    assert "ycbv keyframe" in printed and "mean over objects" in printed
    for rep in reports.values():
        assert rep["settings"]["format"] == "ycbv" and rep["settings"]["split"] == "keyframe"
        assert rep["settings"]["n_instances"] == rep["settings"]["n_samples"] == 4
        assert [r["obj_id"] for r in rep["objects"]] == [2, 4]
        assert sum(r["count"] for r in rep["objects"]) == 4 and rep["failed"] == 0
        s = rep["samples"]
        assert sorted(zip(s["scene_id"], s["im_id"])) == [(48, 1), (48, 1), (48, 2), (48, 2)]
        assert all(v is None for v in s["visib_fract"])
        assert all(a is not None and a > 0 for a in s["add"])
    # the same poses (the checkpoint's), scored on two samplings of the same models: the
    # pose errors agree exactly, ADD up to the sampling of 200 model points of a far-off pose
    r0, r1 = reports[False]["samples"], reports[True]["samples"]
    for key in ("rot_err_deg", "trans_err_m"):
        np.testing.assert_allclose(r0[key], r1[key], rtol=1e-9)
    np.testing.assert_allclose(r0["add"], r1["add"], rtol=0.15)
    # a checkpoint whose models are in the mesh frame is refused, in one line
    mesh_ckpt = fixtures_rede.untrained_checkpoint(generated, tmp_path / "mesh.pt")
    assert main(["eval", "--format", "ycbv", "--data", str(ycbv_root), "--models", str(ycb_dir),
                 "--ckpt", str(mesh_ckpt), "--workers", "0", "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert "YCB-Video frame" in err and "--model-frame ycbv" in err and len(err.splitlines()) == 1


# --------------------------------------------------------------------------- BOP targets
def test_bop_targets_restrict_the_instances(generated, tmp_path):
    all_targets = targets_of_split(generated, SPLIT)
    assert all_targets.tolist() == [[0, 0, 2, 1], [0, 0, 4, 1], [0, 1, 2, 1], [0, 1, 4, 1]]
    path = write_targets(tmp_path / "test_targets_bop19.json", all_targets[[0, 3]])
    assert load_targets(path).tolist() == [[0, 0, 2, 1], [0, 1, 4, 1]]
    source = BOPTargetSource(generated, SPLIT, path)
    gt = bop.load_scene(generated, SPLIT, 0)["gt"]
    assert [(s, i, o) for s, i, _, o in source.refs.tolist()] == [(0, 0, 2), (0, 1, 4)]
    for k, (s, i, g, o) in enumerate(source.refs.tolist()):
        assert gt[i][g].obj_id == o
        np.testing.assert_allclose(source.load(k).T_cam_model, gt[i][g].T_cam_model)
        assert np.array_equal(source.load(k).mask, bop.load_mask(
            bop.image_path(bop.scene_dir(generated, SPLIT, s), "mask_visib", i, g)))
    assert len(BOPTargetSource(generated, SPLIT, path, obj_ids=[4])) == 1
    for bad, match in (([[0, 0, 2, 2]], "holds 1 instances"), ([[0, 7, 2, 1]], "image 7"),
                       ([[3, 0, 2, 1]], "scene 3")):
        with pytest.raises(bop.BOPFormatError, match=match):
            BOPTargetSource(generated, SPLIT, write_targets(tmp_path / "bad.json", bad))
    (tmp_path / "broken.json").write_text('[{"scene_id": 0, "im_id": 0}]')
    with pytest.raises(bop.BOPFormatError, match="broken.json"):
        load_targets(tmp_path / "broken.json")


def test_targets_keep_the_most_visible_instances(tmp_path):
    """Three instances of one object in an image: inst_count 2 keeps the two most visible."""
    H, W = 16, 16
    amodal = np.zeros((3, H, W), bool)
    amodal[:, 2:10, 2:10] = True                          # 64 pixels each
    visib = amodal.copy()
    visib[0, 2:4] = False                                 # 48 visible: 0.75
    visib[1, 2:9] = False                                 # 8 visible: 0.125
    poses = np.tile(np.eye(4), (3, 1, 1))
    poses[:, 2, 3] = [0.5, 0.6, 0.7]
    with bop.SceneWriter(tmp_path, SPLIT, 0, rgb_format="png") as w:
        w.add_frame(0, np.zeros((H, W, 3), np.uint8), np.ones((H, W), np.float32),
                    np.eye(3), None, [5, 5, 5], poses, amodal, visib)
    source = BOPTargetSource(tmp_path, SPLIT, [[0, 0, 5, 2]])
    assert source.refs[:, 2].tolist() == [0, 2]           # visib 0.75 and 1.0, not 0.125
    np.testing.assert_allclose(source.T_cam_model[:, 2, 3], [0.5, 0.7])


def test_rede_eval_with_bop_targets(generated, tmp_path, capsys):
    ckpt = fixtures_rede.untrained_checkpoint(generated, tmp_path / "mesh.pt")
    targets = write_targets(tmp_path / "test_targets_bop19.json", [[0, 0, 2, 1], [0, 1, 2, 1],
                                                                   [0, 1, 4, 1]])
    report = tmp_path / "r.json"
    assert main(["eval", "--data", str(generated), "--split", SPLIT, "--targets", str(targets),
                 "--ckpt", str(ckpt), "--json", str(report), "--workers", "0", "--quiet"]) == 0
    assert f"targets {targets}" in capsys.readouterr().out
    rep = json.loads(report.read_text())
    assert rep["settings"]["n_instances"] == 3 and rep["settings"]["targets"] == str(targets)
    assert [(r["obj_id"], r["count"]) for r in rep["objects"]] == [(2, 2), (4, 1)]
    s = rep["samples"]
    assert sorted(zip(s["im_id"], s["obj_id"])) == [(0, 2), (1, 2), (1, 4)]
    assert all(v == pytest.approx(1.0, abs=0.02) for v in s["visib_fract"])
    # without targets: every annotated instance
    full = tmp_path / "full.json"
    assert main(["eval", "--data", str(generated), "--split", SPLIT, "--ckpt", str(ckpt),
                 "--json", str(full), "--workers", "0", "--quiet"]) == 0
    assert json.loads(full.read_text())["settings"]["n_instances"] == 4
    assert main(["eval", "--format", "ycbv", "--data", str(generated), "--targets",
                 str(targets), "--ckpt", str(ckpt), "--quiet"]) == 2


# ----------------------------------------------------------------------- other BOP producers

@pytest.mark.parametrize("layout", ["blenderproc_pbr", "ycbv_real", "ycbv_test"])
def test_other_bop_layouts_give_the_same_samples(root, tmp_path, layout):
    """BlenderProc's train_pbr and BOP ycbv's train_real / test layouts read into the same
    samples (poses, masks, depth to its 0.1 mm steps, colour to JPG's error) as the data set
    they were converted from."""
    from rede.data import BOPFrameSource
    from tests.fixtures import formats as fixtures_formats
    src_split = fixtures_rede.SPLIT
    if layout == "blenderproc_pbr":
        dst, split = fixtures_formats.to_blenderproc_pbr(root, src_split, tmp_path), "train_pbr"
        assert not list((dst / split).glob("*/mask"))
    else:
        split = "train_real" if layout == "ycbv_real" else "test"
        dst = fixtures_formats.to_ycbv_real(root, src_split, tmp_path, split)
    a = BOPFrameSource(root, src_split, 0.1, 20)
    b = BOPFrameSource(dst, split, 0.1, 20)
    assert len(a) == len(b) > 0
    assert np.array_equal(a.refs[:, 3], b.refs[:, 3])         # same objects, same order
    for i in range(len(a)):
        x, y = a.load(i), b.load(i)
        np.testing.assert_allclose(y.T_cam_model, x.T_cam_model, atol=1e-9)
        assert np.array_equal(y.mask, x.mask)
        np.testing.assert_allclose(y.depth, x.depth, atol=1.1e-4)
        ref = x.rgb
        if layout == "blenderproc_pbr":                          # what the JPG holds
            ok, jpg = cv2.imencode(".jpg", cv2.cvtColor(ref, cv2.COLOR_RGB2BGR),
                                   [cv2.IMWRITE_JPEG_QUALITY, 95])
            ref = cv2.cvtColor(cv2.imdecode(jpg, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
        assert np.array_equal(y.rgb, ref)
    # the model table: without symmetry entries every object counts as asymmetric
    objs = load_object_table(dst, None, 200, 8)
    assert set(objs) == set(load_object_table(root, None, 200, 8))
    if layout == "blenderproc_pbr":
        assert not any(objs[i].symmetric for i in objs)
    ds = PoseDataset(b, objs, CFG, train=True, seed=0)
    item = ds[0]
    assert item["points"].shape == (CFG.num_points, 3) and torch.isfinite(item["points"]).all()


def test_train_and_eval_run_on_a_blenderproc_split(root, tmp_path, cache_dir):
    from rede.evaluate import evaluate
    from rede.train import train
    from tests.fixtures import formats as fixtures_formats
    dst = fixtures_formats.to_blenderproc_pbr(root, fixtures_rede.SPLIT, tmp_path / "bp")
    result = train(fixtures_rede.tiny_config(epochs=1), dst, "train_pbr", tmp_path / "run",
                   progress=False)
    assert Path(result["last"]).is_file()
    rep = evaluate(result["last"], dst, "train_pbr", max_samples=6)
    assert rep["settings"]["n_samples"] == 6 and rep["failed"] == 0
    assert rep["settings"]["split"] == "train_pbr"


def test_one_run_trains_on_our_data_and_a_blenderproc_split(root, tmp_path, cache_dir, capsys):
    """--data A --data B:train_pbr: the samples of both, scenes kept apart, crop caches
    joined; a data set whose objects the first one lacks is refused."""
    from rede.multi_data import SCENE_STRIDE, parse_data_sets
    from rede.train import build_datasets
    from tests.fixtures import formats as fixtures_formats
    bp = fixtures_formats.to_blenderproc_pbr(root, fixtures_rede.SPLIT, tmp_path / "bp")
    assert parse_data_sets([root, f"{bp}:train_pbr"], "train") == [
        (root, "train"), (bp, "train_pbr")]
    cfg = fixtures_rede.tiny_config(epochs=1, val_fraction=0.3)
    objects, train_ds, val_ds, desc = build_datasets(cfg, [root, f"{bp}:train_pbr"], "train")
    one = build_datasets(dataclasses.replace(cfg, val_fraction=0.0), root, "train")[1]
    assert len(train_ds) + len(val_ds) == 2 * len(one)
    parts = set(train_ds.source.refs[:, 0] // SCENE_STRIDE) | set(
        val_ds.source.refs[:, 0] // SCENE_STRIDE)
    assert parts == {0, 1}
    # validation is held out of the first data set only, the same scenes as without the second
    one_val = build_datasets(cfg, root, "train")[2]
    assert sorted(set(val_ds.source.refs[:, 0])) == sorted(set(one_val.source.refs[:, 0]))
    assert len(val_ds) == len(one_val) and "first of 2 data sets" in desc
    rc = main(["train", "--data", str(root), "--data", f"{bp}:train_pbr", "--out",
               str(tmp_path / "run"), "--epochs", "1", "--batch-size", "4", "--val-fraction",
               "0", "--max-steps-per-epoch", "3", "--quiet"])
    assert rc == 0 and (tmp_path / "run" / "last.pt").is_file()
    # the YAML way: datasets: [DIR:SPLIT]
    cfg2 = dataclasses.replace(cfg, datasets=[f"{bp}:train_pbr"], val_fraction=0.0)
    assert len(build_datasets(cfg2, root, "train")[1]) == 2 * len(one)
    # a data set with an object the first one has no model of
    info = json.loads((bp / "models" / "models_info.json").read_text())
    info["99"] = next(iter(info.values()))
    (bp / "models" / "models_info.json").write_text(json.dumps(info))
    with pytest.raises(Exception, match="99"):
        build_datasets(cfg, [root, f"{bp}:train_pbr"], "train")
