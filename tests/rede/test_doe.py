"""The DOE pose core: Kabsch, solver bank, residuals, aggregation, estimate_pose, RANSAC."""
import itertools

import numpy as np
import pytest
import roma
import torch
import trimesh
from scipy.spatial import cKDTree

from rede import doe
from rede.core.errors import UserError
from rede.geometry import transform_points

K = 9


def _fps(P: np.ndarray, k: int) -> np.ndarray:
    idx = [0]
    d = np.linalg.norm(P - P[0], axis=1)
    for _ in range(k - 1):
        i = int(d.argmax())
        idx.append(i)
        d = np.minimum(d, np.linalg.norm(P - P[i], axis=1))
    return P[idx]


@pytest.fixture(scope="module")
def box():
    """A 10 x 6 x 4 cm box: 1000 model points, 9 FPS keypoints, a mesh to sample scenes from."""
    mesh = trimesh.creation.box((0.10, 0.06, 0.04))
    model = trimesh.sample.sample_surface(mesh, 1000, seed=0)[0]
    return mesh, model, _fps(model, K)


def _case(box, seed, dtype=torch.float64, n_scene=300, kp_noise=0.0, n_outliers=0,
          vote_noise=0.0):
    """One object: scene points (surface samples + 1 mm noise), exact or perturbed votes."""
    mesh, model, kps = box
    g = torch.Generator().manual_seed(seed)
    R = roma.random_rotmat(1, generator=g, dtype=torch.float64)
    t = torch.tensor([[0.1, -0.05, 0.6]], dtype=torch.float64) + 0.05 * torch.randn(
        1, 3, generator=g, dtype=torch.float64)
    scene = torch.as_tensor(trimesh.sample.sample_surface(mesh, n_scene, seed=seed + 100)[0])
    scene = transform_points(R, t, scene[None]) + 0.001 * torch.randn(
        1, n_scene, 3, generator=g, dtype=torch.float64)
    M, Kp = torch.as_tensor(model)[None], torch.as_tensor(kps)[None]
    pk = transform_points(R, t, Kp) + kp_noise * torch.randn(1, K, 3, generator=g,
                                                            dtype=torch.float64)
    out = torch.randperm(K, generator=g)[:n_outliers]
    dirs = torch.randn(n_outliers, 3, generator=g, dtype=torch.float64)
    pk[0, out] += 0.05 * dirs / dirs.norm(dim=-1, keepdim=True)
    offsets = pk[:, None] - scene[:, :, None] + vote_noise * torch.randn(
        1, n_scene, K, 3, generator=g, dtype=torch.float64)
    conf = torch.full((1, n_scene, K), 1.0 / n_scene, dtype=torch.float64)
    cast = lambda x: x.to(dtype)  # noqa: E731
    return dict(points=cast(scene), offsets=cast(offsets), conf=cast(conf), model_kps=cast(Kp),
                model_points=cast(M)), R.to(dtype), t.to(dtype), out


def _rot_err(Ra, Rb):
    return roma.rotmat_geodesic_distance(Ra.double(), Rb.double())


# ----------------------------------------------------------------------------------- kabsch

def test_kabsch_weighted_recovers_pose_and_ignores_zero_weight():
    g = torch.Generator().manual_seed(0)
    A = torch.randn(4, 12, 3, generator=g, dtype=torch.float64)
    R = roma.random_rotmat(4, generator=g, dtype=torch.float64)
    t = torch.randn(4, 3, generator=g, dtype=torch.float64)
    B = transform_points(R, t, A)
    B[:, :3] += 1.0                                   # corrupted rows get weight 0
    w = torch.ones(4, 12, dtype=torch.float64)
    w[:, :3] = 0
    Re, te = doe.kabsch(A, B, w)
    assert _rot_err(Re, R).max() < 1e-10 and (te - t).abs().max() < 1e-10
    Ru, _ = doe.kabsch(A, B)                          # without weights it is pulled away
    assert _rot_err(Ru, R).min() > 1e-3


def test_kabsch_fixes_reflection():
    g = torch.Generator().manual_seed(1)
    A = torch.randn(3, 10, 3, generator=g, dtype=torch.float64)
    B = A * torch.tensor([-1.0, 1.0, 1.0], dtype=torch.float64)   # a mirror image
    R, _ = doe.kabsch(A, B)
    assert torch.allclose(torch.linalg.det(R), torch.ones(3, dtype=torch.float64))
    eye = torch.eye(3, dtype=torch.float64).expand(3, 3, 3)
    assert torch.allclose(R @ R.transpose(-1, -2), eye)


def test_kabsch_gradients_match_finite_differences():
    g = torch.Generator().manual_seed(2)
    A = torch.randn(2, 5, 3, generator=g, dtype=torch.float64, requires_grad=True)
    B = torch.randn(2, 5, 3, generator=g, dtype=torch.float64, requires_grad=True)
    w = torch.rand(2, 5, generator=g, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda a, b, w: torch.cat(
        [x.flatten() for x in doe.kabsch(a, b, w)]), (A, B, w))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("kind", ["collinear", "coincident", "zero_weights", "two_equal_sv"])
def test_kabsch_degenerate_inputs_finite_values_and_grads(kind, dtype):
    g = torch.Generator().manual_seed(3)
    A = torch.randn(2, 6, 3, generator=g, dtype=dtype)
    w = torch.ones(2, 6, dtype=dtype)
    direction = torch.tensor([0.3, -0.2, 0.9], dtype=dtype)
    if kind == "collinear":
        B = torch.linspace(0, 1, 6, dtype=dtype)[:, None] * direction + 0.5
        B = B.expand(2, 6, 3).clone()
        A = torch.linspace(-1, 1, 6, dtype=dtype)[:, None] * direction.flip(0)
        A = A.expand(2, 6, 3).clone()
    elif kind == "coincident":
        B = torch.full((2, 6, 3), 0.7, dtype=dtype)
    elif kind == "zero_weights":
        B = torch.randn(2, 6, 3, generator=g, dtype=dtype)
        w = torch.zeros(2, 6, dtype=dtype)
    else:  # a square: two equal singular values
        sq = torch.tensor([[1, 0, 0], [0, 1, 0], [-1, 0, 0], [0, -1, 0]], dtype=dtype)
        A, B = sq.expand(2, 4, 3).clone(), sq.expand(2, 4, 3).clone()
        w = torch.ones(2, 4, dtype=dtype)
    A.requires_grad_(True)
    B.requires_grad_(True)
    w.requires_grad_(True)
    R, t = doe.kabsch(A, B, w)
    assert torch.isfinite(R).all() and torch.isfinite(t).all()
    assert torch.allclose(torch.linalg.det(R), torch.ones(2, dtype=dtype), atol=1e-5)
    loss = (R * torch.arange(9, dtype=dtype).view(3, 3)).sum() + t.square().sum()
    gA, gB, gw = torch.autograd.grad(loss, (A, B, w))
    assert all(torch.isfinite(x).all() for x in (gA, gB, gw))


# ------------------------------------------------------------------------ bank and residuals

def test_solver_bank_order_and_exact_candidates(box):
    inp, R, t, _ = _case(box, seed=4)
    pk = transform_points(R, t, inp["model_kps"])
    Rc, tc = doe.solver_bank(inp["model_kps"], pk)
    combos = list(itertools.combinations(range(K), 3))
    assert Rc.shape == (1, len(combos), 3, 3) and tc.shape == (1, len(combos), 3)
    assert torch.equal(doe.subset_index(K), torch.tensor(combos))
    assert _rot_err(Rc[0], R.expand(len(combos), 3, 3)).max() < 1e-8
    # candidate c is the Kabsch fit of subset c
    noisy = pk + 0.01 * torch.randn(pk.shape, generator=torch.Generator().manual_seed(0),
                                    dtype=pk.dtype)
    Rc, tc = doe.solver_bank(inp["model_kps"], noisy)
    for c in (0, 17, 83):
        i = list(combos[c])
        Rr, tr = doe.kabsch(inp["model_kps"][:, i], noisy[:, i])
        assert torch.allclose(Rc[:, c], Rr) and torch.allclose(tc[:, c], tr)


def test_larger_bank_holds_the_minimal_fits_then_each_larger_size(box):
    inp, R, t, _ = _case(box, seed=5)
    noisy = transform_points(R, t, inp["model_kps"]) + 0.01 * torch.randn(
        1, K, 3, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    Rm, tm = doe.solver_bank(inp["model_kps"], noisy)
    Rc, tc = doe.solver_bank(inp["model_kps"], noisy, (3, 8, K))
    assert Rc.shape == (1, 84 + 9 + 1, 3, 3) == (1, doe.n_candidates(K, (3, 8, K)), 3, 3)
    assert torch.equal(Rc[:, :84], Rm) and torch.equal(tc[:, :84], tm)
    Rs, ts = doe.kabsch(inp["model_kps"], noisy)          # the last candidate: one SVD
    assert torch.allclose(Rc[:, -1], Rs) and torch.allclose(tc[:, -1], ts)
    first_8 = list(range(K - 1))                          # combinations order: 0..7 first
    Rr, tr = doe.kabsch(inp["model_kps"][:, first_8], noisy[:, first_8])
    assert torch.allclose(Rc[:, 84], Rr) and torch.allclose(tc[:, 84], tr)
    for bad in ((), (2,), (3, 3), (3, K + 1), ("x",)):
        with pytest.raises(UserError):
            doe.solver_bank(inp["model_kps"], noisy, bad)


def test_inference_bank_sizes():
    assert doe.inference_bank(9) == (3, 7, 8, 9) and doe.n_candidates(9, (3, 7, 8, 9)) == 130
    assert doe.inference_bank(5) == (3, 4, 5) and doe.inference_bank(4) == (3, 4)
    assert doe.inference_bank(3) == (3,)


def test_a_bank_with_the_all_keypoint_fit_never_scores_worse_than_it(box):
    """With the one-SVD pose among the candidates and a hard arg-min, DOE picks a candidate
    whose residual is at most the SVD pose's; the minimal bank alone may not hold one."""
    for seed in range(60, 64):
        inp, R, t, _ = _case(box, seed, kp_noise=0.004, n_outliers=1)
        est = doe.estimate_pose(**inp, bank_sizes=(3, K), temperature=1e-9)
        assert est.residuals.shape == (1, 85)
        svd = doe.estimate_pose(**inp, method="svd")
        res_svd = doe.candidate_residuals(svd.R[:, None], svd.t[:, None],
                                          inp["model_points"], inp["points"])
        assert torch.allclose(est.residuals[:, -1], res_svd[:, 0])
        res_pick = doe.candidate_residuals(est.R[:, None], est.t[:, None],
                                           inp["model_points"], inp["points"])
        assert res_pick.item() <= res_svd.item() + 1e-9


def test_candidate_residuals_equal_brute_force_reference():
    rng = np.random.default_rng(5)
    Bn, C, N, M = 2, 7, 60, 90
    R = roma.random_rotmat(Bn * C, generator=torch.Generator().manual_seed(5),
                           dtype=torch.float64).view(Bn, C, 3, 3)
    t = torch.as_tensor(rng.normal(0, 0.05, (Bn, C, 3)))
    model = torch.as_tensor(rng.normal(0, 0.05, (Bn, M, 3)))
    scene = torch.as_tensor(rng.normal(0, 0.05, (Bn, N, 3)))
    want = np.zeros((Bn, C))
    for b in range(Bn):
        for c in range(C):
            moved = model[b].numpy() @ R[b, c].numpy().T + t[b, c].numpy()
            want[b, c] = cKDTree(moved).query(scene[b].numpy())[0].mean()
    for backend, chunk in (("cdist", doe.CHUNK_ELEMENTS), ("cdist", 500), ("kdtree", 500)):
        got = doe.candidate_residuals(R, t, model, scene, chunk_elements=chunk, backend=backend)
        np.testing.assert_allclose(got.numpy(), want, rtol=1e-10, atol=1e-12)
    # float32 too, and gradients reach the poses
    R32, t32 = R.float().requires_grad_(True), t.float().requires_grad_(True)
    got = doe.candidate_residuals(R32, t32, model.float(), scene.float())
    np.testing.assert_allclose(got.detach().numpy(), want, rtol=1e-5, atol=1e-7)
    gR, gt = torch.autograd.grad(got.sum(), (R32, t32))
    assert torch.isfinite(gR).all() and gt.abs().min() > 0


def test_aggregate_keypoints_weighted_and_plain():
    g = torch.Generator().manual_seed(6)
    pts = torch.randn(2, 20, 3, generator=g)
    off = torch.randn(2, 20, 4, 3, generator=g)
    c = torch.rand(2, 20, 4, generator=g)
    votes = pts[:, :, None] + off
    want = (c[..., None] * votes).sum(1) / c.sum(1)[..., None]
    assert torch.allclose(doe.aggregate_keypoints(pts, off, c), want, atol=1e-6)
    assert torch.allclose(doe.aggregate_keypoints(pts, off, c, weighted=False), votes.mean(1),
                          atol=1e-6)


# ------------------------------------------------------------------------------ aggregation

def test_quaternion_mean_ignores_quaternion_signs():
    g = torch.Generator().manual_seed(7)
    q = roma.random_unitquat((3, 84), generator=g, dtype=torch.float64)
    q = roma.quat_normalize(roma.random_unitquat((3, 1), generator=g, dtype=torch.float64)
                            + 0.3 * q)               # a cluster, like real candidates
    w = torch.softmax(torch.randn(3, 84, generator=g, dtype=torch.float64), -1)
    ref = w.argmin(-1)
    rot = lambda q: roma.unitquat_to_rotmat(doe.quaternion_mean(q, w, ref))  # noqa: E731
    base = rot(q)
    for c in range(84):            # including each object's reference candidate
        flipped = q.clone()
        flipped[:, c] *= -1
        assert torch.allclose(rot(flipped), base, atol=1e-12)
    signs = torch.where(torch.rand(3, 84, generator=g) < 0.5, -1.0, 1.0).to(q.dtype)
    assert torch.allclose(rot(q * signs[..., None]), base, atol=1e-12)
    # and it is a weighted mean: closer to the heavier candidates than the plain mean is
    w2 = torch.zeros_like(w)
    w2[:, 0] = 1.0
    assert torch.allclose(roma.unitquat_to_rotmat(doe.quaternion_mean(q, w2, ref)),
                          roma.unitquat_to_rotmat(q[:, 0]), atol=1e-12)


def test_aggregate_poses_weights_and_identical_candidates():
    g = torch.Generator().manual_seed(8)
    R = roma.random_rotmat((2, 5), generator=g, dtype=torch.float64)
    t = torch.randn(2, 5, 3, generator=g, dtype=torch.float64)
    res = torch.tensor([[0.0, 1, 1, 1, 1], [1, 1, 0.0, 1, 1]], dtype=torch.float64)
    Ra, ta = doe.aggregate_poses(R, t, res, temperature=1e-3)   # ~hard arg-min
    assert torch.allclose(Ra, R[[0, 1], [0, 2]], atol=1e-9)
    assert torch.allclose(ta, t[[0, 1], [0, 2]])
    w = doe.pose_weights(res, 0.5)
    _, ta = doe.aggregate_poses(R, t, res, temperature=0.5)
    assert torch.allclose(ta, (w[..., None] * t).sum(1))
    Rs = R[:, :1].expand(2, 5, 3, 3)                              # all candidates agree
    Ra, _ = doe.aggregate_poses(Rs, t, torch.rand(2, 5, generator=g, dtype=torch.float64), 0.01)
    assert _rot_err(Ra, R[:, 0]).max() < 1e-7
    with pytest.raises(UserError):
        doe.pose_weights(res, 0.0)


# ---------------------------------------------------------------------------- estimate_pose

@pytest.mark.parametrize("dtype,tol", [(torch.float64, 1e-5), (torch.float32, 1e-4)])
def test_estimate_pose_exact_from_exact_keypoints(box, dtype, tol):
    for seed in (10, 11):
        inp, R, t, _ = _case(box, seed, dtype=dtype)
        est = doe.estimate_pose(**inp)
        assert est.R.dtype == dtype and est.R.shape == (1, 3, 3) and est.t.shape == (1, 3)
        assert est.residuals.shape == (1, 84) and torch.allclose(
            est.weights.sum(-1), torch.ones(1, dtype=dtype))
        assert _rot_err(est.R, R).item() < tol            # radians
        assert (est.t - t).norm().item() < tol            # metres
        assert est["R"] is est.R


def test_doe_beats_single_svd_with_two_outlier_keypoints(box):
    for seed in range(20, 26):
        inp, R, _, _ = _case(box, seed, n_outliers=2)
        e_doe = doe.estimate_pose(**inp)
        e_svd = doe.estimate_pose(**inp, method="svd")
        err_doe, err_svd = _rot_err(e_doe.R, R).item(), _rot_err(e_svd.R, R).item()
        assert err_svd > np.deg2rad(1.0)                  # the outliers do hurt one SVD
        assert err_doe <= err_svd / 3, (seed, np.rad2deg(err_doe), np.rad2deg(err_svd))


def test_ransac_recovers_pose_with_two_outliers(box):
    for seed in (30, 31, 32):
        inp, R, t, out = _case(box, seed, n_outliers=2)
        est = doe.estimate_pose(**inp, method="ransac", ransac_threshold=0.01,
                                generator=torch.Generator().manual_seed(seed))
        assert _rot_err(est.R, R).item() < 1e-6 and (est.t - t).norm().item() < 1e-6
        want = torch.ones(K, dtype=torch.bool)
        want[out] = False
        assert torch.equal(est.inliers[0], want)


def test_ablation_switches_and_subsets(box):
    inp, R, t, _ = _case(box, 40, kp_noise=0.001, vote_noise=0.01)
    kps_w = doe.aggregate_keypoints(inp["points"], inp["offsets"], inp["conf"])
    kps_m = doe.aggregate_keypoints(inp["points"], inp["offsets"], inp["conf"], weighted=False)
    svd = doe.estimate_pose(**inp, doe_pose=False)
    Rk, tk = doe.kabsch(inp["model_kps"], kps_w)
    assert svd.residuals is None and torch.allclose(svd.R, Rk) and torch.allclose(svd.t, tk)
    plain = doe.estimate_pose(**inp, doe_keypoints=False)
    assert torch.allclose(plain.keypoints, kps_m)
    sub = dict(n_residual_points=100, n_model_points=300)
    a = doe.estimate_pose(**inp, **sub, generator=torch.Generator().manual_seed(0))
    b = doe.estimate_pose(**inp, **sub, generator=torch.Generator().manual_seed(0))
    c = doe.estimate_pose(**inp, **sub, generator=torch.Generator().manual_seed(1))
    assert torch.equal(a.residuals, b.residuals) and not torch.equal(a.residuals, c.residuals)
    assert _rot_err(a.R, R).item() < np.deg2rad(3)
    with pytest.raises(UserError):
        doe.estimate_pose(**inp, method="icp")


def test_batch_results_equal_single_object_results(box):
    cases = [_case(box, s, n_scene=150, kp_noise=0.002, n_outliers=1)[0] for s in (50, 51, 52)]
    batch = {k: torch.cat([c[k] for c in cases]) for k in cases[0]}
    est = doe.estimate_pose(**batch)
    for i, c in enumerate(cases):
        one = doe.estimate_pose(**c)
        assert torch.allclose(est.R[i], one.R[0], atol=1e-10)
        assert torch.allclose(est.t[i], one.t[0], atol=1e-10)
        assert torch.allclose(est.residuals[i], one.residuals[0], atol=1e-12)


@pytest.mark.parametrize("kind", ["generic", "collinear", "coincident"])
@pytest.mark.parametrize("method", ["doe", "svd", "ransac"])
def test_estimate_pose_gradients_finite_and_nonzero(box, kind, method):
    inp, R, t, _ = _case(box, 60, n_scene=200, kp_noise=0.003, vote_noise=0.01)
    g = torch.Generator().manual_seed(60)
    pts = inp["points"]
    if kind != "generic":        # every point votes the same noisy pattern for every keypoint
        base = pts.mean(1, keepdim=True) + 0.01 * torch.randn(1, 200, 3, generator=g,
                                                              dtype=pts.dtype)
        line = torch.zeros(K, 3, dtype=pts.dtype)
        if kind == "collinear":
            line = torch.linspace(-0.05, 0.05, K, dtype=pts.dtype)[:, None] * torch.tensor(
                [0.6, 0.0, 0.8], dtype=pts.dtype)
        inp["offsets"] = (base[:, :, None] + line - pts[:, :, None]).clone()
    offsets = inp["offsets"].requires_grad_(True)
    conf = torch.softmax(torch.randn(1, 200, 1, generator=g, dtype=pts.dtype), 1).expand(
        1, 200, K).clone().requires_grad_(True)
    inp["conf"] = conf
    est = doe.estimate_pose(**inp, method=method, generator=torch.Generator().manual_seed(0))
    if kind == "coincident":
        kp = est.keypoints[0]
        assert (kp - kp[0]).abs().max() < 1e-12
    loss = (est.R - R).square().sum() + (est.t - t).square().sum()
    g_off, g_conf = torch.autograd.grad(loss, (offsets, conf))
    assert torch.isfinite(est.R).all() and torch.isfinite(est.t).all()
    for grad in (g_off, g_conf):
        assert torch.isfinite(grad).all() and grad.abs().max() > 0


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_estimate_pose_on_cuda_matches_cpu(box):
    inp, _, _, _ = _case(box, 70, dtype=torch.float32, kp_noise=0.002, n_outliers=2)
    cpu = doe.estimate_pose(**inp)
    gpu = doe.estimate_pose(**{k: v.cuda() for k, v in inp.items()})
    assert torch.allclose(gpu.R.cpu(), cpu.R, atol=1e-4)
    assert torch.allclose(gpu.t.cpu(), cpu.t, atol=1e-5)
    assert torch.allclose(gpu.residuals.cpu(), cpu.residuals, atol=1e-5)


def test_residuals_without_gradient_hold_the_weights_fixed(box):
    """residual_grad=False: the pose is the same, the weights carry no gradient, and the
    gradient is that of the weighted candidates with the weights as constants."""
    inp, R, t, _ = _case(box, 61, n_scene=200, kp_noise=0.004, vote_noise=0.01)
    grads, ests = [], []
    for residual_grad in (True, False):
        offsets = inp["offsets"].clone().requires_grad_(True)
        est = doe.estimate_pose(**{**inp, "offsets": offsets}, residual_grad=residual_grad,
                                temperature=0.002, generator=torch.Generator().manual_seed(0))
        loss = (est.R - R).square().sum() + (est.t - t).square().sum()
        grads.append(torch.autograd.grad(loss, offsets)[0])
        ests.append(est)
    torch.testing.assert_close(ests[0].R, ests[1].R)
    assert ests[0].weights.requires_grad and not ests[1].weights.requires_grad
    # with the weights held fixed, the gradient is that of the candidates' weighted mean
    offsets = inp["offsets"].clone().requires_grad_(True)
    kps = doe.aggregate_keypoints(inp["points"], offsets, inp["conf"])
    Rc, tc = doe.solver_bank(inp["model_kps"], kps)
    w = ests[1].weights
    Rm, tm = doe._aggregate(Rc, tc, ests[1].residuals, w)
    loss = (Rm - R).square().sum() + (tm - t).square().sum()
    torch.testing.assert_close(grads[1], torch.autograd.grad(loss, offsets)[0])
    assert not torch.allclose(grads[0], grads[1])


@pytest.mark.parametrize("spread", [0.0, 1e-12, 1e-20])
def test_kabsch_gradient_stays_bounded_when_the_points_collapse(spread):
    """Keypoints that (nearly) coincide: a finite, bounded gradient (a gradient that grows as
    1 / |H| poisons the weights through the optimiser)."""
    from rede.doe import kabsch
    g = torch.Generator().manual_seed(0)
    A = torch.randn(4, 3, 3, generator=g)
    B = (torch.randn(4, 1, 3, generator=g) + spread * torch.randn(4, 3, 3, generator=g)
         ).requires_grad_(True)
    R, t = kabsch(A, B)
    (R.sum() + t.sum()).backward()
    assert torch.isfinite(B.grad).all() and float(B.grad.abs().max()) < 1e13
