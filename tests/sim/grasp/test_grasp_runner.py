"""``rede grasp``: the report's arithmetic, the CLI end to end (JSON, plot, video), errors;
``rede assets grasps``."""
import json

import pytest
import yaml

from rede.cli import main
from sim.grasp.runner import summarize
from sim.grasp.task import FAILURES


def pick(obj, outcome, adds=None, seed=0):
    return {"episode_seed": seed, "step": 0, "obj_id": 1, "object": obj, "outcome": outcome,
            "success": outcome == "success", "adds": adds, "score": 1.0, "sim_seconds": 2.0,
            "wall_seconds": 1.5}


def test_summary_rates_tables_and_adds_bins():
    picks = [pick("a", "success", 0.002), pick("a", "missed", 0.03), pick("b", "success", 0.004),
             pick("b", "no_valid_grasp", 0.001), pick("b", "success", None)]
    episodes = [{"seed": 0, "objects": 3, "picked": 2}, {"seed": 1, "objects": 2, "picked": 1}]
    rep = summarize(episodes, picks, "oracle", "hand")
    assert rep["grasp_success_rate"] == pytest.approx(3 / 4)    # 4 grasps were executed
    assert rep["step_success_rate"] == pytest.approx(3 / 5)
    assert rep["percent_cleared"] == pytest.approx(60.0)
    b = rep["per_object"]["b"]
    assert (b["picks"], b["successes"], b["success_rate"]) == (3, 2, pytest.approx(2 / 3))
    assert b["adds_median_mm"] == pytest.approx(2.5)              # of 4 and 1 mm
    assert rep["objects_picked_at_least_once"] == 2
    assert set(rep["per_failure"]) == set(FAILURES)
    assert rep["per_failure"]["missed"]["count"] == 1
    first = rep["adds_bins"][0]                                  # 0-5 mm
    assert (first["picks"], first["successes"]) == (3, 2)
    assert sum(b["picks"] for b in rep["adds_bins"]) == 4        # the grasp action has no ADD-S
    assert rep["timing"]["picks_per_minute"] == pytest.approx(60 * 5 / 7.5)


def test_cli_writes_report_plot_and_video(ycb_dir, cache_dir, tmp_path, capsys):
    cfg = {"env": {"width": 160, "height": 120, "min_visible_pixels": 15,
                   "object_filter": "graspable",
                   "grasp": {"n_candidates": 300, "max_simulated": 8, "trials": 2,
                             "suction": {"max_simulated": 8, "candidates": 200}}}}
    (tmp_path / "env.yaml").write_text(yaml.safe_dump(cfg))
    out = tmp_path / "report.json"
    rc = main(["grasp", "--episodes", "1", "--objects-per-episode", "2", "--pose-source",
               "centroid", "--objects", str(ycb_dir), "--object-names", "foam_brick",
               "tomato_soup_can", "--config", str(tmp_path / "env.yaml"), "--json", str(out),
               "--video", str(tmp_path / "run.mp4"), "--quiet"])
    assert rc == 0
    rep = json.loads(out.read_text())
    for key in ("grasp_success_rate", "percent_cleared", "episodes", "picks", "per_object",
                "per_failure", "adds_bins", "per_effector", "targets", "clutter",
                "objects_picked_at_least_once"):
        assert key in rep
    # one row per object of the set, with its pickable fraction per effector
    assert set(rep["per_object"]) == {"061_foam_brick", "005_tomato_soup_can"}
    for row in rep["per_object"].values():
        assert set(row["pickable"]) == {"jaw", "suction", "any"}
        assert 0 <= row["pickable"]["jaw"] <= row["pickable"]["any"] <= 1
    assert 0 <= rep["grasp_success_rate"] <= 1 and len(rep["episodes"]) == 1
    assert rep["robot"] == "auto"                               # the default
    assert rep["settings"] == {"objects": str(ycb_dir), "seed": 0, "episodes": 1,
                               "objects_per_episode": [2, 2], "object_filter": "graspable",
                               "min_pickable": 0.5, "clutter": True, "ckpt": None,
                               "icp": False, "multi_start": False,
                               "multi_start_options": None}
    assert rep["episodes"][0]["objects"] == 2 and rep["picks"]
    assert all(p["adds"] is None for p in rep["picks"])         # model-free: no pose
    assert (tmp_path / "report_adds.png").stat().st_size > 1000
    text = capsys.readouterr().out
    assert "grasp success rate" in text and "percent cleared" in text
    video = tmp_path / "run.mp4" if (tmp_path / "run.mp4").exists() else tmp_path / "run.gif"
    assert video.stat().st_size > 1000
    if video.suffix == ".gif":
        assert "GIF instead" in text


def test_cli_errors_are_one_line(tmp_path, capsys):
    assert main(["grasp", "--pose-source", "rede"]) == 2
    assert "needs --ckpt" in capsys.readouterr().err
    assert main(["grasp", "--pose-source", "rede", "--ckpt", str(tmp_path / "no.pt")]) == 2
    assert "not found" in capsys.readouterr().err
    (tmp_path / "m.pt").write_bytes(b"x")
    (tmp_path / "ms.yaml").write_text("top: 4\n")
    assert main(["grasp", "--pose-source", "rede", "--ckpt", str(tmp_path / "m.pt"),
                 "--multi-start-config", str(tmp_path / "ms.yaml")]) == 2
    assert "needs --multi-start" in capsys.readouterr().err


def test_assets_grasps_builds_and_lists(ycb_dir, cache_dir, tmp_path, capsys):
    rc = main(["assets", "grasps", "--objects", str(ycb_dir), "--names", "foam_brick",
               "--n-candidates", "200", "--max-simulated", "4", "--trials", "2", "--quiet",
               "--draw", str(tmp_path)])
    assert rc == 0
    line = next(ln for ln in capsys.readouterr().out.splitlines() if "061_foam_brick" in ln)
    assert int(line.split()[2]) > 0
    assert (tmp_path / "061_foam_brick.png").is_file()
    assert list((cache_dir / "grasps").glob("061_foam_brick-*.npz"))


def test_cli_choices_match_the_pose_sources():
    import argparse

    from sim.grasp import pose_sources
    from sim.grasp import runner as grasp_runner
    p = argparse.ArgumentParser()
    grasp_runner.add_arguments(p)
    acts = {a.dest: a for a in p._actions}
    assert tuple(acts["pose_source"].choices) == pose_sources.SOURCES
    assert tuple(acts["target_policy"].choices) == pose_sources.POLICIES
