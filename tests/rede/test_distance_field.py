"""Distance fields of the model clouds (rede.distance_field) against exact nearest-neighbour
distances, and the DOE read through them."""
import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree

from rede.api import EstimatorSettings
from rede.core.config import ConfigError
from rede.distance_field import FieldTable, build_distance_field, field_distances
from rede.doe import candidate_field_residuals, candidate_residuals, estimate_pose
from rede.geometry import transform_points


def _box_cloud(n=400, half=(0.05, 0.03, 0.02), seed=0):
    rng = np.random.default_rng(seed)
    pts = rng.uniform(-1, 1, (n, 3)) * half
    axis = rng.integers(0, 3, n)
    pts[np.arange(n), axis] = np.sign(pts[np.arange(n), axis]) * np.asarray(half)[axis]
    return pts.astype(np.float32)


def test_field_matches_exact_distances_inside_and_beyond_the_grid():
    pts = _box_cloud()
    f = build_distance_field(pts, resolution=64, margin=0.02)
    spacing = float(((f.hi - f.lo) / 63).max())
    rng = np.random.default_rng(1)
    near = pts[rng.integers(0, len(pts), 500)] + rng.normal(0, 0.01, (500, 3))
    far = rng.normal(0, 0.2, (200, 3))                    # most of them beyond the grid
    q = np.concatenate([near, far]).astype(np.float32)
    exact, _ = cKDTree(pts).query(q)
    got = field_distances(f.grid[None], f.lo[None], f.hi[None], torch.from_numpy(q)[None])[0]
    err = np.abs(got.numpy() - exact)
    inside = ((q >= f.lo.numpy()) & (q <= f.hi.numpy())).all(1)
    assert inside.sum() > 400 and (~inside).sum() > 100
    # trilinear interpolation of a distance: off by less than a grid spacing, mostly far less
    assert err[inside].max() < spacing and np.median(err[inside]) < 0.25 * spacing
    # beyond the grid: an upper bound that grows with the distance (triangle inequality)
    assert (got.numpy()[~inside] >= exact[~inside] - spacing).all()
    assert np.corrcoef(got.numpy()[~inside], exact[~inside])[0, 1] > 0.99
    # exact at the grid nodes
    node = torch.stack([f.lo, f.hi])[[0, 1, 0], [0, 1, 2]].view(1, 1, 3)
    assert float(field_distances(f.grid[None], f.lo[None], f.hi[None], node)) == \
        pytest.approx(float(cKDTree(pts).query(node[0].numpy())[0][0]), abs=1e-6)


def test_field_distances_are_batched_per_object_and_differentiable():
    a, b = _box_cloud(seed=0), _box_cloud(half=(0.02, 0.02, 0.08), seed=1)
    table = FieldTable(torch.from_numpy(np.stack([a, b])), resolution=32)
    grid, lo, hi = table(torch.tensor([1, 0, 1]))
    assert grid.shape == (3, 32, 32, 32) and lo.shape == hi.shape == (3, 3)
    q = torch.zeros(3, 5, 3, dtype=torch.float64, requires_grad=True)
    d = field_distances(grid, lo, hi, q)
    v = d.detach()
    assert d.dtype == torch.float64 and d.shape == (3, 5)
    assert float(v[0, 0]) == pytest.approx(float(v[2, 0])) != pytest.approx(float(v[1, 0]))
    d.sum().backward()
    assert q.grad is not None and torch.isfinite(q.grad).all()
    assert len(table._fields) == 2                        # each object's field built once
    with pytest.raises(ValueError, match="field_distances"):
        field_distances(grid, lo, hi, q[:2])


def test_doe_through_the_field_scores_and_picks_like_the_exact_residuals():
    """The same candidates scored both ways: residuals within a fraction of a millimetre,
    the same best candidate, the same pose from estimate_pose."""
    torch.manual_seed(0)
    model = torch.from_numpy(_box_cloud(500))
    B, N, K = 4, 256, 9
    R = torch.linalg.qr(torch.randn(B, 3, 3))[0]
    R = R * torch.linalg.det(R).sign().view(B, 1, 1)
    t = torch.randn(B, 3) * 0.1 + torch.tensor([0.0, 0.0, 0.8])
    idx = torch.randint(0, len(model), (B, N))
    points = transform_points(R, t, model[idx]) + 0.001 * torch.randn(B, N, 3)
    kps = model[torch.randperm(len(model))[:K]].expand(B, K, 3)
    true_kps = transform_points(R, t, kps)
    offsets = (true_kps.unsqueeze(1) - points.unsqueeze(2)) + 0.01 * torch.randn(B, N, K, 3)
    conf = torch.rand(B, N, K)
    mp = model.expand(B, -1, -1)
    field = FieldTable(model[None], resolution=64)(torch.zeros(B, dtype=torch.long))
    common = dict(temperature=1e-4, bank_sizes=(3, 7, 8, 9), generator=None)
    exact = estimate_pose(points, offsets, conf, kps, mp, **common)
    read = estimate_pose(points, offsets, conf, kps, mp, residual_field=field, **common)
    assert torch.allclose(exact.candidates_R, read.candidates_R)     # the same bank
    assert (exact.residuals - read.residuals).abs().max() < 3e-4
    assert torch.equal(exact.residuals.argmin(-1), read.residuals.argmin(-1))
    trace = (exact.R.transpose(1, 2) @ read.R).diagonal(dim1=1, dim2=2).sum(-1)
    angle = torch.arccos(((trace - 1) / 2).clamp(-1, 1))
    assert float(angle.max()) < np.radians(0.5)
    assert torch.allclose(candidate_field_residuals(exact.candidates_R, exact.candidates_t,
                                                    points, field), read.residuals)
    assert torch.allclose(candidate_residuals(exact.candidates_R, exact.candidates_t, mp,
                                              points), exact.residuals)
    with pytest.raises(ValueError, match="n_model_points"):
        estimate_pose(points, offsets, conf, kps, mp, residual_field=field, n_model_points=64,
                      **common)


def test_settings_check_the_field_resolution():
    from rede.evaluate import distance_field_settings

    assert EstimatorSettings().distance_field == 64
    assert EstimatorSettings(distance_field=None).distance_field is None
    with pytest.raises(ConfigError, match="distance_field"):
        EstimatorSettings(distance_field=1)
    # --distance-field: unset keeps the default, 0 is the k-d tree, N a resolution
    assert distance_field_settings(None) == {}
    assert distance_field_settings(0) == {"distance_field": None}
    assert distance_field_settings(48) == {"distance_field": 48}


def test_estimator_reads_the_field_only_where_it_scores_on_all_model_points(tmp_path):
    """PoseEstimator.distance_field: the resolution in use, None for a model-point subset,
    another solver or the k-d tree; residual_field builds the fields only then."""
    import dataclasses

    from rede.api import PoseEstimator
    from tests.fixtures import rede as fixtures_rede

    root = fixtures_rede.build(tmp_path / "bop")
    pe = PoseEstimator.from_checkpoint(
        fixtures_rede.untrained_checkpoint(root, tmp_path / "m.pt"))
    idx = torch.tensor([0, 0])
    assert pe.distance_field == 64
    grid, lo, hi = pe.residual_field(idx)
    assert grid.shape == (2, 64, 64, 64)
    for other in (dict(n_model_points=64), dict(method="svd"), dict(distance_field=None)):
        pe.settings = dataclasses.replace(pe.settings, **other)
        assert pe.distance_field is None and pe.residual_field(idx) is None, other
        pe.settings = dataclasses.replace(pe.settings, n_model_points=None, method="doe",
                                          distance_field=64)
