"""Ensembles: the DOE bank pooling several networks' fits, REDEEnsemble, and the packed
checkpoint that PoseEstimator.from_checkpoint runs as one."""
import numpy as np
import pytest
import torch

from rede.api import PoseEstimator
from rede.checkpoint import CheckpointError, ensemble_copy, load_checkpoint
from rede.doe import estimate_pose, n_candidates
from rede.network import NetworkConfig, REDEEnsemble, REDENet
from tests.fixtures import rede as fixtures_rede
from tests.fixtures.rede import load_frame


def _votes(B=3, N=40, K=9, seed=0, noise=0.004):
    """Scene points of a random cloud under a known pose, and noisy votes for its keypoints."""
    g = torch.Generator().manual_seed(seed)
    model_pts = torch.randn(B, 200, 3, generator=g, dtype=torch.float64) * torch.tensor(
        [0.05, 0.03, 0.02], dtype=torch.float64)
    model_kps = model_pts[:, :K].clone()
    import roma
    R = roma.random_rotmat(B, dtype=torch.float64)
    t = torch.tensor([0.0, 0.0, 0.6], dtype=torch.float64).expand(B, 3)
    scene = torch.einsum("bij,bnj->bni", R, model_pts[:, 50:50 + N]) + t.unsqueeze(1)
    kps = torch.einsum("bij,bkj->bki", R, model_kps) + t.unsqueeze(1)
    offsets = kps.unsqueeze(1) - scene.unsqueeze(2)
    offsets = offsets + noise * torch.randn(offsets.shape, generator=g, dtype=torch.float64)
    conf = torch.full((B, N, K), 1.0 / N, dtype=torch.float64)
    return scene, offsets, conf, model_kps, model_pts, R


def test_ensemble_of_identical_members_gives_the_single_pose():
    scene, off, conf, mk, mp, _ = _votes()
    one = estimate_pose(scene, off, conf, mk, mp, temperature=1e-4)
    two = estimate_pose(scene, torch.stack([off, off]), torch.stack([conf, conf]), mk, mp,
                        temperature=1e-4)
    assert two.candidates_R.shape[1] == 2 * one.candidates_R.shape[1] == 2 * n_candidates(9)
    torch.testing.assert_close(two.R, one.R)
    torch.testing.assert_close(two.t, one.t)
    torch.testing.assert_close(two.keypoints, one.keypoints)


def test_ensemble_bank_pools_each_members_fits_and_picks_the_better_member():
    scene, good, conf, mk, mp, R_gt = _votes(seed=1, noise=0.001)
    _, bad, _, _, _, _ = _votes(seed=1, noise=0.03)           # same scene, far noisier votes
    a = estimate_pose(scene, good, conf, mk, mp, temperature=1e-4)
    b = estimate_pose(scene, bad, conf, mk, mp, temperature=1e-4)
    ens = estimate_pose(scene, torch.stack([bad, good]), torch.stack([conf, conf]), mk, mp,
                        temperature=1e-4)
    torch.testing.assert_close(ens.candidates_R, torch.cat([b.candidates_R, a.candidates_R], 1))
    torch.testing.assert_close(ens.residuals, torch.cat([b.residuals, a.residuals], 1))
    torch.testing.assert_close(ens.keypoints, (a.keypoints + b.keypoints) / 2)
    # the residual prefers the good member's fits: the pooled pose is as good as its best
    err = lambda e: torch.linalg.matrix_norm(e.R - R_gt)                 # noqa: E731
    assert (err(ens) <= err(b) + 1e-9).all()
    assert ens.weights[:, ens.weights.shape[1] // 2:].sum(-1).min() > 0.5
    svd = estimate_pose(scene, torch.stack([bad, good]), torch.stack([conf, conf]), mk, mp,
                        method="svd")
    torch.testing.assert_close(svd.keypoints, ens.keypoints)


def test_estimate_pose_rejects_offsets_of_other_shapes():
    scene, off, conf, mk, mp, _ = _votes()
    with pytest.raises(ValueError, match="offsets"):
        estimate_pose(scene, off[:, :10], conf, mk, mp)
    with pytest.raises(ValueError, match="offsets"):
        estimate_pose(scene, off[None, None], conf, mk, mp)


def test_redeensemble_stacks_members_and_checks_them():
    cfg = NetworkConfig(preset="light", n_objects=2)
    torch.manual_seed(0)
    a, b = REDENet(cfg).eval(), REDENet(cfg).eval()
    ens = REDEEnsemble([a, b]).eval()
    rgb = torch.rand(2, 3, 64, 64)
    pts = torch.randn(2, 20, 3) * 0.03
    choose = torch.randint(0, 64 * 64, (2, 20))
    obj = torch.tensor([0, 1])
    with torch.no_grad():
        out, oa, ob = ens(rgb, pts, choose, obj), a(rgb, pts, choose, obj), b(rgb, pts, choose, obj)
    assert out["offsets"].shape == (2, 2, 20, 9, 3) and out["conf"].shape == (2, 2, 20, 9)
    torch.testing.assert_close(out["offsets"][1], ob["offsets"])
    torch.testing.assert_close(out["conf"][0], oa["conf"])
    torch.testing.assert_close(out["embedding"], oa["embedding"])
    with pytest.raises(ValueError, match="at least 2"):
        REDEEnsemble([a])
    other = REDENet(NetworkConfig(preset="light", n_objects=3))
    with pytest.raises(ValueError, match="differ"):
        REDEEnsemble([a, other])


@pytest.fixture(scope="module")
def ckpt(root, tmp_path_factory):
    out = tmp_path_factory.mktemp("run")
    fixtures_rede.train_tiny(root, out)
    return out / "last.pt"


def _perturbed(ckpt, path, scale=0.05, seed=0):
    state = load_checkpoint(ckpt)
    g = torch.Generator().manual_seed(seed)
    state["model"] = {k: (v + scale * v.std().nan_to_num() * torch.randn(v.shape, generator=g)
                          if v.is_floating_point() and v.numel() > 1 else v)
                      for k, v in state["model"].items()}
    torch.save(state, path)
    return path


def test_packed_ensemble_checkpoint_runs_as_one_estimator(root, ckpt, tmp_path):
    other = _perturbed(ckpt, tmp_path / "other.pt")
    packed = ensemble_copy([ckpt, other], tmp_path / "ens.pt")
    state = load_checkpoint(packed)
    assert state["optimizer"] is None and len(state["ensemble"]) == 1
    pe = PoseEstimator.from_checkpoint(packed)
    assert isinstance(pe.model, REDEEnsemble) and len(pe.model.members) == 2
    rgb, depth, K, masks, _ = load_frame(root)
    out = pe.estimate(rgb, depth, K, masks)
    assert set(out) == set(masks)
    for R, t, score in out.values():
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-5)
        assert np.isfinite(t).all() and 0 < score <= 1
    # an ensemble of a checkpoint with itself is that checkpoint
    same = PoseEstimator.from_checkpoint(ensemble_copy([ckpt, ckpt], tmp_path / "same.pt"))
    single = PoseEstimator.from_checkpoint(ckpt)
    a, b = same.estimate(rgb, depth, K, masks), single.estimate(rgb, depth, K, masks)
    for obj_id in a:
        np.testing.assert_allclose(a[obj_id][0], b[obj_id][0], atol=1e-6)
        np.testing.assert_allclose(a[obj_id][1], b[obj_id][1], atol=1e-7)


def test_ensemble_copy_rejects_what_cannot_be_pooled(ckpt, tmp_path):
    with pytest.raises(CheckpointError, match="at least 2"):
        ensemble_copy([ckpt], tmp_path / "x.pt")
    state = load_checkpoint(ckpt)
    state["network"] = {**state["network"], "emb_dim": state["network"]["emb_dim"] * 2}
    torch.save(state, tmp_path / "wide.pt")
    with pytest.raises(CheckpointError, match="wide.pt.*network configuration"):
        ensemble_copy([ckpt, tmp_path / "wide.pt"], tmp_path / "x.pt")
    packed = ensemble_copy([ckpt, ckpt], tmp_path / "ens.pt")
    with pytest.raises(CheckpointError, match="ensemble already"):
        ensemble_copy([ckpt, packed], tmp_path / "x.pt")
    with pytest.raises(CheckpointError, match="ensemble already"):       # first, too
        ensemble_copy([packed, ckpt], tmp_path / "x.pt")
    assert not (tmp_path / "x.pt").exists()


def test_init_from_an_ensemble_starts_from_its_first_member(ckpt, tmp_path, caplog):
    from rede.checkpoint import object_table_from_dict
    from rede.core.config import from_dict
    from rede.train import _init_weights

    packed = ensemble_copy([ckpt, _perturbed(ckpt, tmp_path / "other.pt")], tmp_path / "e.pt")
    state = load_checkpoint(packed)
    model = REDENet(from_dict(NetworkConfig, state["network"], "network"))
    with caplog.at_level("WARNING", logger="rede.train"):
        _init_weights(model, packed, object_table_from_dict(state["objects"]))
    assert "first member" in caplog.text
    for k, v in model.state_dict().items():
        torch.testing.assert_close(v, state["model"][k])
