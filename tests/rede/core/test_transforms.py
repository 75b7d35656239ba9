import numpy as np
from scipy.spatial.transform import Rotation

from rede.core.transforms import (
    backproject_depth,
    backproject_pixels,
    invert_rigid,
    project,
    transform_points,
)

K = np.array([[500.0, 0.0, 32.0], [0.0, 480.0, 24.0], [0.0, 0.0, 1.0]])


def test_project_backproject_round_trip():
    rng = np.random.default_rng(0)
    depth = rng.uniform(0.4, 1.5, (48, 64)).astype(np.float32)
    depth[rng.random((48, 64)) < 0.2] = 0
    mask = rng.random((48, 64)) < 0.7
    pts = backproject_depth(depth, K, mask)
    v, u = np.nonzero((depth > 0) & mask)
    assert pts.shape == (len(u), 3)
    assert np.allclose(pts[:, 2], depth[v, u])
    assert np.allclose(project(pts, K), np.stack([u, v], -1), atol=1e-6)
    assert len(backproject_depth(depth, K)) == int((depth > 0).sum())
    assert np.allclose(backproject_pixels(u, v, depth[v, u], K), pts)


def test_skewed_intrinsics_round_trip():
    Ks = K.copy()
    Ks[0, 1] = 3.0
    p = np.array([[0.05, -0.02, 0.7], [-0.1, 0.04, 1.2]])
    uv = project(p, Ks)
    assert np.allclose(backproject_pixels(uv[:, 0], uv[:, 1], p[:, 2], Ks), p)


def test_backproject_pixels_is_the_inverse_intrinsics_for_any_camera_matrix():
    """Pinhole matrices (with and without skew) take back-substitution, any other matrix
    the inverse: both give ``K^-1 (u, v, 1) z``."""
    rng = np.random.default_rng(4)
    u, v = rng.uniform(0, 64, 50), rng.uniform(0, 48, 50)
    z = rng.uniform(0.3, 2.0, 50).astype(np.float32)
    skewed = K.copy()
    skewed[0, 1] = 3.0
    general = K.copy()
    general[2] = [1e-4, -2e-4, 1.0]             # not a pinhole matrix
    for cam in (K, skewed, general):
        want = (np.stack([u, v, np.ones_like(u)], 1) @ np.linalg.inv(cam).T) \
            * z.astype(np.float64)[:, None]
        got = backproject_pixels(u, v, z, cam)
        assert got.dtype == np.float64 and got.shape == (50, 3)
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-15)


def test_invert_and_transform_rigid():
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec([0.3, -1.1, 0.4]).as_matrix()
    T[:3, 3] = [0.1, -0.2, 0.5]
    assert np.allclose(invert_rigid(T) @ T, np.eye(4))
    p = np.random.default_rng(1).normal(size=(2, 5, 3))
    assert np.allclose(transform_points(invert_rigid(T), transform_points(T, p)), p)


def test_points_behind_the_focal_plane_do_not_warn():
    import warnings
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        uv = project(np.array([[0.1, 0.0, 0.0]]), K)
    assert not np.isfinite(uv).all()
