"""Refiner and ICP in the pipeline: rede train-refiner, refined.pt, the inference API, eval."""
import csv
import dataclasses
import json

import numpy as np
import pytest
import torch

from rede import metrics
from rede.api import PoseEstimator
from rede.checkpoint import CheckpointError, load_checkpoint
from rede.cli import main
from rede.core.config import ConfigError
from rede.core.errors import UserError
from rede.data import BOPPoseDataset
from rede.evaluate import evaluate
from rede.refiner import PoseRefiner, RefinerConfig, perturb_poses
from rede.train_refiner import RefinerTrainConfig, train_refiner
from tests.fixtures import rede as fixtures_rede
from tests.fixtures.bop import BOX_ID, CYL_ID
from tests.fixtures.rede import load_frame

SPLIT = fixtures_rede.SPLIT
TINY_REFINER = dict(point_dims=(32, 64), fusion_dim=64, global_dim=128, head_dims=(64, 32))


@pytest.fixture(scope="module")
def ckpt(root, tmp_path_factory):
    out = tmp_path_factory.mktemp("run")
    fixtures_rede.train_tiny(root, out, epochs=5, pose_loss_start_epoch=3, val_fraction=0.34)
    return out / "best.pt"


def tiny_refiner_config(**overrides) -> RefinerTrainConfig:
    cfg = RefinerTrainConfig(epochs=2, batch_size=4, lr=2e-3, num_workers=0, device="cpu",
                             log_every=2, refiner=RefinerConfig(**TINY_REFINER))
    return dataclasses.replace(cfg, **overrides)


@pytest.fixture(scope="module")
def refined(root, ckpt, tmp_path_factory):
    """rede train-refiner through the CLI, with a YAML config (nested refiner section)."""
    out = tmp_path_factory.mktemp("refined")
    cfg = out.parent / f"{out.name}.yaml"
    cfg.write_text("epochs: 2\nbatch_size: 4\nlr: 0.002\nlog_every: 2\nnum_workers: 0\n"
                   "refiner:\n  point_dims: [32, 64]\n  fusion_dim: 64\n  global_dim: 128\n"
                   "  head_dims: [64, 32]\n")
    rc = main(["train-refiner", "--data", str(root), "--split", SPLIT, "--ckpt", str(ckpt),
               "--out", str(out), "--config", str(cfg), "--device", "cpu"])
    assert rc == 0
    return out


# --------------------------------------------------------------------------- training
def test_train_refiner_writes_one_loadable_checkpoint(root, ckpt, refined):
    path = refined / "refined.pt"
    raw = torch.load(path, weights_only=True)               # plain content only
    assert raw["refiner"] is not None and raw["optimizer"] is None
    state = load_checkpoint(path)
    est = load_checkpoint(ckpt)
    # the estimator is frozen: refined.pt carries its weights unchanged, and its config
    for k, v in est["model"].items():
        assert torch.equal(state["model"][k], v), k
    assert state["network"] == est["network"] and state["config"] == est["config"]
    assert set(state["objects"]) == {BOX_ID, CYL_ID}
    rcfg = state["refiner"]["config"]
    assert rcfg["n_objects"] == 2 and rcfg["emb_dim"] == est["network"]["emb_dim"]
    assert rcfg["global_dim"] == 128 and rcfg["iterations"] == 2
    # the refiner was trained: its weights left the (seeded) initialisation
    torch.manual_seed(0)
    init = PoseRefiner(RefinerConfig(n_objects=2, emb_dim=rcfg["emb_dim"], **TINY_REFINER))
    moved = [not torch.equal(init.state_dict()[k], v) for k, v in
             state["refiner"]["model"].items()]
    assert sum(moved) > len(moved) // 2
    extra = state["extra"]
    assert extra["estimator_checkpoint"] == str(ckpt)
    assert extra["refiner_train"]["epochs"] == 2 and isinstance(extra["refine_margin_met"], bool)
    # the estimator's validation decides the margin; it was trained anyway
    val = extra["estimator_validation"]
    assert extra["refine_margin_met"] == (val["add_s_mean"] < 0.013)
    last = load_checkpoint(refined / "last.pt")
    assert last["optimizer"] is not None and last["epoch"] == 2


def test_refiner_trains_from_the_split_crop_cache(root, ckpt, tmp_path):
    """The training samples come from the split's crop cache (built here in a fresh folder);
    with crop_cache off nothing is cached and training still runs."""
    caches = tmp_path / "crops"
    on = train_refiner(tiny_refiner_config(epochs=1, max_steps_per_epoch=3,
                                           crop_cache_dir=str(caches)),
                       ckpt, root, SPLIT, tmp_path / "on", progress=False)
    built = sorted(p.name for p in caches.iterdir())
    assert len(built) == 1 and built[0].startswith("crops_")
    off = train_refiner(tiny_refiner_config(epochs=1, max_steps_per_epoch=3, crop_cache=False,
                                            crop_cache_dir=str(tmp_path / "none")),
                        ckpt, root, SPLIT, tmp_path / "off", progress=False)
    assert not (tmp_path / "none").exists()
    for result in (on, off):
        assert np.isfinite(result["history"][-1]["loss"]) and result["step"] == 3


def test_far_estimator_poses_start_from_perturbed_truth(root, ckpt, tmp_path):
    """max_init_error: estimator poses farther than it start from perturbed ground truth
    (logged as from_gt); 1 micrometre leaves none of the tiny estimator's poses."""
    with pytest.raises(ConfigError, match="max_init_error"):
        tiny_refiner_config(max_init_error=0.0)
    kw = dict(epochs=1, max_steps_per_epoch=3, perturb_fraction=0.0, val_fraction=0.0)
    none = train_refiner(tiny_refiner_config(max_init_error=1e-6, **kw), ckpt, root, SPLIT,
                         tmp_path / "none", progress=False)
    assert none["history"][-1]["from_gt"] == 1.0
    every = train_refiner(tiny_refiner_config(max_init_error=10.0, **kw), ckpt, root, SPLIT,
                          tmp_path / "every", progress=False)
    assert every["history"][-1]["from_gt"] < 1.0


def test_log_records_margin_and_validation_before_and_after(refined):
    assert (refined / "curves.png").read_bytes()[:4] == b"\x89PNG"
    with open(refined / "log.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    est = [r for r in rows if r["kind"] == "estimator"]
    assert len(est) == 1 and est[0]["epoch"] == "-1" and float(est[0]["refine_margin"]) == 0.013
    assert est[0]["margin_met"] in ("0", "1")
    epochs = [r for r in rows if r["kind"] == "epoch"]
    assert [int(r["epoch"]) for r in epochs] == [0, 1]
    assert any(r["kind"] == "step" for r in rows)
    for r in epochs:
        # the frozen estimator's metrics (before refinement) are the same every epoch
        assert r["val_doe_add_s_auc"] == est[0]["val_doe_add_s_auc"]
        for key in ("val_ref_add_s_auc", "val_ref_adds_auc", "val_ref_adds_below_2cm"):
            assert 0 <= float(r[key]) <= 100
        assert float(r["val_ref_add_s_mean"]) > 0 and int(r["val_count"]) > 0
        assert 0 <= float(r["from_gt"]) <= 1 and float(r["init_add_s"]) > 0


def test_resume_matches_a_straight_run(root, ckpt, tmp_path):
    cfg = tiny_refiner_config(max_steps_per_epoch=2, val_fraction=0.0)
    straight = train_refiner(cfg, ckpt, root, SPLIT, tmp_path / "straight", progress=False)
    assert straight["margin_met"] is None and straight["estimator"] is None  # no validation

    def interrupt(epoch, row):
        if epoch == 0:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        train_refiner(cfg, ckpt, root, SPLIT, tmp_path / "cut", progress=False,
                      on_epoch_end=interrupt)
    assert load_checkpoint(tmp_path / "cut" / "last.pt")["epoch"] == 1
    with pytest.raises(UserError, match="--resume"):
        train_refiner(cfg, ckpt, root, SPLIT, tmp_path / "cut", progress=False)
    with pytest.raises(ConfigError, match="lr"):
        train_refiner(tiny_refiner_config(max_steps_per_epoch=2, val_fraction=0.0, lr=1e-2),
                      ckpt, root, SPLIT, tmp_path / "cut", progress=False, resume=True)
    other = fixtures_rede.untrained_checkpoint(root, tmp_path / "other.pt")
    with pytest.raises(UserError, match="not the estimator"):
        train_refiner(cfg, other, root, SPLIT, tmp_path / "cut", progress=False, resume=True)
    # resume through the CLI: the stored configuration is used
    assert main(["train-refiner", "--data", str(root), "--split", SPLIT, "--ckpt", str(ckpt),
                 "--out", str(tmp_path / "cut"), "--resume", "--quiet"]) == 0
    a = load_checkpoint(tmp_path / "straight" / "refined.pt")
    b = load_checkpoint(tmp_path / "cut" / "refined.pt")
    assert a["epoch"] == b["epoch"] == 2 and a["step"] == b["step"] == 4
    for k, v in a["refiner"]["model"].items():
        torch.testing.assert_close(b["refiner"]["model"][k], v, rtol=1e-5, atol=1e-6)
    with open(tmp_path / "cut" / "log.csv", newline="") as f:
        assert [int(r["epoch"]) for r in csv.DictReader(f) if r["kind"] == "epoch"] == [0, 1]


# --------------------------------------------------------------------------- inference
def test_refined_checkpoint_refines_by_default(root, ckpt, refined):
    path = refined / "refined.pt"
    pe = PoseEstimator.from_checkpoint(path)
    assert pe.refiner is not None and pe.settings.refine is True
    plain = PoseEstimator.from_checkpoint(path, refine=False)
    zero = PoseEstimator.from_checkpoint(path, refine_iterations=0)
    rgb, depth, K, masks, poses = load_frame(root)
    out, out_plain, out_zero = (e.estimate(rgb, depth, K, masks) for e in (pe, plain, zero))
    assert set(out) == set(out_plain) == set(masks)
    for obj_id, (R, t, score) in out.items():
        assert np.isfinite(R).all() and np.isfinite(t).all() and 0 < score <= 1
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-5)
        assert not np.allclose(t, out_plain[obj_id][1], atol=1e-7)     # the refiner moved it
        np.testing.assert_allclose(out_zero[obj_id][1], out_plain[obj_id][1], atol=1e-7)
    # the batch API is the same path; infer() exposes the solver's pose before refinement
    ds = BOPPoseDataset(root, SPLIT, pe.data_cfg)
    batch = torch.utils.data.default_collate([ds[i] for i in range(6)])
    inf = pe.infer(batch)
    torch.testing.assert_close(pe.estimate_batch(batch).t, inf.final.t)
    torch.testing.assert_close(plain.estimate_batch(batch).t, inf.solver.t)
    assert inf.refined is not None and inf.icp_info is None
    # a checkpoint without a refiner: off by default, an error when asked for
    assert PoseEstimator.from_checkpoint(ckpt).settings.refine is False
    with pytest.raises(ConfigError, match="no refiner"):
        PoseEstimator.from_checkpoint(ckpt, refine=True)


def _dataset_batch(pe, root, n=None):
    ds = BOPPoseDataset(root, SPLIT, pe.data_cfg)
    items = [ds[i] for i in range(len(ds) if n is None else n)]
    return torch.utils.data.default_collate(items)


def _add_or_adds(pe, batch, R, t):
    mp = pe.model_points(batch["obj_id"]).double()
    args = (R.double(), t.double(), batch["R"].double(), batch["t"].double(), mp)
    return torch.where(batch["symmetric"], metrics.adds(*args), metrics.add(*args))


def test_icp_lowers_the_error_on_clean_depth(root, ckpt):
    """From the ground truth perturbed by 10 degrees and 2 cm, ICP on the fixture's exact
    depth (through the estimator's own refinement stage) gets every object closer."""
    pe = PoseEstimator.from_checkpoint(ckpt, icp=True)
    batch = _dataset_batch(pe, root)
    R0, t0 = perturb_poses(batch["R"], batch["t"], 10.0, 0.02,
                           torch.Generator().manual_seed(0), fixed=True)
    R, t, info = pe.refine_pose(batch, R0, t0)
    assert info["refined"] is None and info["icp"]["iterations"] > 1
    before, after = _add_or_adds(pe, batch, R0, t0), _add_or_adds(pe, batch, R, t)
    assert float(after.mean()) < 0.5 * float(before.mean()), (before.mean(), after.mean())
    assert float((after < before).double().mean()) >= 0.9
    # without ICP the same call leaves the pose alone; a non-finite pose passes through
    R1, t1, _ = pe.refine_pose(batch, R0, t0, icp=False)
    assert torch.equal(R1, R0) and torch.equal(t1, t0)
    Rn, tn = R0.clone(), t0.clone()
    tn[0] = float("nan")
    R2, t2, _ = pe.refine_pose(batch, Rn, tn)
    assert torch.isnan(t2[0]).all() and torch.isfinite(t2[1:]).all()
    torch.testing.assert_close(t2[1:], t[1:])
    # the whole pipeline: the estimator's own poses, with and without ICP
    with_icp = evaluate(ckpt, root, SPLIT, icp=True)
    without = evaluate(ckpt, root, SPLIT)
    assert with_icp["settings"]["icp"] and not without["settings"]["icp"]
    a, b = np.array(with_icp["samples"]["add_or_adds"]), np.array(without["samples"]["add_or_adds"])
    assert a.mean() < b.mean() and with_icp["mean"]["add_s_auc"] > without["mean"]["add_s_auc"]


def test_refiner_and_icp_together_return_finite_poses(root, refined):
    pe = PoseEstimator.from_checkpoint(refined / "refined.pt", icp=True, icp_iterations=10)
    assert pe.settings.refine and pe.settings.icp and pe.settings.icp_iterations == 10
    rgb, depth, K, masks, _ = load_frame(root, 1, 1)
    out = pe.estimate(rgb, depth, K, masks)
    assert set(out) == set(masks)
    for R, t, score in out.values():
        assert np.isfinite(R).all() and np.isfinite(t).all() and 0 < score <= 1
    inf = pe.infer(_dataset_batch(pe, root, 4))
    assert inf.refined is not None and inf.icp_info is not None
    assert not torch.equal(inf.final.t, inf.refined[1])


def test_eval_flags(root, refined, tmp_path, capsys):
    path = refined / "refined.pt"
    rc = main(["eval", "--data", str(root), "--split", SPLIT, "--ckpt", str(path),
               "--no-refine", "--icp", "--icp-iterations", "5", "--max-samples", "6",
               "--workers", "0", "--quiet", "--json", str(tmp_path / "r.json")])
    assert rc == 0 and "doe + ICP estimator" in capsys.readouterr().out
    s = json.loads((tmp_path / "r.json").read_text())["settings"]
    assert s["has_refiner"] and not s["refine"] and s["icp"] and s["icp_iterations"] == 5
    rep = evaluate(path, root, SPLIT, max_samples=6)
    assert rep["settings"]["refine"] and not rep["settings"]["icp"]


# --------------------------------------------------------------------------- broken files
def test_broken_refined_checkpoints_give_one_line_errors(refined, root, tmp_path, capsys):
    path = refined / "refined.pt"
    raw = path.read_bytes()
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(raw[: len(raw) // 3])
    with pytest.raises(CheckpointError) as e:
        PoseEstimator.from_checkpoint(truncated)
    assert "truncated.pt" in str(e.value) and "\n" not in str(e.value)
    rc = main(["eval", "--data", str(root), "--split", SPLIT, "--ckpt", str(truncated),
               "--quiet", "--workers", "0"])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1 and "truncated.pt" in err
    state = torch.load(path, weights_only=True)
    cases = {
        "malformed": {**state, "refiner": {"model": state["refiner"]["model"]}},
        "wrong_size": {**state, "refiner": {**state["refiner"], "config": {
            **state["refiner"]["config"], "global_dim": 64}}},
        "unknown_key": {**state, "refiner": {**state["refiner"], "config": {
            **state["refiner"]["config"], "depth": 3}}},
    }
    for name, bad in cases.items():
        p = tmp_path / f"{name}.pt"
        torch.save(bad, p)
        with pytest.raises(CheckpointError, match="refiner") as e:
            PoseEstimator.from_checkpoint(p)
        assert f"{name}.pt" in str(e.value) and "\n" not in str(e.value), name


def test_multi_start_icp_recovers_rotations_icp_cannot(root, ckpt):
    """Starts turned 90 degrees about the box's long axis (and 1 cm off): plain ICP keeps
    most of them in the wrong orientation, multi-start ICP finds the box's faces again
    (ADD-S, since this fixture's models have no colours to tell a flip apart)."""
    import roma

    pe = PoseEstimator.from_checkpoint(ckpt, multi_start=True)
    batch = _dataset_batch(pe, root)
    # the estimator asks its crops for the full-resolution points verification scores
    assert batch["verify_points"].shape[1:] == (pe.multi_start_cfg.verify_points, 3)
    assert PoseEstimator.from_checkpoint(ckpt).data_cfg.verify_points == 0
    box = batch["obj_id"] == BOX_ID
    batch = {k: v[box] for k, v in batch.items()}
    B = len(batch["obj_id"])
    turn = roma.rotvec_to_rotmat(torch.tensor([0.0, 0.0, np.pi / 2])).expand(B, 3, 3)
    R0 = batch["R"] @ turn
    t0 = batch["t"] + torch.tensor([0.01, 0.0, 0.0])
    mp = pe.model_points(batch["obj_id"]).double()
    adds = lambda R, t: metrics.adds(R.double(), t.double(), batch["R"].double(),
                                     batch["t"].double(), mp)
    from rede.icp import icp

    R_icp, t_icp, _ = icp(R0.double(), t0.double(), mp, batch["points"].double(), iterations=20)
    R, t, info = pe.refine_pose(batch, R0, t0)
    cfg = pe.multi_start_cfg            # the cube group, its 30-degree turns, random starts
    assert info["icp"]["hypotheses"] == 24 * (1 + 3 * (cfg.axial_steps // 4 - 1)) + \
        cfg.n_random == 216 and info["icp"]["chosen"].shape == (B,)
    plain, multi = adds(R_icp, t_icp), adds(R, t)
    assert float((plain > 0.01).double().mean()) >= 0.5, plain
    assert bool((multi < 0.008).all()) and multi.mean() < 0.5 * plain.mean(), (plain, multi)
    # the stage needs the crop's depth and box
    with pytest.raises(UserError, match="depth_roi"):
        pe.refine_pose({k: v for k, v in batch.items() if k != "depth_roi"}, R0, t0)
    # through frames and the eval command
    rgb, depth, K, masks, _ = load_frame(root, 1, 1)
    out = pe.estimate(rgb, depth, K, masks)
    assert set(out) == set(masks) and all(np.isfinite(R).all() for R, _, _ in out.values())


def test_multi_start_options_reach_the_search_and_bad_ones_are_refused(root, ckpt, tmp_path):
    import argparse

    from rede.evaluate import multi_start_options

    pe = PoseEstimator.from_checkpoint(ckpt, multi_start=True,
                                       multi_start_options={"axial_steps": 0, "n_random": 4})
    batch = _dataset_batch(pe, root)
    batch = {k: v[:2] for k, v in batch.items()}
    _, _, info = pe.refine_pose(batch, batch["R"], batch["t"])
    assert info["icp"]["hypotheses"] == 24 + 4
    with pytest.raises(ConfigError, match="multi-start options.*axial_step"):
        PoseEstimator.from_checkpoint(ckpt, multi_start=True,
                                      multi_start_options={"axial_step": 8})
    # the CLI's YAML: a 'multi_start' section or a bare mapping, fields checked, needs the flag
    cfg = tmp_path / "ms.yaml"
    cfg.write_text("multi_start:\n  top: 4\n  axial_steps: 0\n")
    args = argparse.Namespace(multi_start_config=cfg, multi_start=True, ablation=False)
    assert multi_start_options(args) == {"top": 4, "axial_steps": 0}
    cfg.write_text("top: 0\n")
    with pytest.raises(ConfigError, match="top"):
        multi_start_options(args)
    with pytest.raises(UserError, match="needs --multi-start"):
        multi_start_options(argparse.Namespace(multi_start_config=cfg, multi_start=False,
                                               ablation=False))
