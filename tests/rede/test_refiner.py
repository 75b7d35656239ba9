"""DenseFusion-style iterative refiner (rede.refiner): pose algebra, loss, learning."""
import math

import pytest
import roma
import torch
import trimesh
from torch import nn

from rede.doe import kabsch
from rede.geometry import transform_points
from rede.metrics import add, adds, rotation_error_deg, translation_error
from rede.network import NetworkConfig, REDENet
from rede.refiner import (
    PoseRefiner,
    RefinerConfig,
    RefinerError,
    compose_pose,
    exact_residual,
    perturb_poses,
    quaternion_to_rotmat,
    refine,
    refine_iterations,
    refiner_distances,
    refiner_loss,
    train_refiner_step,
)

E = 8          # embedding channels of the synthetic scenes
TINY = dict(point_dims=(32, 64), fusion_dim=128, global_dim=256, head_dims=(128, 64))


def _poses(B, seed=0, dtype=torch.float32):
    g = torch.Generator().manual_seed(seed)
    R = roma.random_rotmat(B, generator=g, dtype=torch.float64)
    t = torch.tensor([0.0, 0.0, 0.5], dtype=torch.float64) + 0.05 * torch.randn(
        B, 3, generator=g, dtype=torch.float64)
    return R.to(dtype), t.to(dtype)


# --------------------------------------------------------------------------------------------
# synthetic scenes: convex shapes seen from the camera, with a "texture" embedding
# --------------------------------------------------------------------------------------------

class Scenes:
    """Two boxes and a cylinder (symmetric).  A scene is N visible surface points (those whose
    face normal looks at the camera: exact for convex shapes) with 1 mm noise, and a per-point
    embedding that depends on the model-frame position (a colour texture stand-in)."""

    def __init__(self):
        meshes = [trimesh.creation.box((0.06, 0.04, 0.09)),
                  trimesh.creation.box((0.10, 0.03, 0.04)),
                  trimesh.creation.cylinder(0.025, 0.08, sections=32)]
        self.symmetric = torch.tensor([False, False, True])
        pools, normals = [], []
        for i, m in enumerate(meshes):
            p, face = trimesh.sample.sample_surface(m, 3000, seed=i)
            pools.append(torch.tensor(p, dtype=torch.float32))
            normals.append(torch.tensor(m.face_normals[face], dtype=torch.float32))
        self.pool, self.normals = torch.stack(pools), torch.stack(normals)
        g = torch.Generator().manual_seed(5)
        W = 60.0 * torch.randn(3, 3, E - 3, generator=g)
        b = 6.28 * torch.rand(3, 1, E - 3, generator=g)
        self.texture = torch.cat([self.pool / 0.05, torch.sin(self.pool @ W + b)], dim=-1)
        self.model = torch.stack([torch.tensor(trimesh.sample.sample_surface_even(
            m, 300, seed=9)[0][:256], dtype=torch.float32) for m in meshes])

    def sample(self, B, N, g):
        obj = torch.randint(0, 3, (B,), generator=g)
        R = roma.random_rotmat(B, generator=g)
        t = torch.tensor([0.0, 0.0, 0.5]) + 0.05 * torch.randn(B, 3, generator=g)
        p_cam = transform_points(R, t, self.pool[obj])
        visible = ((self.normals[obj] @ R.transpose(1, 2)) * p_cam).sum(-1) < 0
        idx = torch.multinomial(visible.float() + 1e-6, N, replacement=True, generator=g)
        points = p_cam.gather(1, idx[..., None].expand(B, N, 3))
        points = points + 0.001 * torch.randn(B, N, 3, generator=g)
        emb = self.texture[obj].gather(1, idx[..., None].expand(B, N, E))
        emb = emb + 0.1 * torch.randn(B, N, E, generator=g)
        batch = {"points": points, "R": R, "t": t, "model_points": self.model[obj],
                 "obj_index": obj, "symmetric": self.symmetric[obj]}
        return batch, emb


@pytest.fixture(scope="module")
def scenes():
    return Scenes()


# --------------------------------------------------------------------------------------------
# pose algebra
# --------------------------------------------------------------------------------------------

def _homogeneous(R, t):
    T = torch.zeros(*R.shape[:-2], 4, 4, dtype=R.dtype)
    T[..., :3, :3], T[..., :3, 3], T[..., 3, 3] = R, t, 1.0
    return T


def test_compose_is_right_multiplication_and_exact_residual_inverts_it():
    R, t = _poses(5, 0, torch.float64)
    R_gt, t_gt = _poses(5, 1, torch.float64)
    dR, dt = _poses(5, 2, torch.float64)
    Rc, tc = compose_pose(R, t, dR, dt)
    assert torch.allclose(_homogeneous(Rc, tc), _homogeneous(R, t) @ _homogeneous(dR, dt))
    Rx, tx = compose_pose(R, t, *exact_residual(R, t, R_gt, t_gt))
    assert torch.allclose(Rx, R_gt, atol=1e-12) and torch.allclose(tx, t_gt, atol=1e-12)
    # the residual is the model's pose in the estimate's frame: dR m + dt = R^T (R_gt m + t_gt - t)
    m = torch.rand(5, 7, 3, dtype=torch.float64)
    dRx, dtx = exact_residual(R, t, R_gt, t_gt)
    lhs = transform_points(dRx, dtx, m)
    rhs = (transform_points(R_gt, t_gt, m) - t.unsqueeze(1)) @ R
    assert torch.allclose(lhs, rhs, atol=1e-12)


def test_identity_residual_leaves_the_pose_unchanged(scenes):
    refiner = PoseRefiner(RefinerConfig(n_objects=3, emb_dim=E, **TINY))
    with torch.no_grad():
        for head in (refiner.rot_head, refiner.trans_head):
            head.last.weight.zero_()
    batch, emb = scenes.sample(4, 50, torch.Generator().manual_seed(0))
    R0, t0 = perturb_poses(batch["R"], batch["t"], 10.0, 0.02, torch.Generator().manual_seed(1))
    with torch.no_grad():
        R, t = refine(refiner, batch["points"], emb, R0, t0, batch["obj_index"], iterations=2)
    assert torch.allclose(R, R0, atol=1e-6) and torch.allclose(t, t0, atol=1e-7)


class OracleRefiner(nn.Module):
    """Outputs the exact residual: Kabsch of the known model points onto the given points
    (which ``refine`` must have moved into the current estimate's object frame)."""

    def __init__(self, model_points):
        super().__init__()
        self.model_points = model_points
        self.seen = []

    def forward(self, points, embedding, obj_index):
        self.seen.append(points)
        return kabsch(self.model_points, points)


def test_exact_residual_reaches_ground_truth_and_stays_there():
    B = 6
    R_gt, t_gt = _poses(B, 3, torch.float64)
    model = torch.rand(B, 40, 3, dtype=torch.float64) * 0.1 - 0.05
    points = transform_points(R_gt, t_gt, model)         # noise-free, known correspondences
    R0, t0 = perturb_poses(R_gt, t_gt, 30.0, 0.05, torch.Generator().manual_seed(0), fixed=True)
    oracle = OracleRefiner(model)
    steps = refine_iterations(oracle, points, torch.zeros(B, 40, E), R0, t0,
                              torch.zeros(B, dtype=torch.long), iterations=2)
    # the first input is the scene seen from the initial estimate: R0^T (p - t0)
    assert torch.allclose(oracle.seen[0], (points - t0.unsqueeze(1)) @ R0)
    for R, t in steps:
        assert torch.allclose(R, R_gt, atol=1e-9) and torch.allclose(t, t_gt, atol=1e-9)
    R, t = refine(oracle, points, torch.zeros(B, 40, E), R0, t0, torch.zeros(B), iterations=1)
    assert float(add(R, t, R_gt, t_gt, model).max()) < 1e-9
    R, t = refine(oracle, points, torch.zeros(B, 40, E), R0, t0, torch.zeros(B), iterations=0)
    assert torch.equal(R, R0) and torch.equal(t, t0)


def test_quaternion_to_rotmat_normalises_and_handles_zero():
    q = torch.randn(10, 4, dtype=torch.float64)
    R = quaternion_to_rotmat(q * 3.7)
    assert torch.allclose(R, roma.unitquat_to_rotmat(q / q.norm(dim=-1, keepdim=True)))
    assert torch.allclose(R @ R.transpose(1, 2), torch.eye(3, dtype=torch.float64).expand(10, 3, 3))
    z = torch.zeros(2, 4, requires_grad=True)
    Rz = quaternion_to_rotmat(z)
    assert torch.equal(Rz, torch.eye(3).expand(2, 3, 3))
    Rz.sum().backward()
    assert torch.isfinite(z.grad).all()


def test_perturb_poses_magnitudes():
    R, t = _poses(200, 4, torch.float64)
    g = torch.Generator().manual_seed(0)
    Rp, tp = perturb_poses(R, t, 7.0, 0.015, g, fixed=True)
    assert torch.allclose(rotation_error_deg(Rp, R), torch.full((200,), 7.0, dtype=torch.float64))
    assert torch.allclose(translation_error(tp, t), torch.full((200,), 0.015, dtype=torch.float64))
    Ru, tu = perturb_poses(R, t, 7.0, 0.015, torch.Generator().manual_seed(0))
    ang, dist = rotation_error_deg(Ru, R), translation_error(tu, t)
    assert float(ang.max()) <= 7.0 + 1e-9 and float(dist.max()) <= 0.015 + 1e-12
    assert float(ang.min()) < 1.0 and float(ang.max()) > 6.0 and float(dist.std()) > 0.003
    # reproducible with the generator, and the rotation is about the model origin
    again = perturb_poses(R, t, 7.0, 0.015, torch.Generator().manual_seed(0), fixed=True)
    assert torch.equal(again[0], Rp) and torch.equal(again[1], tp)
    R0, t0 = perturb_poses(R, t, 7.0, 0.0, g, fixed=True)
    assert torch.equal(t0, t)
    with pytest.raises(RefinerError):
        perturb_poses(R, t, -1.0, 0.01)


# --------------------------------------------------------------------------------------------
# loss
# --------------------------------------------------------------------------------------------

def test_refiner_distances_are_add_and_adds():
    B = 4
    R_gt, t_gt = _poses(B, 5, torch.float64)
    R, t = perturb_poses(R_gt, t_gt, 8.0, 0.01, torch.Generator().manual_seed(2))
    model = torch.rand(B, 100, 3, dtype=torch.float64) * 0.08
    plain = refiner_distances(R, t, R_gt, t_gt, model, False)
    assert torch.allclose(plain, add(R, t, R_gt, t_gt, model))
    # ADD-S of DenseFusion's refiner loss queries the estimate's points: adds() with the
    # roles of estimate and truth swapped
    sym = refiner_distances(R, t, R_gt, t_gt, model, torch.tensor([True, False, True, False]))
    assert torch.allclose(sym[[0, 2]], adds(R_gt, t_gt, R, t, model)[[0, 2]])
    assert torch.allclose(sym[[1, 3]], plain[[1, 3]])
    assert torch.allclose(refiner_loss(R, t, R_gt, t_gt, model, False), plain.mean())


def test_adds_ignores_a_symmetry_of_the_points():
    ring = torch.stack([torch.tensor([math.cos(a), math.sin(a), z]) for a in
                        torch.arange(12) * (math.pi / 6) for z in (0.0, 0.03)]) * 0.05
    R_gt, t_gt = _poses(1, 6, torch.float64)
    R = R_gt @ roma.rotvec_to_rotmat(torch.tensor([[0.0, 0.0, math.pi / 6]], dtype=torch.float64))
    model = ring[None].double()
    assert float(refiner_distances(R, t_gt, R_gt, t_gt, model, True)) < 1e-7
    assert float(refiner_distances(R, t_gt, R_gt, t_gt, model, False)) > 0.02


def test_loss_gradients_finite_at_ground_truth():
    R_gt, t_gt = _poses(3, 7, torch.float64)
    model = torch.rand(3, 50, 3, dtype=torch.float64)
    for sym in (False, True):
        R, t = R_gt.clone().requires_grad_(True), t_gt.clone().requires_grad_(True)
        loss = refiner_loss(R, t, R_gt, t_gt, model, sym)
        loss.backward()
        assert float(loss.detach()) < 1e-12
        assert torch.isfinite(R.grad).all() and torch.isfinite(t.grad).all()


# --------------------------------------------------------------------------------------------
# the network
# --------------------------------------------------------------------------------------------

def test_config_presets_and_validation():
    cfg = RefinerConfig().resolved()
    assert cfg.refine_margin == 0.013 and cfg.iterations == 2
    assert cfg.fusion_dim == 256 and cfg.global_dim == 512
    df = RefinerConfig(preset="densefusion").resolved()
    assert (df.fusion_dim, df.global_dim, df.head_dims) == (512, 1024, (512, 128))
    assert RefinerConfig(preset="densefusion", global_dim=64).resolved().global_dim == 64
    for bad in (dict(preset="huge"), dict(iterations=-1), dict(refine_margin=0.0),
                dict(point_scale=0.0), dict(point_dims=(8,))):
        with pytest.raises(RefinerError):
            RefinerConfig(**bad).resolved()


def test_forward_shapes_batch_independence_and_errors(scenes):
    refiner = PoseRefiner(RefinerConfig(n_objects=3, emb_dim=E, **TINY)).eval()
    batch, emb = scenes.sample(5, 40, torch.Generator().manual_seed(3))
    x, obj = batch["points"] - batch["t"].unsqueeze(1), batch["obj_index"]
    with torch.no_grad():
        dR, dt = refiner(x, emb, obj)
        assert dR.shape == (5, 3, 3) and dt.shape == (5, 3)
        assert torch.allclose(torch.linalg.det(dR), torch.ones(5), atol=1e-5)
        # objects mixed in one batch get the same output as alone; point order is irrelevant
        for i in range(5):
            dRi, dti = refiner(x[i:i + 1], emb[i:i + 1], obj[i:i + 1])
            assert torch.allclose(dRi[0], dR[i], atol=1e-5) and torch.allclose(dti[0], dt[i],
                                                                               atol=1e-6)
        perm = torch.randperm(40)
        dRp, dtp = refiner(x[:, perm], emb[:, perm], obj)
        assert torch.allclose(dRp, dR, atol=1e-5) and torch.allclose(dtp, dt, atol=1e-6)
        # the heads are per object
        other = refiner(x, emb, (obj + 1) % 3)
        assert not torch.allclose(other[1], dt)
    with pytest.raises(RefinerError, match="obj_index"):
        refiner(x, emb, torch.full((5,), 3))
    with pytest.raises(RefinerError, match="embedding"):
        refiner(x, emb[..., :4], obj)


def test_float64_inputs_with_a_float32_refiner(scenes):
    refiner = PoseRefiner(RefinerConfig(n_objects=3, emb_dim=E, **TINY)).eval()
    batch, emb = scenes.sample(3, 20, torch.Generator().manual_seed(4))
    with torch.no_grad():
        R32, t32 = refine(refiner, batch["points"], emb, batch["R"], batch["t"],
                          batch["obj_index"])
        R64, t64 = refine(refiner, batch["points"].double(), emb.double(), batch["R"].double(),
                          batch["t"].double(), batch["obj_index"])
    assert R64.dtype == torch.float64 and t64.dtype == torch.float64
    assert torch.allclose(R64.float(), R32, atol=1e-4) and torch.allclose(t64.float(), t32,
                                                                          atol=1e-5)


def test_degenerate_inputs_give_finite_values_and_gradients():
    refiner = PoseRefiner(RefinerConfig(n_objects=2, emb_dim=E, **TINY))
    cases = [torch.zeros(2, 30, 3), torch.full((2, 30, 3), 0.7), torch.zeros(2, 1, 3)]
    for x in cases:
        emb = torch.zeros(*x.shape[:2], E)
        R, t = torch.eye(3).expand(2, 3, 3), torch.zeros(2, 3)
        R1, t1 = refine(refiner, x, emb, R, t, torch.tensor([0, 1]), iterations=2)
        loss = refiner_loss(R1, t1, R, t, torch.zeros(2, 10, 3), torch.tensor([False, True]))
        loss.backward()
        assert torch.isfinite(R1).all() and torch.isfinite(t1).all()
        assert all(torch.isfinite(p.grad).all() for p in refiner.parameters())
        refiner.zero_grad()


def test_refiner_learns_to_lower_add(scenes):
    """A few hundred CPU steps on perturbed ground truth lower the held-out ADD(-S)."""
    torch.manual_seed(0)
    cfg = RefinerConfig(n_objects=3, emb_dim=E, **TINY)
    refiner = PoseRefiner(cfg)
    optimizer = torch.optim.Adam(refiner.parameters(), lr=2e-3)
    g_test = torch.Generator().manual_seed(123)
    test, test_emb = scenes.sample(64, 64, g_test)
    R0, t0 = perturb_poses(test["R"], test["t"], 10.0, 0.02, g_test)

    def mean_add(R, t):
        return float(refiner_distances(R, t, test["R"], test["t"], test["model_points"],
                                       test["symmetric"]).mean())

    before = mean_add(R0, t0)
    g = torch.Generator().manual_seed(1)
    emb_train = None
    for _ in range(300):
        batch, emb = scenes.sample(16, 64, g)
        emb_train = emb.requires_grad_(True)
        R_init, t_init = perturb_poses(batch["R"], batch["t"], 10.0, 0.02, g)
        out = train_refiner_step(refiner, optimizer, batch, R_init, t_init, emb_train, cfg)
    assert len(out["losses"]) == 2 and out["R"].shape == (16, 3, 3)
    assert emb_train.grad is None                  # the embedding is detached
    refiner.eval()
    with torch.no_grad():
        R1, t1 = refine(refiner, test["points"], test_emb, R0, t0, test["obj_index"], 2)
        R_one, t_one = refine(refiner, test["points"], test_emb, R0, t0, test["obj_index"], 1)
    after = mean_add(R1, t1)
    assert after < 0.8 * before, (before, after)
    assert after <= mean_add(R_one, t_one) + 5e-4      # the second iteration does not hurt


def test_with_the_estimators_embedding(scenes):
    """The REDE network's colour embedding feeds the refiner; the estimator gets no gradient."""
    net = REDENet(NetworkConfig(n_objects=3, cnn_widths=(8, 16, 32, 64), point_dims=(16, 32),
                                fusion_dim=32, global_dim=64, head_dims=(32,)))
    refiner = PoseRefiner(RefinerConfig(n_objects=3, emb_dim=net.cfg.emb_dim, **TINY))
    batch, _ = scenes.sample(2, 30, torch.Generator().manual_seed(6))
    g = torch.Generator().manual_seed(0)
    rgb = torch.randn(2, 3, 32, 32, generator=g)
    choose = torch.randint(0, 32 * 32, (2, 30), generator=g)
    out = net(rgb, batch["points"], choose, batch["obj_index"])
    assert torch.allclose(out["embedding"], net.embed(rgb, choose))
    R0, t0 = perturb_poses(batch["R"], batch["t"], 10.0, 0.02, g)
    step = train_refiner_step(refiner, torch.optim.Adam(refiner.parameters()), batch, R0, t0,
                              out["embedding"])
    assert all(p.grad is None for p in net.parameters())
    assert all(torch.isfinite(torch.as_tensor(step["losses"])))
    R, t = refine(refiner, batch["points"], out["embedding"], R0, t0, batch["obj_index"])
    assert torch.isfinite(R).all() and torch.isfinite(t).all()


def test_train_step_needs_an_iteration(scenes):
    refiner = PoseRefiner(RefinerConfig(n_objects=3, emb_dim=E, **TINY))
    batch, emb = scenes.sample(2, 10, torch.Generator().manual_seed(0))
    with pytest.raises(RefinerError, match="iterations"):
        train_refiner_step(refiner, torch.optim.SGD(refiner.parameters(), lr=0.1), batch,
                           batch["R"], batch["t"], emb,
                           RefinerConfig(n_objects=3, emb_dim=E, iterations=0, **TINY))
