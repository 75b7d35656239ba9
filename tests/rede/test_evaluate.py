"""rede eval: the report (per-object table, per-sample arrays), failures, ablations, plots."""
import json
import shutil

import numpy as np
import pytest

from rede.cli import main
from rede.core import bop
from rede.evaluate import evaluate, evenly_spaced
from rede.plots import accuracy_curve, occlusion_accuracy
from tests.fixtures import rede as fixtures_rede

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


def test_the_bank_and_residual_point_options_reach_the_solver(root, ckpt):
    from rede.doe import inference_bank
    base = evaluate(ckpt, root, SPLIT, "doe", max_samples=8)
    assert list(base["settings"]["bank_sizes"]) == list(inference_bank(9))
    assert base["settings"]["n_residual_points"] is None
    paper = evaluate(ckpt, root, SPLIT, "doe", max_samples=8, bank_sizes=(3,),
                     residual_points="32")
    assert list(paper["settings"]["bank_sizes"]) == [3]
    assert (paper["settings"]["n_residual_points"], paper["settings"]["n_model_points"]) == \
        (32, 64)
    assert paper["samples"]["obj_id"] == base["samples"]["obj_id"]
    assert not np.allclose(paper["samples"]["add"], base["samples"]["add"])


def test_cli_bank_options(root, ckpt, tmp_path):
    path = tmp_path / "r.json"
    assert main(["eval", "--data", str(root), "--split", SPLIT, "--ckpt", str(ckpt),
                 "--max-samples", "4", "--bank-sizes", "3", "8", "9", "--residual-points", "all",
                 "--json", str(path), "--quiet"]) == 0
    settings = json.loads(path.read_text())["settings"]
    assert settings["bank_sizes"] == [3, 8, 9] and settings["n_model_points"] is None
    with pytest.raises(SystemExit):      # argparse: sizes are integers
        main(["eval", "--data", str(root), "--ckpt", str(ckpt), "--bank-sizes", "x"])
    assert main(["eval", "--data", str(root), "--split", SPLIT, "--ckpt", str(ckpt),
                 "--bank-sizes", "2", "--quiet"]) != 0          # a clear error, not a crash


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


# ----------------------------------------------------------------------- BOP19 results

def read_bop19(path):
    """BOP's documented results format, read independently of rede.bop_results: a header,
    then scene_id,im_id,obj_id,score,R (9, row-major, spaces),t (3, mm, spaces),time."""
    lines = path.read_text().splitlines()
    assert lines[0] == "scene_id,im_id,obj_id,score,R,t,time"
    rows = []
    for line in lines[1:]:
        f = line.split(",")
        assert len(f) == 7, line
        rows.append({"scene_id": int(f[0]), "im_id": int(f[1]), "obj_id": int(f[2]),
                     "score": float(f[3]),
                     "R": np.array([float(x) for x in f[4].split(" ")]).reshape(3, 3),
                     "t": np.array([float(x) for x in f[5].split(" ")]), "time": float(f[6])})
    return rows


@pytest.mark.parametrize("use_targets", [False, True])
def test_bop19_results_file_holds_every_estimate(root, ckpt, tmp_path, use_targets):
    from rede.bop_targets import targets_of_split, write_targets
    targets = None
    if use_targets:
        targets = write_targets(tmp_path / "test_targets_bop19.json",
                                targets_of_split(root, SPLIT)[:4])
    out = tmp_path / "rede_tiny-test.csv"
    report = evaluate(ckpt, root, SPLIT, "doe", targets=targets, max_samples=12,
                      bop_results=out)
    assert report["bop_results"] == str(out)
    rows = read_bop19(out)
    s = report["samples"]
    ok = [i for i, v in enumerate(s["valid"]) if v]
    assert len(rows) == len(ok) > 0
    from rede.api import PoseEstimator
    pe = PoseEstimator.from_checkpoint(ckpt)
    times = {}
    for row, i in zip(rows, ok):
        assert (row["scene_id"], row["im_id"], row["obj_id"]) == (
            s["scene_id"][i], s["im_id"][i], s["obj_id"][i])
        assert row["score"] == pytest.approx(s["score"][i])
        R, t = row["R"], row["t"] / 1000.0
        assert np.allclose(R @ R.T, np.eye(3), atol=1e-6) and np.linalg.det(R) > 0
        # the file's pose has the report's errors against the truth
        ann = bop.load_scene(root, SPLIT, row["scene_id"])["gt"][row["im_id"]][s["gt_id"][i]]
        pts = pe.objects[row["obj_id"]].model_points
        G = ann.T_cam_model
        est, true = pts @ R.T + t, pts @ G[:3, :3].T + G[:3, 3]
        assert np.linalg.norm(est - true, axis=1).mean() == pytest.approx(s["add"][i], abs=1e-6)
        times.setdefault((row["scene_id"], row["im_id"]), set()).add(row["time"])
    # one time per image (BOP19: the image's total), positive
    assert all(len(v) == 1 and next(iter(v)) > 0 for v in times.values())


def test_bop19_results_name_is_checked(root, ckpt, tmp_path, capsys):
    from rede.bop_results import image_times, results_filename
    assert results_filename("rede", "ycb_sim", "test") == "rede_ycbsim-test.csv"
    assert list(image_times([0, 0, 1], [5, 5, 5], [0.1, 0.2, 0.4])) == pytest.approx(
        [0.3, 0.3, 0.4])
    rc = main(["eval", "--data", str(root), "--split", SPLIT, "--ckpt", str(ckpt),
               "--bop-results", str(tmp_path / "my_results.csv"), "--workers", "0", "--quiet"])
    assert rc == 2 and "METHOD_DATASET-SPLIT.csv" in capsys.readouterr().err
    assert not (tmp_path / "my_results.csv").exists()
    rc = main(["eval", "--data", str(root), "--split", SPLIT, "--ckpt", str(ckpt),
               "--bop-results", str(tmp_path), "--max-samples", "4", "--workers", "0",
               "--quiet"])
    assert rc == 0
    name = results_filename("rede", root.name, SPLIT)
    assert len(read_bop19(tmp_path / name)) == 4
