"""PoseEstimator: one batched pass per frame, skipped objects, input validation."""
import warnings

import numpy as np
import pytest
import torch

from rede import metrics
from rede.api import EstimatorSettings, InputError, PoseEstimator
from rede.checkpoint import CheckpointError
from rede.core.config import ConfigError
from tests.fixtures import bop as fixtures_bop
from tests.fixtures import rede as fixtures_rede
from tests.fixtures.rede import load_frame


@pytest.fixture(scope="module")
def ckpt(root, tmp_path_factory):
    out = tmp_path_factory.mktemp("run")
    fixtures_rede.train_tiny(root, out)
    return out / "last.pt"


@pytest.fixture(scope="module")
def estimator(ckpt):
    return PoseEstimator.from_checkpoint(ckpt)


def test_poses_for_valid_masks_in_one_forward_pass(root, estimator):
    rgb, depth, K, masks, poses = load_frame(root)       # box and cylinder side by side
    calls = []
    hook = estimator.model.register_forward_hook(lambda m, i, o: calls.append(i[0].shape[0]))
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            out = estimator.estimate(rgb, depth, K, masks)
    finally:
        hook.remove()
    assert calls == [2]                                   # both objects, one batch
    assert list(out) == list(masks)
    for obj_id, (R, t, score) in out.items():
        assert R.shape == (3, 3) and t.shape == (3,) and R.dtype == t.dtype == np.float64
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-5)
        assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-5)
        assert 0.0 < score <= 1.0
        T = poses[obj_id]
        pts = np.array(estimator.objects[obj_id].model_points)
        err = metrics.adds(R, t, T[:3, :3], T[:3, 3], pts)
        assert err < 0.02, (obj_id, err)                  # the tiny net fits its training set
    # deterministic
    again = estimator.estimate(rgb, depth, K, masks)
    for obj_id in out:
        np.testing.assert_array_equal(out[obj_id][0], again[obj_id][0])


def test_score_prefers_the_right_pose(root, estimator):
    rgb, depth, K, masks, poses = load_frame(root)
    from rede.data import crop_and_sample
    crop = crop_and_sample(rgb, depth, masks[fixtures_bop.BOX_ID], K, estimator.data_cfg)
    batch = {"points": torch.from_numpy(crop["points"])[None],
             "obj_id": torch.tensor([fixtures_bop.BOX_ID])}
    T = torch.tensor(poses[fixtures_bop.BOX_ID], dtype=torch.float32)

    class Est:
        R, t = T[None, :3, :3], T[None, :3, 3]

    class Off:
        R, t = T[None, :3, :3], T[None, :3, 3] + torch.tensor([0.0, 0.02, 0.0])

    good, bad = float(estimator.score(batch, Est)), float(estimator.score(batch, Off))
    assert good > 0.7 and bad < good


def test_unusable_objects_are_skipped_with_a_warning(root, estimator):
    rgb, depth, K, masks, _ = load_frame(root)
    box, cyl = fixtures_bop.BOX_ID, fixtures_bop.CYL_ID
    H, W = depth.shape
    no_depth = depth.copy()
    no_depth[masks[cyl]] = 0.0
    nan_depth = depth.copy()
    nan_depth[masks[cyl]] = np.nan
    cases = {
        "empty mask": (depth, {box: masks[box], cyl: np.zeros((H, W), bool)}),
        "no valid depth": (no_depth, {box: masks[box], cyl: masks[cyl]}),
        "NaN depth": (nan_depth, {box: masks[box], cyl: masks[cyl]}),
        "unknown object": (depth, {box: masks[box], 99: masks[cyl]}),
    }
    for name, (d, m) in cases.items():
        with pytest.warns(UserWarning, match="skipped"):
            out = estimator.estimate(rgb, d, K, m)
        assert list(out) == [box], name
        R, t, s = out[box]
        assert np.isfinite(R).all() and np.isfinite(t).all() and np.isfinite(s), name
    # fewer than 3 points is never enough, whatever min_valid_points says
    lenient = PoseEstimator(estimator.model, estimator.objects, estimator.data_cfg,
                            min_valid_points=1)
    two = np.zeros((H, W), bool)
    ys, xs = np.nonzero(masks[cyl])
    two[ys[:2], xs[:2]] = True
    with pytest.warns(UserWarning, match="fewer than 3"):
        assert lenient.estimate(rgb, depth, K, {cyl: two}) == {}
    # partly missing depth (NaN holes) still gives a finite pose
    holes = depth.copy()
    holes[::2] = np.nan
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        out = estimator.estimate(rgb, holes, K, masks)
    assert set(out) == {box, cyl}
    assert all(np.isfinite(np.concatenate([R.ravel(), t, [s]])).all()
               for R, t, s in out.values())


def test_inputs_are_validated(root, estimator):
    rgb, depth, K, masks, _ = load_frame(root)
    bad = [
        ((rgb.astype(np.float32), depth, K, masks), "uint8"),
        ((rgb[..., :2], depth, K, masks), r"\(H, W, 3\)"),
        ((rgb, depth[:-1], K, masks), "depth must be"),
        ((rgb, (depth * 1000).astype(np.uint16), K, masks), "metres"),
        ((rgb, depth, K[:2], masks), "K must be"),
        ((rgb, depth, -K, masks), "fx, fy > 0"),
        ((rgb, depth, K, {1: masks[1][:-1]}), "mask of object 1"),
        ((rgb, depth, K, {1: masks[1].astype(np.float32)}), "bool"),
        ((rgb, depth, K, [masks[1]]), "dict"),
    ]
    for args, match in bad:
        with pytest.raises(InputError, match=match):
            estimator.estimate(*args)
    assert estimator.estimate(rgb, depth, K, {}) == {}
    out = estimator.estimate(rgb, depth, K, {1: masks[1].astype(np.uint8)})   # 0/1 ints are fine
    assert list(out) == [1]


def test_methods_and_settings(ckpt, root):
    rgb, depth, K, masks, poses = load_frame(root)
    for method in ("svd", "ransac"):
        est = PoseEstimator.from_checkpoint(ckpt, method=method, doe_keypoints=False)
        out = est.estimate(rgb, depth, K, masks)
        assert set(out) == set(masks) and est.settings.method == method
    with pytest.raises(ConfigError, match="method"):
        PoseEstimator.from_checkpoint(ckpt, method="icp")
    with pytest.raises(CheckpointError):
        PoseEstimator.from_checkpoint(ckpt.parent / "missing.pt")
    with pytest.raises(ConfigError, match="temperature"):
        EstimatorSettings(temperature=0.0)


def test_larger_solver_bank_setting(ckpt, root, monkeypatch):
    """bank_sizes reaches the DOE: the tiny model still fits its training frame with the
    larger bank, and bad sizes are a ConfigError naming the value."""
    import rede.doe as doe
    rgb, depth, K, masks, poses = load_frame(root)
    est = PoseEstimator.from_checkpoint(ckpt, bank_sizes=[3, 8, 9], n_residual_points=None,
                                        n_model_points=None)
    assert est.settings.bank_sizes == (3, 8, 9)
    sizes_seen, real = [], doe.solver_bank

    def spy(model_kps, pred_kps, sizes=doe.MINIMAL_BANK):
        sizes_seen.append(sizes)
        return real(model_kps, pred_kps, sizes)
    monkeypatch.setattr(doe, "solver_bank", spy)
    out = est.estimate(rgb, depth, K, masks)
    assert sizes_seen == [(3, 8, 9)]
    for obj_id, (R, t, _) in out.items():
        T = poses[obj_id]
        pts = np.array(est.objects[obj_id].model_points)
        assert metrics.adds(R, t, T[:3, :3], T[:3, 3], pts) < 0.02
    for bad in ([2, 3], [3, 3], []):
        with pytest.raises(ConfigError, match="bank sizes"):
            EstimatorSettings(bank_sizes=bad)
    default = EstimatorSettings()
    assert default.bank_sizes is None and default.bank(9) == doe.inference_bank(9)
    assert default.n_residual_points is None and default.n_model_points is None


def test_residual_points_option():
    from rede.core.errors import UserError
    from rede.evaluate import residual_point_settings
    assert residual_point_settings("all") == {"n_residual_points": None, "n_model_points": None}
    assert residual_point_settings("64") == {"n_residual_points": 64, "n_model_points": 128}
    for bad in ("0", "-3", "some"):
        with pytest.raises(UserError, match="--residual-points"):
            residual_point_settings(bad)


def test_estimate_batch_matches_the_frame_api(root, estimator):
    """The frame API and the batch API are one code path: same crops -> same poses."""
    from rede.data import crop_and_sample
    rgb, depth, K, masks, _ = load_frame(root)
    crops, ids = [], []
    for obj_id, m in masks.items():
        rng = np.random.default_rng(np.random.SeedSequence([estimator.settings.seed, obj_id]))
        crops.append(crop_and_sample(rgb, depth, m, K, estimator.data_cfg, rng))
        ids.append(obj_id)
    batch = {k: torch.from_numpy(np.stack([c[k] for c in crops]))
             for k in ("rgb", "points", "choose")}
    batch["obj_id"] = torch.tensor(ids)
    est = estimator.estimate_batch(batch)
    out = estimator.estimate(rgb, depth, K, masks)
    for i, obj_id in enumerate(ids):
        np.testing.assert_allclose(out[obj_id][0], est.R[i].double().numpy(), atol=1e-6)
        np.testing.assert_allclose(out[obj_id][1], est.t[i].double().numpy(), atol=1e-6)
    with pytest.raises(InputError, match="not in the checkpoint"):
        estimator.estimate_batch({**batch, "obj_id": torch.tensor([1, 7])})
