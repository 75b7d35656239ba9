"""Gradients reach every network parameter through the whole estimator (network -> DOE ->
REDE loss), finite and non-zero, also when the model keypoints are degenerate."""
import pytest
import torch

from rede.api import EstimatorSettings, predict_pose
from rede.loss import LossConfig, rede_loss
from rede.network import NetworkConfig, REDENet


def _batch(B=3, N=64, S=32, M=80, seed=0):
    g = torch.Generator().manual_seed(seed)
    model_points = (torch.rand(B, M, 3, generator=g) - 0.5) * 0.1
    R_gt = torch.linalg.qr(torch.randn(B, 3, 3, generator=g))[0]
    R_gt = R_gt * torch.det(R_gt).sign()[:, None, None]
    t_gt = torch.tensor([0.0, 0.0, 0.8]) + 0.05 * torch.randn(B, 3, generator=g)
    points = model_points[:, :N] @ R_gt.transpose(1, 2) + t_gt[:, None]
    return {"rgb": torch.randn(B, 3, S, S, generator=g), "points": points,
            "choose": torch.randint(0, S * S, (B, N), generator=g),
            "obj_index": torch.tensor([0, 1, 0][:B]), "model_points": model_points,
            "R": R_gt, "t": t_gt}


@pytest.mark.parametrize("keypoints", ["spread", "collinear", "coincident"])
@pytest.mark.parametrize("method", ["doe", "svd"])
def test_every_parameter_gets_a_finite_nonzero_gradient(keypoints, method):
    torch.manual_seed(0)
    net = REDENet(NetworkConfig(preset="light", n_objects=2))
    b = _batch()
    B, K = b["points"].shape[0], net.cfg.num_keypoints
    if keypoints == "spread":
        kps = b["model_points"][:, :K]
    elif keypoints == "collinear":
        kps = torch.linspace(-0.05, 0.05, K)[None, :, None] * torch.tensor([1.0, 0.5, 0.2])
        kps = kps.expand(B, K, 3).clone()
    else:
        kps = torch.zeros(B, K, 3)
    settings = EstimatorSettings(method=method, n_residual_points=32, n_model_points=48)
    out, est = predict_pose(net, b["rgb"], b["points"], b["choose"], b["obj_index"], kps,
                            b["model_points"], settings, torch.Generator().manual_seed(1))
    targets = (kps @ b["R"].transpose(1, 2) + b["t"][:, None])[:, None] - b["points"][:, :, None]
    loss = rede_loss(out["offsets"], targets, est.R, est.t, b["R"], b["t"],
                     torch.zeros(B, dtype=torch.bool), b["model_points"], LossConfig())
    loss["total"].backward()
    assert torch.isfinite(est.R).all() and torch.isfinite(est.t).all()
    for name, p in net.named_parameters():
        # per-object heads: the rows of an object absent from the batch get no gradient
        assert p.grad is not None, name
        assert torch.isfinite(p.grad).all(), name
        assert p.grad.abs().sum() > 0, name
