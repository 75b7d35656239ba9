"""Batched ICP (rede.icp): convergence on ray-cast depth, outliers, normals, degenerate inputs."""
import numpy as np
import pytest
import roma
import torch
import trimesh
from scipy.spatial.transform import Rotation

from rede.geometry import transform_points
from rede.icp import ICPError, estimate_normals, icp, plane_normals
from rede.metrics import add
from rede.refiner import perturb_poses
from tests.fixtures import bop as fb

#: A pose of the fixture box (6 x 4 x 9 cm) showing three of its faces to the camera.
BOX_EULER_DEG = (35.0, -40.0, 20.0)


def _visible_points(obj_id: int, T: np.ndarray, seed: int = 0) -> np.ndarray:
    """Camera-frame points of the ray-cast depth of one object alone, (P, 3) metres."""
    rng = np.random.default_rng(seed)
    _, depth, _, visib = fb.render_frame(fb.object_meshes(), [obj_id], T[None], rng)
    sel = visib[0].ravel()
    return fb.pixel_rays(fb.K, fb.H, fb.W)[sel] * depth.ravel()[sel, None]


@pytest.fixture(scope="module")
def box_scene():
    """(scene (1, 800, 3), model (1, 2000, 3), R_gt (1, 3, 3), t_gt (1, 3)), float32."""
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("xyz", BOX_EULER_DEG, degrees=True).as_matrix()
    T[:3, 3] = (0.0, 0.0, 0.45)
    pts = _visible_points(fb.BOX_ID, T)
    pts = pts[np.random.default_rng(1).choice(len(pts), 800, replace=False)]
    model = trimesh.sample.sample_surface_even(fb.object_meshes()[fb.BOX_ID], 2000, seed=0)[0]
    f = lambda x: torch.tensor(np.asarray(x), dtype=torch.float32)[None]  # noqa: E731
    return f(pts), f(model), f(T[:3, :3]), f(T[:3, 3])


def _starts(R_gt, t_gt, n=8, seed=0):
    g = torch.Generator().manual_seed(seed)
    return perturb_poses(R_gt.expand(n, 3, 3), t_gt.expand(n, 3), 10.0, 0.02, g, fixed=True)


def test_point_to_point_converges_from_2cm_10deg(box_scene):
    scene, model, R_gt, t_gt = box_scene
    R0, t0 = _starts(R_gt, t_gt)
    n = R0.shape[0]
    before = add(R0, t0, R_gt.expand(n, 3, 3), t_gt.expand(n, 3), model[0])
    R, t, info = icp(R0, t0, model, scene.expand(n, -1, -1))
    after = add(R, t, R_gt.expand(n, 3, 3), t_gt.expand(n, 3), model[0])
    assert float(before.min()) > 0.015
    assert float(after.max()) < 0.002, after
    assert 1 <= info["iterations"] <= 20 and info["accelerated"] > 0
    assert torch.all(info["inlier_fraction"] > 0.95)
    assert torch.all(info["rmse"] < 0.003)
    # the model's sampling (2000 points, ~3 mm apart) limits the residual, not the pose
    assert torch.allclose(R @ R.transpose(1, 2), torch.eye(3).expand(n, 3, 3), atol=1e-5)


def test_acceleration_saves_iterations(box_scene):
    scene, model, R_gt, t_gt = box_scene
    R0, t0 = _starts(R_gt, t_gt, seed=1)
    n = R0.shape[0]
    errs = {}
    for acc in (False, True):
        R, t, _ = icp(R0, t0, model, scene.expand(n, -1, -1), iterations=12, accelerate=acc)
        errs[acc] = float(add(R, t, R_gt.expand(n, 3, 3), t_gt.expand(n, 3), model[0]).mean())
    assert errs[True] < 0.7 * errs[False], errs


def test_point_to_plane_with_estimated_normals(box_scene):
    scene, model, R_gt, t_gt = box_scene
    R0, t0 = _starts(R_gt, t_gt, seed=2)
    n = R0.shape[0]
    S = scene.expand(n, -1, -1)
    R, t, info = icp(R0, t0, model, S, normals=estimate_normals(S))
    after = add(R, t, R_gt.expand(n, 3, 3), t_gt.expand(n, 3), model[0])
    assert float(after.max()) < 0.001, after
    assert info["accelerated"] == 0          # acceleration is for point-to-point only


def test_converges_with_20_percent_outliers(box_scene):
    scene, model, R_gt, t_gt = box_scene
    rng = np.random.default_rng(3)
    pts = scene[0].numpy()
    lo, hi = pts.min(0) - 0.03, pts.max(0) + 0.03
    outliers = torch.tensor(rng.uniform(lo, hi, (200, 3)), dtype=torch.float32)
    S = torch.cat([scene[0], outliers])[torch.randperm(1000, generator=torch.Generator()
                                                      .manual_seed(0))][None]
    R0, t0 = _starts(R_gt, t_gt, seed=3)
    n = R0.shape[0]
    for normals in (None, estimate_normals(S.expand(n, -1, -1))):
        R, t, info = icp(R0, t0, model, S.expand(n, -1, -1), normals=normals)
        after = add(R, t, R_gt.expand(n, 3, 3), t_gt.expand(n, 3), model[0])
        assert float(after.max()) < 0.002, after
        # most outliers are rejected: at most the 80 % true points plus a few near ones
        assert torch.all(info["inlier_fraction"] < 0.85)


def test_trim_keeps_the_closest_fraction(box_scene):
    scene, model, R_gt, t_gt = box_scene
    R, t, info = icp(R_gt, t_gt, model, scene, iterations=1, trim=0.5)
    assert abs(float(info["inlier_fraction"]) - 0.5) < 0.01
    assert float(add(R, t, R_gt, t_gt, model[0])) < 0.001


def test_cylinder_axis_recovered():
    """A symmetric object: the axis (the pose up to the roll) must come out right."""
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("xyz", (60.0, 10.0, 30.0), degrees=True).as_matrix()
    T[:3, 3] = (0.0, 0.0, 0.4)
    scene = torch.tensor(_visible_points(fb.CYL_ID, T), dtype=torch.float64)[None]
    model = torch.tensor(trimesh.sample.sample_surface_even(
        fb.object_meshes()[fb.CYL_ID], 2000, seed=0)[0])[None]
    R_gt, t_gt = torch.tensor(T[:3, :3])[None], torch.tensor(T[:3, 3])[None]
    R0, t0 = _starts(R_gt, t_gt, n=4, seed=4)
    R, t, _ = icp(R0, t0, model, scene.expand(4, -1, -1))
    axis, axis_gt = R[..., 2], R_gt[..., 2].expand(4, 3)
    angle = torch.rad2deg(torch.acos((axis * axis_gt).sum(-1).clamp(max=1.0)))
    base, base_gt = t, t_gt.expand(4, 3)            # the model origin lies on the axis
    assert float(angle.max()) < 2.0, angle
    assert float((base - base_gt).norm(dim=-1).max()) < 0.002


def test_batch_equals_single_runs(box_scene):
    scene, model, R_gt, t_gt = box_scene
    R0, t0 = _starts(R_gt, t_gt, n=3, seed=5)
    S = scene.double().expand(3, -1, -1)
    Rb, tb, _ = icp(R0.double(), t0.double(), model.double(), S, tolerance=0.0)
    for i in range(3):
        Ri, ti, _ = icp(R0[i:i + 1].double(), t0[i:i + 1].double(), model.double(), S[i:i + 1],
                        tolerance=0.0)
        assert torch.allclose(Rb[i], Ri[0], atol=1e-9) and torch.allclose(tb[i], ti[0], atol=1e-9)


def test_converged_objects_are_frozen(box_scene):
    scene, model, R_gt, t_gt = box_scene
    exact = (scene[0] - t_gt) @ R_gt[0]                 # the scene itself as the model
    R0, t0 = _starts(R_gt, t_gt, n=2, seed=7)
    R0, t0 = torch.cat([R_gt, R0[1:]]), torch.cat([t_gt, t0[1:]])
    R, t, info = icp(R0, t0, exact[None], scene.expand(2, -1, -1))
    assert info["object_iterations"][0] == 1 and info["converged"][0]
    assert torch.allclose(R[0], R0[0], atol=1e-6) and torch.allclose(t[0], t0[0], atol=1e-7)
    assert info["object_iterations"][1] > 1 and info["iterations"] == int(
        info["object_iterations"][1])
    assert float(info["inlier_fraction"][0]) == 1.0 and float(info["rmse"][0]) < 1e-6


def test_coarse_to_fine_converges(box_scene):
    scene, model, R_gt, t_gt = box_scene
    R0, t0 = _starts(R_gt, t_gt, seed=8)
    n = R0.shape[0]
    for coarse in (64, 128):
        R, t, info = icp(R0, t0, model, scene.expand(n, -1, -1), iterations=30,
                         coarse_points=coarse)
        assert float(add(R, t, R_gt.expand(n, 3, 3), t_gt.expand(n, 3), model[0]).max()) < 0.002
        assert torch.all(info["inlier_fraction"] > 0.95)   # of all points: the fine phase


def test_kdtree_and_cdist_backends_agree(box_scene):
    scene, model, R_gt, t_gt = box_scene
    R0, t0 = _starts(R_gt, t_gt, n=2, seed=6)
    args = (R0.double(), t0.double(), model.double(), scene.double().expand(2, -1, -1))
    Rk, tk, ik = icp(*args, backend="kdtree")
    Rc, tc, ic = icp(*args, backend="cdist")
    assert ik["iterations"] == ic["iterations"]
    assert torch.allclose(Rk, Rc, atol=1e-6) and torch.allclose(tk, tc, atol=1e-7)


def test_degenerate_inputs_stay_finite():
    g = torch.Generator().manual_seed(0)
    R0 = roma.random_rotmat(2, generator=g, dtype=torch.float64)
    t0 = torch.tensor([[0.0, 0.0, 0.5], [0.1, 0.0, 0.6]], dtype=torch.float64)
    model = torch.rand(2, 50, 3, generator=g, dtype=torch.float64) * 0.05
    # no scene point within reach: the pose is kept
    far = torch.full((2, 30, 3), 5.0, dtype=torch.float64)
    R, t, info = icp(R0, t0, model, far)
    assert torch.equal(R, R0) and torch.equal(t, t0)
    assert torch.all(info["inlier_fraction"] == 0) and not info["converged"].any()
    assert torch.all(torch.isinf(info["rmse"]))
    # all scene points coincide (rank-0 fit), one model point, zero iterations
    same = transform_points(R0, t0, model[:, :1]).expand(2, 30, 3).clone().requires_grad_(True)
    R, t, info = icp(R0, t0, model, same, normals=estimate_normals(same))
    assert torch.isfinite(R).all() and torch.isfinite(t).all()
    R, t, _ = icp(R0, t0, model, same)
    (R.sum() + t.sum()).backward()
    assert torch.isfinite(same.grad).all()
    R, t, _ = icp(R0, t0, model[:, :1], transform_points(R0, t0, model[:, :1]))
    assert torch.isfinite(R).all() and torch.allclose(t, t0)
    R, t, info = icp(R0, t0, model, far, iterations=0)
    assert torch.equal(R, R0) and info["iterations"] == 0


@pytest.mark.parametrize("kwargs", [dict(iterations=-1), dict(max_distance=0.01, min_distance=0.02),
                                    dict(min_distance=0.0), dict(trim=0.0), dict(trim=1.5),
                                    dict(coarse_points=2), dict(fine_iterations=-1),
                                    dict(backend="octree")])
def test_bad_options_raise(kwargs):
    R, t = torch.eye(3)[None], torch.zeros(1, 3)
    with pytest.raises(ICPError):
        icp(R, t, torch.rand(1, 10, 3), torch.rand(1, 10, 3), **kwargs)


def test_bad_shapes_raise():
    R, t = torch.eye(3)[None], torch.zeros(1, 3)
    with pytest.raises(ICPError, match="scene"):
        icp(R, t, torch.rand(1, 10, 3), torch.rand(10, 3))
    with pytest.raises(ICPError, match="model"):
        icp(R, t, torch.rand(1, 0, 3), torch.rand(1, 10, 3))
    with pytest.raises(ICPError, match="normals"):
        icp(R, t, torch.rand(1, 10, 3), torch.rand(1, 10, 3), normals=torch.rand(1, 9, 3))


def test_plane_normals_match_eigh():
    g = torch.Generator().manual_seed(0)
    Q = torch.linalg.qr(torch.randn(500, 3, 3, generator=g, dtype=torch.float64))[0]
    lam = torch.stack([torch.ones(500), 0.2 + 0.8 * torch.rand(500, generator=g),
                       0.02 * torch.rand(500, generator=g)], -1).double()
    C = Q @ torch.diag_embed(lam) @ Q.transpose(1, 2)
    ref = torch.linalg.eigh(C)[1][..., :, 0]
    cos = (plane_normals(C) * ref).sum(-1).abs()
    assert float(cos.min()) > np.cos(np.radians(0.5))
    assert torch.equal(plane_normals(torch.zeros(2, 3, 3)), torch.zeros(2, 3))


def test_estimated_normals_face_the_camera_and_match_the_faces():
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("xyz", BOX_EULER_DEG, degrees=True).as_matrix()
    T[:3, 3] = (0.0, 0.0, 0.45)
    pts = torch.tensor(_visible_points(fb.BOX_ID, T))[None]
    n = estimate_normals(pts)
    assert torch.allclose(n.norm(dim=-1), torch.ones(1, pts.shape[1], dtype=n.dtype))
    assert torch.all((n * -pts).sum(-1) >= 0)
    # true normal of each point: the box face (model frame axis) it lies on
    local = (pts[0] - torch.tensor(T[:3, 3])) @ torch.tensor(T[:3, :3])
    half = torch.tensor([0.03, 0.02, 0.045], dtype=local.dtype)
    axis = (local.abs() / half).argmax(-1)
    n_true = torch.zeros_like(local)
    n_true[torch.arange(len(local)), axis] = torch.sign(local[torch.arange(len(local)), axis])
    n_true = n_true @ torch.tensor(T[:3, :3]).T
    angle = torch.rad2deg(torch.acos((n[0] * n_true).sum(-1).clamp(-1, 1)))
    assert float(angle.median()) < 1.0 and float((angle < 10).double().mean()) > 0.85
