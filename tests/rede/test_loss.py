import math

import pytest
import roma
import torch

from rede.loss import (
    LossConfig,
    keypoint_offsets,
    offset_loss,
    pose_terms,
    rede_loss,
    rotation_distance,
    symmetric_rotation_distance,
)


def _rz(deg):
    return roma.rotvec_to_rotmat(torch.tensor([0.0, 0.0, math.radians(deg)]))


def _cylinder(n_angles=36, n_heights=5, radius=0.04, height=0.1):
    """Surface points of a cylinder around z, on a grid invariant under 10-degree turns."""
    a = torch.arange(n_angles) * (2 * math.pi / n_angles)
    z = torch.linspace(-height / 2, height / 2, n_heights)
    side = torch.stack([radius * a.cos()[:, None].expand(-1, n_heights),
                        radius * a.sin()[:, None].expand(-1, n_heights),
                        z.expand(n_angles, -1)], dim=-1).reshape(-1, 3)
    return side


def _box(center=(0.0, 0.0, 0.0)):
    """An asymmetric-looking box (0.1 x 0.06 x 0.03 m) grid, symmetric under 180 deg about z."""
    g = torch.meshgrid(torch.linspace(-0.05, 0.05, 5), torch.linspace(-0.03, 0.03, 4),
                       torch.linspace(-0.015, 0.015, 3), indexing="ij")
    return torch.stack(g, -1).reshape(-1, 3) + torch.tensor(center)


def _random_pose(seed):
    g = torch.Generator().manual_seed(seed)
    return roma.rotvec_to_rotmat(torch.randn(3, generator=g)), torch.randn(3, generator=g) * 0.1


def test_perfect_prediction_costs_nothing_and_has_finite_gradients():
    g = torch.Generator().manual_seed(0)
    B, N, K = 3, 50, 9
    targets = torch.randn(B, N, K, 3, generator=g) * 0.05
    offsets = targets.clone().requires_grad_(True)
    rotvec = torch.randn(B, 3, generator=g)
    R_gt, t_gt = roma.rotvec_to_rotmat(rotvec), torch.randn(B, 3, generator=g)
    rv = rotvec.clone().requires_grad_(True)
    t = t_gt.clone().requires_grad_(True)
    model = _cylinder().expand(B, -1, -1)
    out = rede_loss(offsets, targets, roma.rotvec_to_rotmat(rv), t, R_gt, t_gt,
                    torch.tensor([False, True, True]), model)
    for key in ("total", "offset", "pose", "trans", "rot"):
        assert out[key].shape == () and float(out[key].detach()) < 1e-5, key
    out["total"].backward()
    for grad in (offsets.grad, rv.grad, t.grad):
        assert torch.isfinite(grad).all()


def test_smooth_l1_quadratic_below_threshold_linear_above():
    pred = torch.zeros(1, 1, 1, 3)
    target = torch.tensor([0.01, -0.03, 0.2]).view(1, 1, 1, 3)
    beta = 0.05
    want = (0.5 * 0.01 ** 2 / beta + 0.5 * 0.03 ** 2 / beta + (0.2 - 0.5 * beta)) / 3
    assert float(offset_loss(pred, target, beta)) == pytest.approx(want, rel=1e-5)
    assert float(offset_loss(pred, target, 0.0)) == pytest.approx((0.01 + 0.03 + 0.2) / 3, rel=1e-5)
    # the published default (sigma = 1): half the squared error for errors under a metre
    assert float(offset_loss(pred, target, 1.0)) == pytest.approx(
        0.5 * (0.01 ** 2 + 0.03 ** 2 + 0.2 ** 2) / 3, rel=1e-5)
    with pytest.raises(ValueError):
        offset_loss(pred, target[..., :2], beta)


def test_total_combines_terms_with_alpha_and_beta():
    R_gt, t_gt = _random_pose(1)
    R, t = R_gt @ _rz(30), t_gt + torch.tensor([0.02, 0.0, 0.0])
    off = torch.full((1, 10, 9, 3), 0.1)
    cfg = LossConfig(alpha=0.5, beta=2.0, smooth_l1_beta=0.0)
    out = rede_loss(off, torch.zeros_like(off), R[None], t[None], R_gt[None], t_gt[None],
                    torch.tensor([False]), _box()[None], cfg)
    rot = 2 * math.sqrt(2) * math.sin(math.radians(15))  # |R - I|_F for a 30 degree turn
    assert float(out["rot"]) == pytest.approx(rot, rel=1e-4)
    assert float(out["trans"]) == pytest.approx(0.02, rel=1e-4)
    assert float(out["offset"]) == pytest.approx(0.1, rel=1e-5)
    assert float(out["total"]) == pytest.approx(0.1 + 2.0 * (0.02 + 0.5 * rot), rel=1e-4)
    off_only = rede_loss(off, torch.zeros_like(off), None, None, R_gt[None], t_gt[None],
                         torch.tensor([False]), _box()[None], LossConfig(use_pose_loss=False))
    assert float(off_only["total"]) == pytest.approx(float(off_only["offset"]))
    with pytest.raises(ValueError, match="pose"):
        rede_loss(off, torch.zeros_like(off), None, None, R_gt[None], t_gt[None],
                  torch.tensor([False]), _box()[None])


def test_cylinder_turned_about_its_axis_is_free_only_when_symmetric():
    R_gt, t_gt = _random_pose(2)
    rv = roma.rotmat_to_rotvec(R_gt @ _rz(90)).requires_grad_(True)
    t = t_gt.clone().requires_grad_(True)
    R = roma.rotvec_to_rotmat(rv)
    model = _cylinder()[None]
    trans, rot = pose_terms(R[None].expand(2, -1, -1), t[None].expand(2, -1), R_gt.expand(2, 3, 3),
                            t_gt.expand(2, 3), torch.tensor([True, False]), model.expand(2, -1, -1))
    assert float(rot[0].detach()) < 1e-4 and float(trans[0].detach()) < 1e-6  # symmetric: ~0
    assert float(rot[1].detach()) == pytest.approx(2.0, rel=1e-4)  # asymmetric: |Rz(90)-I|_F
    (trans + 0.01 * rot).sum().backward()
    assert torch.isfinite(rv.grad).all() and torch.isfinite(t.grad).all()
    # a tilt of the axis is still punished by the symmetric form
    tilt = R_gt @ roma.rotvec_to_rotmat(torch.tensor([math.radians(20), 0.0, 0.0]))
    _, rot_tilt = pose_terms(tilt[None], t_gt[None], R_gt[None], t_gt[None],
                             torch.tensor([True]), model)
    assert float(rot_tilt) > 0.1


def test_symmetric_rotation_term_is_scaled_like_the_frobenius_term():
    # cube vertices: isotropic second moment, and nearest neighbours are the true
    # correspondences for a small turn, so both forms must agree exactly
    cube = torch.cartesian_prod(*[torch.tensor([-0.05, 0.05])] * 3)[None]
    R_gt, _ = _random_pose(3)
    R = R_gt @ roma.rotvec_to_rotmat(torch.tensor([0.05, -0.08, 0.1]))
    torch.testing.assert_close(symmetric_rotation_distance(R[None], R_gt[None], cube),
                               rotation_distance(R[None], R_gt[None]), atol=1e-5, rtol=1e-4)


def test_discrete_symmetry_transforms_with_off_centre_model():
    c = torch.tensor([0.05, 0.02, 0.0])
    model = _box(tuple(c.tolist()))[None]
    # 180 degrees about the z axis through the centroid c: m -> Rz m + (c - Rz c)
    S = torch.eye(4)
    S[:3, :3] = _rz(180)
    S[:3, 3] = c - _rz(180) @ c
    syms = torch.stack([torch.eye(4), S])[None]
    R_gt, t_gt = _random_pose(4)
    R, t = R_gt @ S[:3, :3], t_gt + R_gt @ S[:3, 3]  # the same set of scene points
    args = (R[None], t[None], R_gt[None], t_gt[None])
    trans, rot = pose_terms(*args, torch.tensor([True]), model, sym_transforms=syms)
    assert float(trans) < 1e-6 and float(rot) < 1e-5
    trans_nn, rot_nn = pose_terms(*args, torch.tensor([True]), model)  # nearest-neighbour form
    assert float(trans_nn) < 1e-6 and float(rot_nn) < 1e-5
    trans_a, rot_a = pose_terms(*args, torch.tensor([False]), model, sym_transforms=syms)
    assert float(rot_a) == pytest.approx(2 * math.sqrt(2), rel=1e-4)
    assert float(trans_a) == pytest.approx(float((R_gt @ S[:3, 3]).norm()), rel=1e-4)
    # a quarter turn is not a symmetry of the box: both forms still see an error
    Rq = R_gt @ _rz(90)
    _, rot_q = pose_terms(Rq[None], t_gt[None], R_gt[None], t_gt[None], torch.tensor([True]),
                          model, sym_transforms=syms)
    _, rot_q_nn = pose_terms(Rq[None], t_gt[None], R_gt[None], t_gt[None], torch.tensor([True]),
                             model)
    assert float(rot_q) == pytest.approx(2.0, rel=1e-4) and float(rot_q_nn) > 0.3


def test_masked_transforms_are_ignored_and_identity_only_sets_use_nearest_neighbours():
    model = _box()[None]
    R_gt, t_gt = _random_pose(5)
    R = R_gt @ _rz(90)
    args = (R[None], t_gt[None], R_gt[None], t_gt[None], torch.tensor([True]), model)
    bogus = torch.eye(4)
    bogus[:3, :3] = _rz(90)  # would make the wrong pose look right
    syms = torch.stack([torch.eye(4), bogus])[None]
    _, rot_used = pose_terms(*args, sym_transforms=syms)
    assert float(rot_used) < 1e-5
    _, rot_masked = pose_terms(*args, sym_transforms=syms, sym_mask=torch.tensor([[True, False]]))
    _, rot_nn = pose_terms(*args)
    torch.testing.assert_close(rot_masked, rot_nn)
    assert float(rot_nn) > 0.3


def test_batch_terms_equal_per_sample_terms():
    B = 4
    poses = [_random_pose(10 + i) for i in range(B)]
    R_gt = torch.stack([p[0] for p in poses])
    t_gt = torch.stack([p[1] for p in poses])
    R = R_gt @ roma.rotvec_to_rotmat(torch.randn(B, 3, generator=torch.Generator().manual_seed(0)) * 0.3)
    t = t_gt + 0.01
    sym = torch.tensor([True, False, True, False])
    model = torch.stack([_cylinder(12, 5), _cylinder(12, 5), _box(), _box()])  # 60 points each
    trans, rot = pose_terms(R, t, R_gt, t_gt, sym, model)
    for i in range(B):
        ti, ri = pose_terms(R[i:i + 1], t[i:i + 1], R_gt[i:i + 1], t_gt[i:i + 1], sym[i:i + 1],
                            model[i:i + 1])
        torch.testing.assert_close(trans[i:i + 1], ti)
        torch.testing.assert_close(rot[i:i + 1], ri)


def test_config_rejects_negative_weights():
    with pytest.raises(ValueError, match="alpha"):
        LossConfig(alpha=-1.0)


def test_symmetric_offset_loss_takes_the_closest_equivalent_pose():
    import roma

    from rede.loss import offset_loss, symmetric_offset_loss

    g = torch.Generator().manual_seed(0)
    B, N, K = 3, 50, 9
    kps = torch.randn(B, K, 3, generator=g, dtype=torch.float64) * 0.05
    R_gt = roma.random_rotmat(B, generator=g, dtype=torch.float64)
    t_gt = torch.tensor([0.0, 0.0, 0.8], dtype=torch.float64).expand(B, 3)
    pts = torch.randn(B, N, 3, generator=g, dtype=torch.float64) * 0.03 + t_gt[:, None]
    flip = torch.eye(4, dtype=torch.float64)
    flip[0, 0] = flip[1, 1] = -1.0                           # a half turn about z
    T = torch.stack([torch.eye(4, dtype=torch.float64), flip]).expand(B, 2, 4, 4)
    mask = torch.tensor([[True, True], [True, True], [True, False]])
    flipped = (kps @ flip[:3, :3].T) @ R_gt.transpose(1, 2) + t_gt[:, None]
    straight = kps @ R_gt.transpose(1, 2) + t_gt[:, None]
    offsets = flipped[:, None] - pts[:, :, None]             # votes for the flipped pose
    targets = straight[:, None] - pts[:, :, None]
    per = symmetric_offset_loss(offsets, pts, kps, R_gt, t_gt, T, mask, 0.01)
    # samples 0 and 1 may take the flip (no loss); sample 2 has no symmetry
    plain = torch.stack([offset_loss(offsets[i:i + 1], targets[i:i + 1], 0.01)
                         for i in range(B)])
    assert plain.min() > 0.01
    torch.testing.assert_close(per, plain[2] / 3)
    # identity-only rows give the plain loss
    only_id = torch.tensor([[True, False]] * B)
    torch.testing.assert_close(symmetric_offset_loss(offsets, pts, kps, R_gt, t_gt, T, only_id,
                                                     0.01), offset_loss(offsets, targets, 0.01))


def test_keypoint_offsets_point_from_each_point_to_each_posed_keypoint():
    g = torch.Generator().manual_seed(1)
    B, N, K = 4, 7, 9
    kps = torch.randn(B, K, 3, generator=g, dtype=torch.float64) * 0.05
    R = roma.random_rotmat(B, generator=g, dtype=torch.float64)
    t = torch.randn(B, 3, generator=g, dtype=torch.float64) + torch.tensor([0.0, 0.0, 1.0],
                                                                            dtype=torch.float64)
    pts = torch.randn(B, N, 3, generator=g, dtype=torch.float64) * 0.03 + t[:, None]
    out = keypoint_offsets(kps, R, t, pts)
    assert out.shape == (B, N, K, 3)
    for b in range(B):
        for n in range(N):
            for k in range(K):
                torch.testing.assert_close(out[b, n, k], R[b] @ kps[b, k] + t[b] - pts[b, n])
    # one sample without a batch dimension: the same values
    torch.testing.assert_close(keypoint_offsets(kps[2], R[2], t[2], pts[2]), out[2])


def _symmetric_offset_loss_through_every_set(offsets, points, keypoints, R_gt, t_gt, T, mask,
                                             beta):
    """The definition, differentiated through all S target sets at once."""
    kp_s = keypoints.unsqueeze(1) @ T[..., :3, :3].transpose(-1, -2) + T[..., None, :3, 3]
    posed = kp_s @ R_gt.unsqueeze(1).transpose(-1, -2) + t_gt[:, None, None]
    targets = posed.unsqueeze(2) - points[:, None, :, None]
    per = torch.nn.functional.smooth_l1_loss(offsets.unsqueeze(1).expand_as(targets), targets,
                                             beta=beta, reduction="none").mean(dim=(2, 3, 4))
    return torch.where(mask, per, torch.full_like(per, torch.inf)).min(dim=1).values.mean()


def test_symmetric_offset_loss_has_the_gradient_of_its_definition():
    import roma

    from rede.loss import symmetric_offset_loss

    g = torch.Generator().manual_seed(1)
    B, N, K, S = 6, 40, 9, 12
    kps = torch.randn(B, K, 3, generator=g, dtype=torch.float64) * 0.05
    R_gt = roma.random_rotmat(B, generator=g, dtype=torch.float64)
    t_gt = torch.tensor([0.0, 0.0, 0.8], dtype=torch.float64).expand(B, 3)
    pts = torch.randn(B, N, 3, generator=g, dtype=torch.float64) * 0.03 + t_gt[:, None]
    T = torch.eye(4, dtype=torch.float64).repeat(B, S, 1, 1)
    T[:, 1:, :3, :3] = roma.random_rotmat(B * (S - 1), generator=g,
                                          dtype=torch.float64).view(B, S - 1, 3, 3)
    mask = torch.zeros(B, S, dtype=torch.bool)
    mask[:, 0] = True
    mask[0], mask[1, :3], mask[4, :2] = True, True, True     # rows 2, 3, 5: no symmetry
    votes = (kps @ T[:, 5, :3, :3].transpose(1, 2)) @ R_gt.transpose(1, 2) + t_gt[:, None]
    offsets = votes[:, None] - pts[:, :, None] \
        + torch.randn(B, N, K, 3, generator=g, dtype=torch.float64) * 0.01
    a = offsets.clone().requires_grad_()
    b = offsets.clone().requires_grad_()
    got = symmetric_offset_loss(a, pts, kps, R_gt, t_gt, T, mask, 0.01)
    want = _symmetric_offset_loss_through_every_set(b, pts, kps, R_gt, t_gt, T, mask, 0.01)
    got.backward()
    want.backward()
    torch.testing.assert_close(got, want)
    torch.testing.assert_close(a.grad, b.grad)
    assert a.grad.abs().sum() > 0


def test_confidence_loss_trains_only_the_confidences_towards_accurate_votes():
    from rede.loss import confidence_loss
    torch.manual_seed(0)
    B, N, K = 2, 6, 3
    points = torch.randn(B, N, 3)
    truth = torch.randn(B, K, 3)
    kp_targets = truth.unsqueeze(1) - points.unsqueeze(-2)        # exact votes everywhere
    offsets = kp_targets.clone()
    offsets[:, :3] += 0.05                                        # half the points vote 5 cm off
    offsets.requires_grad_(True)
    logits = torch.zeros(B, N, K, requires_grad=True)
    conf = torch.sigmoid(logits)
    loss = confidence_loss(points, offsets, conf, kp_targets, torch.zeros(B, dtype=torch.bool))
    loss.backward()
    assert offsets.grad is None or float(offsets.grad.abs().sum()) == 0.0   # votes detached
    g = logits.grad
    assert bool((g[:, :3] > 0).all()) and bool((g[:, 3:] < 0).all())   # descent favours good votes
    assert float(loss.detach()) == pytest.approx(0.05 * 3 ** 0.5 / 2, rel=1e-3)


def test_confidence_loss_skips_symmetric_samples_and_joins_the_total():
    from rede.loss import LossConfig, confidence_loss, rede_loss
    points = torch.zeros(1, 4, 3)
    kp_targets = torch.ones(1, 4, 2, 3)
    offsets = kp_targets + 0.1
    conf = torch.full((1, 4, 2), 0.25, requires_grad=True)
    zero = confidence_loss(points, offsets, conf, kp_targets, torch.ones(1, dtype=torch.bool))
    assert float(zero) == 0.0
    # still in the confidences' graph, with a zero gradient (DDP needs every parameter used)
    zero.backward()
    assert conf.grad is not None and not conf.grad.any()
    conf = conf.detach()
    cfg = LossConfig(use_pose_loss=False, confidence_weight=2.0)
    out = rede_loss(offsets, kp_targets, None, None, torch.eye(3)[None], torch.zeros(1, 3),
                    torch.zeros(1, dtype=torch.bool), torch.zeros(1, 5, 3), cfg,
                    points=points, conf=conf)
    assert float(out["confidence"]) == pytest.approx(0.1 * 3 ** 0.5, rel=5e-3)
    assert float(out["total"]) == pytest.approx(float(out["offset"] + 2.0 * out["confidence"]))
    with pytest.raises(ValueError, match="confidence"):
        rede_loss(offsets, kp_targets, None, None, torch.eye(3)[None], torch.zeros(1, 3),
                  torch.zeros(1, dtype=torch.bool), torch.zeros(1, 5, 3), cfg)


@pytest.mark.parametrize("confidence_weight", [0.0, 1.0])
@pytest.mark.parametrize("symmetric_row", [False, True])
def test_rede_loss_computes_the_targets_it_reads(confidence_weight, symmetric_row):
    """``kp_targets=None`` with ``offset_symmetries``: the same losses as the targets passed
    in, whichever term reads them (the plain offset loss when no row has a symmetry, the
    confidence loss); without the symmetries it is an error."""
    g = torch.Generator().manual_seed(3)
    B, N, K = 3, 20, 4
    points = torch.randn(B, N, 3, generator=g) * 0.03 + torch.tensor([0.0, 0.0, 0.7])
    kps = torch.randn(B, K, 3, generator=g) * 0.05
    R_gt = roma.rotvec_to_rotmat(torch.randn(B, 3, generator=g))
    t_gt = torch.tensor([0.0, 0.0, 0.7]).expand(B, 3)
    targets = keypoint_offsets(kps, R_gt, t_gt, points)
    offsets = targets + 0.01 * torch.randn(targets.shape, generator=g)
    conf = torch.rand(B, N, K, generator=g)
    T = torch.eye(4).expand(B, 2, 4, 4).clone()
    T[:, 1, :3, :3] = roma.rotvec_to_rotmat(torch.tensor([0.0, 0.0, 3.14159]))
    mask = torch.tensor([[True, symmetric_row]] * B)
    sym = {"points": points, "keypoints": kps, "transforms": T, "mask": mask}
    cfg = LossConfig(use_pose_loss=False, confidence_weight=confidence_weight,
                     smooth_l1_beta=0.01)
    args = (None, None, R_gt, t_gt, torch.zeros(B, dtype=torch.bool), torch.zeros(B, 5, 3), cfg)
    kw = dict(offset_symmetries=sym, points=points, conf=conf)
    want = rede_loss(offsets, targets, *args, **kw)
    got = rede_loss(offsets, None, *args, **kw)
    for key in ("total", "offset", "confidence"):
        torch.testing.assert_close(got[key], want[key])
    with pytest.raises(ValueError, match="offset_symmetries"):
        rede_loss(offsets, None, *args, points=points, conf=conf)
