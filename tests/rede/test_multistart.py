"""Multi-start ICP with pose verification (rede.multistart)."""
import math

import numpy as np
import pytest
import roma
import torch

from rede import multistart as ms
from rede.core.config import ConfigError
from rede.icp import icp
from rede.metrics import add


def _box_surface(n: int, size=(0.16, 0.08, 0.04), seed: int = 0) -> np.ndarray:
    """n points on the surface of a box centred at the origin (area-uniform)."""
    rng = np.random.default_rng(seed)
    sx, sy, sz = size
    areas = np.array([sy * sz, sy * sz, sx * sz, sx * sz, sx * sy, sx * sy])
    face = rng.choice(6, n, p=areas / areas.sum())
    p = (rng.random((n, 3)) - 0.5) * np.array(size)
    axis = face // 2
    sign = np.where(face % 2 == 0, 1.0, -1.0)
    p[np.arange(n), axis] = sign * np.array(size)[axis] / 2
    return p


def _colour(points: np.ndarray) -> np.ndarray:
    """A texture that tells the box's ends apart: red grows along +x, blue along +y."""
    x = (points[:, 0] + 0.08) / 0.16
    y = (points[:, 1] + 0.04) / 0.08
    return np.stack([x, 0.5 * np.ones_like(x), y], 1)


def _scene(R, t, surface, colours, n=256, seed=1):
    """The camera-facing side of the posed box (points whose face normal looks at the
    camera at the origin) -> (points (n, 3), colours (n, 3))."""
    X = surface @ R.T + t
    # the box's face normal of each sample, in the camera frame
    half = np.array([0.08, 0.04, 0.02])
    local = np.abs(surface) / half
    axis = local.argmax(1)
    normal = np.zeros_like(surface)
    normal[np.arange(len(surface)), axis] = np.sign(surface[np.arange(len(surface)), axis])
    normal = normal @ R.T
    visible = (normal * X).sum(1) < -1e-3
    idx = np.flatnonzero(visible)
    idx = np.random.default_rng(seed).choice(idx, n, replace=len(idx) < n)
    return X[idx], colours[idx]


def _rot(axis, deg):
    return torch.as_tensor(__import__("roma").rotvec_to_rotmat(
        torch.tensor(axis, dtype=torch.float64) * math.radians(deg))).numpy()


@pytest.fixture(scope="module")
def box():
    surface = _box_surface(4096)
    colours = _colour(surface)
    R = _rot([0.3, 1.0, 0.2], 50) @ _rot([1.0, 0.0, 0.0], 200)
    t = np.array([0.02, -0.01, 0.6])
    scene, scene_col = _scene(R, t, surface, colours)
    return dict(surface=surface, colours=colours, R=R, t=t, scene=scene, scene_col=scene_col)


def test_cube_rotations_form_the_rotation_group_of_the_cube():
    G = ms.cube_rotations()
    assert G.shape == (24, 3, 3)
    assert torch.allclose(G[0], torch.eye(3, dtype=G.dtype))
    assert torch.allclose(torch.linalg.det(G), torch.ones(24, dtype=G.dtype))
    flat = {tuple(g.flatten().round().int().tolist()) for g in G}
    assert len(flat) == 24
    for a in G[:6]:                                   # closed under composition
        for b in G[:6]:
            assert tuple((a @ b).flatten().round().int().tolist()) in flat


def test_axial_starts_turn_the_cube_group_about_each_axis_in_fine_steps():
    A = ms.axial_rotations(12)
    assert A.shape == (24 * 3 * 2, 3, 3)
    assert torch.allclose(A @ A.transpose(-1, -2), torch.eye(3, dtype=A.dtype).expand_as(A))
    G = torch.cat([ms.cube_rotations(), A])
    gap = lambda R: torch.rad2deg(roma.rotmat_geodesic_distance(G, R.expand_as(G))).min().item()
    assert min(gap(g) for g in G[1:]) == pytest.approx(0.0, abs=1e-6)      # sanity of gap
    pairwise = torch.rad2deg(roma.rotmat_geodesic_distance(G[:, None], G[None]))
    assert (pairwise + 360 * torch.eye(len(G), dtype=G.dtype)).min().item() > 29   # distinct
    # every turn about a principal axis, after any flip, has a start within 15 degrees;
    # the cube group alone leaves up to 45
    rng = np.random.default_rng(0)
    for axis in range(3):
        for theta in rng.uniform(0, 360, 8):
            R = ms.cube_rotations()[rng.integers(24)] @ torch.tensor(
                _rot(np.eye(3)[axis], theta))
            assert gap(R) <= 15.0 + 1e-6
    cube_gap = torch.rad2deg(roma.rotmat_geodesic_distance(
        ms.cube_rotations(), torch.tensor(_rot([0.0, 0.0, 1.0], 45.0)).expand(24, 3, 3))).min()
    assert cube_gap.item() == pytest.approx(45.0)
    assert ms.axial_rotations(4).shape == (0, 3, 3)
    cube, _ = ms.start_rotations(0, axial_steps=12)
    assert cube.shape[0] == 24 + len(A) and torch.allclose(cube[0], torch.eye(3, dtype=A.dtype))
    with pytest.raises(ConfigError, match="axial_steps"):
        ms.MultiStartConfig(axial_steps=10)


def test_hypotheses_keep_the_centre_in_place():
    R = torch.tensor(_rot([0.0, 0.0, 1.0], 30))[None]
    t = torch.tensor([[0.1, 0.0, 0.5]], dtype=torch.float64)
    centre = torch.tensor([[0.01, 0.02, 0.03]], dtype=torch.float64)
    cube, rand = ms.start_rotations(5, seed=0)
    Rh, th = ms.seed_hypotheses(R, t, centre, torch.eye(3, dtype=torch.float64)[None], cube, rand)
    assert Rh.shape == (1, 29, 3, 3) and th.shape == (1, 29, 3)
    posed = (Rh @ centre.view(1, 1, 3, 1)).squeeze(-1) + th
    assert torch.allclose(posed, (R @ centre.view(1, 3, 1)).squeeze(-1) + t)
    assert torch.allclose(Rh[:, 0], R) and torch.allclose(th[:, 0], t)


def test_correlation_ignores_gain_and_offset_of_the_light():
    g = torch.Generator().manual_seed(0)
    a = torch.rand(1, 200, 3, generator=g, dtype=torch.float64)
    w = torch.ones(1, 200, dtype=torch.float64)
    assert ms.weighted_correlation(0.5 * a + 0.2, a, w).item() == pytest.approx(1.0)
    assert ms.weighted_correlation(1 - a, a, w).item() == pytest.approx(-1.0)
    assert ms.weighted_correlation(torch.full_like(a, 0.3), a, w).item() == 0.0


def test_free_space_counts_points_in_front_of_the_observed_depth():
    K = torch.tensor([[[500.0, 0, 32], [0, 500.0, 32], [0, 0, 1]]], dtype=torch.float64)
    box = torch.tensor([[0, 0, 64, 64]])
    depth = torch.full((1, 32, 32), 1.0, dtype=torch.float64)          # a wall at 1 m
    pts = torch.zeros(1, 2, 10, 3, dtype=torch.float64)
    pts[..., 0] = torch.linspace(-0.02, 0.02, 10, dtype=torch.float64)
    pts[:, 0, :, 2] = 0.9                                                # in front: seen
    pts[:, 1, :, 2] = 1.1                                                # behind: hidden
    viol = ms.free_space_violation(pts, depth, K, box, 0.015)
    assert viol[0, 0].item() == 1.0 and viol[0, 1].item() == 0.0
    no_depth = ms.free_space_violation(pts, torch.zeros_like(depth), K, box, 0.015)
    assert no_depth.abs().sum().item() == 0.0
    eroded = ms.eroded_depth(torch.tensor([[[0.0, 2.0, 1.0]] * 3]), 3)
    assert eroded[0, 1].tolist() == [2.0, 1.0, 1.0]


def test_multi_start_recovers_a_flipped_pose_that_icp_cannot(box):
    # the estimate: the true pose turned 180 degrees about the box's short axis (z), which
    # puts the same faces where the true ones are: only the texture tells them apart
    flip = _rot([0.0, 0.0, 1.0], 180.0)
    R_true, t_true = torch.tensor(box["R"])[None], torch.tensor(box["t"])[None]
    R0 = R_true @ torch.tensor(flip)[None]
    R0 = torch.tensor(_rot([0.2, 0.1, 1.0], 12.0))[None] @ R0               # and a bit off
    t0 = t_true + torch.tensor([[0.01, -0.005, 0.008]], dtype=torch.float64)
    model = torch.tensor(box["surface"][:500])[None]
    scene = torch.tensor(box["scene"])[None]
    colours = torch.tensor(box["scene_col"])[None]

    Ri, ti, _ = icp(R0, t0, model, scene, iterations=30, max_distance=0.03)
    assert add(Ri, ti, R_true, t_true, model).item() > 0.05                # ICP: wrong end

    surfaces = ms.SurfaceIndex({7: (box["surface"], (box["colours"] * 255).astype(np.uint8))})
    K = torch.tensor([[[600.0, 0, 320], [0, 600.0, 240], [0, 0, 1]]], dtype=torch.float64)
    depth = torch.zeros(1, 64, 64, dtype=torch.float64)                     # no depth map
    box_px = torch.tensor([[200, 120, 440, 360]])
    R, t, info = ms.multi_start_icp(R0, t0, [7], scene, colours, model,
                                    torch.zeros(1, 3, dtype=torch.float64), surfaces, depth, K,
                                    box_px, ms.MultiStartConfig(n_random=8))
    assert add(R, t, R_true, t_true, model).item() < 0.005
    assert info["hypotheses"] == 24 + 144 + 8 and info["colour"].item() > 0.6   # green is flat: 0

    # without colours the two ends are equally good: the verification cannot choose
    grey = ms.SurfaceIndex({7: (box["surface"], None)})
    _, _, info = ms.multi_start_icp(R0, t0, [7], scene, colours, model,
                                    torch.zeros(1, 3, dtype=torch.float64), grey, depth, K,
                                    box_px, ms.MultiStartConfig(n_random=8))
    assert info["colour"].item() == 0.0


def test_bad_options_are_refused():
    with pytest.raises(ConfigError, match="erode"):
        ms.MultiStartConfig(erode=4)
    with pytest.raises(ConfigError, match="top"):
        ms.MultiStartConfig(top=0)


def _cylinder(n: int, radius=0.04, height=0.1, seed: int = 0):
    """n points on a cylinder's side about z, coloured by azimuth: (points, colours uint8)."""
    rng = np.random.default_rng(seed)
    a = rng.uniform(-np.pi, np.pi, n)
    p = np.stack([radius * np.cos(a), radius * np.sin(a), rng.uniform(-height / 2, height / 2, n)], 1)
    col = np.stack([0.5 + 0.4 * np.cos(a), 0.5 + 0.4 * np.sin(a), 0.5 * np.ones(n)], 1)
    return p, (255 * col).astype(np.uint8)


def _axis_angle_error(R_a, R_b) -> float:
    """Angle (degrees) of the relative rotation."""
    c = (np.trace(np.asarray(R_a).T @ np.asarray(R_b)) - 1) / 2
    return math.degrees(math.acos(np.clip(c, -1, 1)))


def test_coloured_icp_turns_a_can_about_its_axis_where_geometric_icp_cannot():
    surface, colours = _cylinder(8192)
    R = _rot([1.0, 0.0, 0.0], 100)                  # the axis lies across the view
    t = np.array([0.0, 0.0, 0.5])
    X = surface @ R.T + t
    radial = surface * np.array([1.0, 1.0, 0.0]) @ R.T
    front = np.flatnonzero((radial * X).sum(1) < 0)[:600]          # the camera-facing half
    scene = torch.tensor(X[front])[None]
    scene_col = torch.tensor(colours[front] / 255.0)[None]
    R0 = torch.tensor(R @ _rot([0.0, 0.0, 1.0], 35))[None]          # turned about its own axis
    t0 = torch.tensor(t)[None]
    surf = ms.SurfaceIndex({1: (surface, colours)})
    Rg, _, _ = icp(R0, t0, torch.tensor(surface[::4])[None], scene, iterations=20)
    assert _axis_angle_error(Rg[0].numpy(), R) > 25               # shape alone: still turned
    Rc, tc = ms.coloured_icp(R0[:, None], t0[:, None], [1], scene, scene_col, surf,
                             iterations=10, colour_weight=0.1, max_distance=0.02)
    assert _axis_angle_error(Rc[0, 0].numpy(), R) < 3
    assert np.linalg.norm(tc[0, 0].numpy() - t) < 0.003


def test_icp_colour_features_ignore_the_brightness_of_the_light():
    rgb = torch.tensor([[[0.8, 0.2, 0.1], [0.2, 0.6, 0.3], [0.5, 0.5, 0.5]]], dtype=torch.float64)
    assert torch.allclose(ms.icp_colour_features(rgb), ms.icp_colour_features(0.5 * rgb))

