"""The learning diagnostics: keypoint error and spread, the floor pose, rotation summaries."""
from __future__ import annotations

import numpy as np
import pytest
import roma
import torch

from rede import metrics


def _kps(n=5, k=9, seed=0):
    return np.random.default_rng(seed).normal(0, 0.05, (n, k, 3))


def test_keypoint_error_of_a_shift_is_its_length():
    g = _kps()
    err = metrics.keypoint_error(g + np.array([0.0, 0.01, 0.0]), g)
    np.testing.assert_allclose(err, 0.01, atol=1e-12)
    np.testing.assert_allclose(metrics.keypoint_error(g, g), 0.0, atol=1e-15)


def test_spread_ratio_of_collapsed_keypoints():
    g = _kps()
    centre = g.mean(1, keepdims=True)
    collapsed = centre + 0.3 * (g - centre) + 0.02       # shrunk about the centre, then moved
    np.testing.assert_allclose(metrics.keypoint_spread_ratio(collapsed, g), 0.3, rtol=1e-9)
    R = roma.random_rotmat(5, generator=torch.Generator().manual_seed(1)).double().numpy()
    turned = np.einsum("bij,bkj->bki", R, g)               # a rigid motion keeps the spread
    np.testing.assert_allclose(metrics.keypoint_spread_ratio(turned, g), 1.0, rtol=1e-6)


def test_floor_pose_keeps_the_centroid_and_draws_uniform_rotations():
    n = 4000
    rng = np.random.default_rng(3)
    pts = rng.normal(0, 0.04, (300, 3)) + np.array([0.02, -0.01, 0.05])   # off-centre model
    R_gt = roma.random_rotmat(n, generator=torch.Generator().manual_seed(0)).double().numpy()
    t_gt = rng.normal(0, 0.3, (n, 3)) + np.array([0, 0, 1.0])
    R, t = metrics.centroid_random_rotation(R_gt, t_gt, pts, seed=7)
    m0 = pts.mean(0)
    np.testing.assert_allclose(R @ m0 + t, R_gt @ m0 + t_gt, atol=1e-12)
    err = metrics.rotation_error_deg(R, R_gt)
    # the geodesic angle of a uniform rotation has median 132.2 degrees
    assert 128.0 < np.median(err) < 136.0
    R2, _ = metrics.centroid_random_rotation(R_gt, t_gt, pts, seed=7)
    R3, _ = metrics.centroid_random_rotation(R_gt, t_gt, pts, seed=8)
    np.testing.assert_array_equal(R, R2)
    assert not np.allclose(R, R3)


def test_rotation_summary_skips_symmetric_objects():
    obj = np.array([1, 1, 1, 2, 2, 3])
    rot = np.array([10.0, 20.0, 90.0, 170.0, 175.0, np.nan])
    sym = np.array([False, False, False, True, True, False])
    kp_err = np.array([0.01, 0.02, 0.03, 0.04, 0.05, np.nan])
    spread = np.array([1.0, 0.5, 0.9, 0.2, 0.3, np.nan])
    rows, overall = metrics.rotation_summary(obj, rot, sym, kp_err, spread)
    by = {r.obj_id: r for r in rows}
    assert by[1].count == 3 and by[1].rot_median_deg == pytest.approx(20.0)
    assert by[1].rot_p90_deg == pytest.approx(np.percentile([10, 20, 90], 90))
    assert by[2].count == 0 and np.isnan(by[2].rot_median_deg)     # symmetric: no rotation
    assert by[2].kp_err_mm == pytest.approx(45.0)                   # but keypoints count
    assert overall.count == 3 and overall.rot_median_deg == pytest.approx(20.0)
    assert overall.kp_err_mm == pytest.approx(30.0)
    assert overall.kp_spread_ratio == pytest.approx(0.5)
    text = metrics.format_rotation_table(rows, overall)
    assert "rot med" in text and "non-symmetric" in text
