"""rede eval: the report (per-object table, per-sample arrays), failures, ablations, plots."""
import json
import shutil

import numpy as np
import pytest
import torch

import fixtures_rede
from datagen import bop
from rede.cli import main
from rede.evaluate import evaluate, evenly_spaced
from rede.plots import accuracy_curve, occlusion_accuracy

SPLIT = fixtures_rede.SPLIT


@pytest.fixture(scope="module")
def ckpt(root, tmp_path_factory):
    out = tmp_path_factory.mktemp("run")
    fixtures_rede.train_tiny(root, out, epochs=5, pose_loss_start_epoch=3)
    return out / "last.pt"


def test_cli_writes_report_and_plots(root, ckpt, tmp_path, capsys):
    report_path, plots = tmp_path / "report.json", tmp_path / "plots"
    rc = main(["eval", "--data", str(root), "--split", SPLIT, "--ckpt", str(ckpt),
               "--json", str(report_path), "--plots", str(plots), "--workers", "0", "--quiet"])
    assert rc == 0
    printed = capsys.readouterr().out
    assert "mean over objects" in printed and "ADD(-S) AUC" in printed
    report = json.loads(report_path.read_text(), parse_constant=lambda c: pytest.fail(c))
    n = report["settings"]["n_samples"]
    assert n == report["settings"]["n_instances"] > 10 and report["failed"] == 0
    rows = report["objects"]
    assert [r["obj_id"] for r in rows] == [1, 2] and sum(r["count"] for r in rows) == n
    for key in ("adds_auc", "add_s_auc", "adds_below_2cm", "add_s_below_01d"):
        assert report["mean"][key] == pytest.approx(np.mean([r[key] for r in rows]))
        assert all(0 <= r[key] <= 100 for r in rows)
    s = report["samples"]
    assert all(len(v) == n for v in s.values())
    # ADD(-S) is ADD-S for the (continuously symmetric) cylinder, ADD for the box
    for obj, a, b, x in zip(s["obj_id"], s["add"], s["adds"], s["add_or_adds"]):
        assert x == (b if obj == 2 else a) and b <= a + 1e-9
    assert s["symmetric"] == [obj == 2 for obj in s["obj_id"]]
    # visib_fract per sample, from scene_gt_info.json
    for sid, im, gt, v in zip(s["scene_id"], s["im_id"], s["gt_id"], s["visib_fract"]):
        ann = bop.load_scene(root, SPLIT, sid)["gt"][im][gt]
        assert v == pytest.approx(ann.visib_fract)
    for curve in report["occlusion"].values():
        assert sum(curve["count"]) == n
    for name in ("accuracy_threshold.png", "occlusion.png"):
        data = (plots / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000


def test_ablations_change_the_poses(root, ckpt):
    base = evaluate(ckpt, root, SPLIT, "doe", max_samples=8)
    assert base["settings"]["n_samples"] == 8
    for kwargs in ({"estimator": "svd"}, {"estimator": "ransac"}, {"doe_keypoints": False}):
        rep = evaluate(ckpt, root, SPLIT, max_samples=8, **kwargs)
        assert rep["samples"]["obj_id"] == base["samples"]["obj_id"]
        assert not np.allclose(rep["samples"]["add"], base["samples"]["add"]), kwargs
        for k, v in kwargs.items():
            assert rep["settings"]["method" if k == "estimator" else k] == v


def test_noisy_masks_are_deterministic(root, ckpt):
    a = evaluate(ckpt, root, SPLIT, mask="noisy", max_samples=6, seed=3)
    b = evaluate(ckpt, root, SPLIT, mask="noisy", max_samples=6, seed=3)
    assert a["samples"]["add"] == b["samples"]["add"] and a["settings"]["mask"] == "noisy"
    gt = evaluate(ckpt, root, SPLIT, mask="gt", max_samples=6, seed=3)
    assert gt["samples"]["add"] != a["samples"]["add"]


def test_unusable_samples_count_as_failures(root, ckpt, tmp_path):
    broken = tmp_path / "broken"
    shutil.copytree(root, broken)
    depth = bop.image_path(bop.scene_dir(broken, SPLIT, 1), "depth", 0)
    import cv2
    cv2.imwrite(str(depth), np.zeros(cv2.imread(str(depth), cv2.IMREAD_UNCHANGED).shape,
                                     np.uint16))
    good = evaluate(ckpt, root, SPLIT)
    rep = evaluate(ckpt, broken, SPLIT, json_path=tmp_path / "r.json")
    s = rep["samples"]
    lost = [i for i in range(len(s["obj_id"])) if s["scene_id"][i] == 1 and s["im_id"][i] == 0]
    assert lost and rep["failed"] == len(lost)
    assert rep["settings"]["n_samples"] == good["settings"]["n_samples"]
    assert all(not s["valid"][i] and np.isnan(s["add"][i]) for i in lost)
    saved = json.loads((tmp_path / "r.json").read_text())
    assert all(saved["samples"]["add"][i] is None for i in lost)
    # a failure is a miss: accuracy cannot go up
    assert rep["all"]["adds_below_2cm"] < good["all"]["adds_below_2cm"] or \
        good["all"]["adds_below_2cm"] == 0


def test_curve_helpers():
    d = np.array([0.005, 0.015, np.nan, 0.2])
    np.testing.assert_allclose(accuracy_curve(d, [0.0, 0.01, 0.02, 1.0]), [0, 25, 50, 75])
    c = occlusion_accuracy([0.05, 0.15, 0.16, 1.0], [True, False, True, True], bins=[0, 0.1, 0.5, 1])
    assert c["count"] == [1, 2, 1] and c["accuracy"] == [100.0, 50.0, 100.0]
    empty = occlusion_accuracy([0.05], [True], bins=[0, 0.5, 1])
    assert empty["count"] == [1, 0] and np.isnan(empty["accuracy"][1])
    assert list(evenly_spaced(10, 3)) == [0, 4, 9] and list(evenly_spaced(3, None)) == [0, 1, 2]
