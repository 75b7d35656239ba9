"""demos/demo.py end to end at tiny size (procedural objects, a 4-step model, one grasp episode
per pose source), then the report folder's contents; and the demo's choices and planning."""
import contextlib
import importlib.util
import io
import json
import sys

import cv2
import numpy as np
import pytest

from rede.core.config import ConfigError
from rede.report import local_references, page, table
from tests import REPO

GRASP_OBJECTS = ("can_soup", "bottle", "l_block")


@pytest.fixture(scope="module")
def demo():
    spec = importlib.util.spec_from_file_location("demo_script", REPO / "demos" / "demo.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module            # dataclasses look their module up while built
    spec.loader.exec_module(module)
    yield module
    sys.modules.pop(spec.name, None)


@pytest.fixture(scope="module")
def tiny(demo, cache_dir, tmp_path_factory):
    """One tiny run: (output folder, its stdout)."""
    out = tmp_path_factory.mktemp("demo")
    stdout = io.StringIO()
    with contextlib.redirect_stdout(stdout):
        rc = demo.main(["--tiny", "--out", str(out), "--objects", "procedural", "--threads", "1",
                        "--grasp-objects", *GRASP_OBJECTS])
    assert rc == 0, stdout.getvalue()[-3000:]
    return out, stdout.getvalue()


def test_progress_and_the_named_per_object_table_are_printed(tiny):
    out, text = tiny
    for k in range(1, 7):
        assert f"[{k}/6]" in text
    ev = json.loads((out / "report" / "eval.json").read_text())
    from sim.scene.objects import load_objects
    names = {s.obj_id: s.name for s in load_objects("procedural")}
    evaluated = [r["obj_id"] for r in ev["objects"]]
    assert evaluated and sum(r["count"] for r in ev["objects"]) == ev["settings"]["n_samples"]
    table_lines = [ln for ln in text.splitlines() if ln.split()[:1] and ln.split()[0].isdigit()]
    for oid in evaluated:           # one table row per evaluated object, with its name and n
        row = next(r for r in ev["objects"] if r["obj_id"] == oid)
        line = next(ln for ln in table_lines if ln.startswith(f"{oid} {names[oid]} "))
        assert int(line.split()[2]) == row["count"]
    assert "mean over objects" in text and "report.html" in text


def test_report_page_references_only_files_that_exist(tiny):
    report = tiny[0] / "report"
    html = (report / "report.html").read_text()
    refs = local_references(html)
    assert refs and all((report / r).is_file() for r in refs), \
        [r for r in refs if not (report / r).is_file()]
    for must in ("plots/accuracy_threshold.png", "plots/occlusion.png", "eval.json",
                 "grasp/grasp.json", "grasp/episode_rede.gif", "summary.json"):
        assert must in refs
    overlays = [r for r in refs if r.startswith("overlays/")]
    assert len(overlays) == 2
    for png in ("plots/accuracy_threshold.png", "plots/occlusion.png",
                "grasp/grasp_oracle_adds.png", "grasp/grasp_rede_adds.png"):
        img = cv2.imread(str(report / png))
        assert img is not None and img.shape[0] > 100 and img.std() > 5
    for word in ("oracle poses", "rede poses", "grasp success rate", "percent cleared",
                 "failure: slipped", "ADD-S AUC"):
        assert word in html


def test_overlays_are_drawn_on_the_test_frames(tiny):
    from rede.core import bop
    from rede.overlay import EST_COLOUR, TRUE_COLOUR

    out = tiny[0]
    summary = json.loads((out / "report" / "summary.json").read_text())
    assert len(summary["overlays"]) == 2
    for rec in summary["overlays"]:
        img = cv2.imread(str(out / "report" / rec["file"]))[:, :, ::-1].astype(int)
        assert img.shape == (240, 320, 3)
        rgb = bop.load_rgb(bop.image_path(bop.scene_dir(out / "data", "test", rec["scene_id"]),
                                          "rgb", rec["im_id"])).astype(int)
        changed = (np.abs(img - rgb).max(-1) > 40).mean()
        assert 0.005 < changed < 0.6             # contours drawn, the frame still visible
        green = (np.abs(img - TRUE_COLOUR).max(-1) < 40).sum()
        red = (np.abs(img - EST_COLOUR).max(-1) < 40).sum()
        assert green > 50 and red > 50
        estimated = [o for o in rec["objects"] if o["adds_m"] is not None]
        assert estimated and all(o["adds_m"] >= 0 for o in estimated)


def test_grasp_results_hold_both_pose_sources_and_a_gif(tiny):
    from PIL import Image

    grasp = tiny[0] / "report" / "grasp"
    reports = json.loads((grasp / "grasp.json").read_text())
    assert set(reports) == {"oracle", "rede"}
    for name, rep in reports.items():
        assert rep["pose_source"] == name and rep["n_episodes"] == 1
        assert 0.0 <= rep["grasp_success_rate"] <= 1.0
        assert 0.0 <= rep["percent_cleared"] <= 100.0
        assert rep["episodes"][0]["objects"] == 2 and rep["picks"]
        assert {p["object"] for p in rep["picks"] if p["object"]} <= set(GRASP_OBJECTS)
    assert reports["oracle"]["episodes"][0]["seed"] == reports["rede"]["episodes"][0]["seed"]
    assert all(p["adds"] < 1e-6 for p in reports["oracle"]["picks"] if p["adds"] is not None)
    with Image.open(grasp / "episode_rede.gif") as gif:
        assert gif.n_frames > 1 and gif.size[0] >= 160


def test_summary_times_every_stage_and_the_model_is_reused(demo, tiny):
    out = tiny[0]
    summary = json.loads((out / "report" / "summary.json").read_text())
    assert len(summary["timing"]) == 7 and all(v > 0 for v in summary["timing"].values())
    assert summary["timing"]["total"] >= sum(v for k, v in summary["timing"].items()
                                             if k != "total") - 1e-6
    assert summary["test_set"]["frames"] == 2
    assert summary["training"]["steps"] == 4 and not summary["training"]["reused"]
    cfg = demo.DemoConfig(**{**demo.TINY, "grasp": demo.GraspConfig(**demo.TINY["grasp"]),
                             "out": out})
    objects = demo.choose_objects("procedural")
    stdout = io.StringIO()
    with contextlib.redirect_stdout(stdout):
        ckpt, record = demo.train_small_model(cfg, objects, out / "model", "cpu")
    assert record["reused"] and ckpt == out / "model" / "model.pt"
    assert "reusing" in stdout.getvalue()


def test_ycb_objects_come_from_the_option_or_the_environment(demo, ycb_dir):
    chosen = demo.choose_objects(None, environ={"REDE_YCB_DIR": str(ycb_dir)})
    assert chosen.kind == "ycb" and chosen.why == "$REDE_YCB_DIR"
    assert chosen.source == str(ycb_dir)
    assert demo.choose_objects(str(ycb_dir), environ={}).why == "--objects"


def test_object_and_model_choice(demo, cache_dir, tmp_path):
    assert demo.choose_objects(None, environ={}).kind == "procedural"   # no download cached
    with pytest.raises(Exception, match="not found"):
        demo.choose_objects(str(tmp_path / "nowhere"), environ={})
    missing = tmp_path / "ycb_light" / "model.pt"
    ckpt, why = demo.choose_model(None, "ycb", shipped=missing)
    assert ckpt is None and str(missing) in why and "training" in why
    missing.parent.mkdir()
    missing.write_bytes(b"x")
    assert demo.choose_model(None, "ycb", shipped=missing)[0] == missing
    assert demo.choose_model(None, "procedural", shipped=missing)[0] is None
    with pytest.raises(ConfigError, match="not found"):
        demo.choose_model(tmp_path / "none.pt", "procedural")


def test_training_plan_fits_the_budget(demo):
    assert demo.plan_training(1000) == (25, 40, 19)     # pose loss for the last quarter
    assert demo.plan_training(4) == (2, 2, 1)
    assert demo.plan_training(1)[0] == 1
    for total in (3, 37, 250, 5000):
        epochs, per_epoch, start = demo.plan_training(total)
        assert epochs * per_epoch <= total and 0 <= start < epochs
    # the demo's default: the offset loss only, every epoch
    assert demo.plan_training(1000, pose_loss=False) == (25, 40, None)
    # pose steps 0.5 s on a quarter of the steps, offset-only 0.25 s on the rest
    assert demo.steps_in_budget(60.0, 0.5) == 192
    assert demo.steps_in_budget(60.0, 0.25, offset_cost=1.0, pose_fraction=0.0) == 240


def test_train_config_switches_the_pose_loss(demo):
    cfg = demo.DemoConfig()
    off = demo.train_config(cfg, "cpu", 4, 10, None)
    on = demo.train_config(cfg, "cpu", 4, 10, 3)
    assert not off.loss.use_pose_loss and on.loss.use_pose_loss and on.pose_loss_start_epoch == 3
    assert (off.data.crop_size, off.data.num_points) == (cfg.crop_size, cfg.num_points)
    with pytest.raises(ConfigError, match="train-minutes"):
        demo.DemoConfig(train_minutes=0)


def test_report_helpers_escape_and_list_local_files():
    html = page("t <1>", [table(["a", "b"], [["x<y", 1.234]]),
                          '<img src="a%20b/c.png"><a href="https://x.org">u</a>'
                          '<a href="d&amp;e.json">d</a><a href="#top">t</a>'])
    assert "x&lt;y" in html and "1.23" in html and "<title>t &lt;1&gt;</title>" in html
    assert local_references(html) == ["a%20b/c.png", "d&e.json"]
