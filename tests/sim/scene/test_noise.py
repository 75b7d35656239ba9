import numpy as np
import pytest

from rede.core.errors import UserError
from sim.scene.noise import DepthNoiseConfig, apply_depth_noise, axial_std, depth_edges

H, W = 120, 160

# only the axial Gaussian: no lateral jitter, no drop-outs
AXIAL_ONLY = DepthNoiseConfig(lateral_std_px=0.0, edge_drop_prob=0.0, edge_band_drop_prob=0.0,
                              dark_drop_prob=0.0, hole_fraction=0.0)


def _step(near=0.6, far=1.0):
    d = np.full((H, W), far, np.float32)
    d[:, W // 2:] = near
    return d


def test_zero_stays_zero():
    rng = np.random.default_rng(0)
    d = _step()
    d[rng.random((H, W)) < 0.2] = 0
    d[:20] = 0
    out = apply_depth_noise(d, np.random.default_rng(1))
    assert out.dtype == np.float32 and out.shape == d.shape
    assert np.all(out[d == 0] == 0)
    assert np.all(out >= 0)


def test_disabled_is_identity():
    d = _step()
    out = apply_depth_noise(d, np.random.default_rng(0), DepthNoiseConfig(enabled=False))
    assert np.array_equal(out, d) and out is not d


def test_axial_std_grows_with_distance():
    rng = np.random.default_rng(0)
    stds = []
    for z in (0.5, 1.0, 1.5):
        d = np.full((H, W), z, np.float32)
        out = apply_depth_noise(d, rng, AXIAL_ONLY)
        assert np.all(out > 0)
        stds.append(float(np.std(out - d)))
        assert stds[-1] == pytest.approx(axial_std(z, AXIAL_ONLY), rel=0.1)
    assert stds[0] < stds[1] < stds[2]
    assert abs(np.mean(out - d)) < 3 * stds[-1] / np.sqrt(H * W) + 1e-5   # unbiased


def test_edge_pixels_are_dropped():
    d = _step()
    edges = depth_edges(d, 0.01)
    assert edges[:, W // 2 - 1:W // 2 + 1].all() and edges.sum() == 2 * H
    cfg = DepthNoiseConfig(hole_fraction=0.0)
    out = apply_depth_noise(d, np.random.default_rng(0), cfg)
    on_edge = (out[:, W // 2 - 2:W // 2 + 2] == 0).mean()
    far_away = (out[:, :W // 4] == 0).mean()
    assert on_edge > 0.4
    assert far_away < 0.01


def test_dark_surfaces_drop_out():
    d = np.full((H, W), 0.8, np.float32)
    rgb = np.full((H, W, 3), 200, np.uint8)
    rgb[:, :W // 2] = 3
    cfg = DepthNoiseConfig(hole_fraction=0.0, edge_drop_prob=0.0, edge_band_drop_prob=0.0)
    out = apply_depth_noise(d, np.random.default_rng(0), cfg, rgb=rgb)
    dark = (out[:, :W // 2 - 4] == 0).mean()
    bright = (out[:, W // 2 + 4:] == 0).mean()
    assert dark > 0.6 and bright == 0.0


def test_holes_cover_about_the_configured_fraction():
    d = np.full((480, 640), 0.8, np.float32)
    cfg = DepthNoiseConfig(hole_fraction=0.01, lateral_std_px=0.0, edge_drop_prob=0.0,
                           edge_band_drop_prob=0.0)
    frac = np.mean([(apply_depth_noise(d, np.random.default_rng(s), cfg) == 0).mean()
                    for s in range(5)])
    assert 0.005 < frac < 0.02


def test_lateral_jitter_ragged_silhouette():
    d = _step()
    cfg = DepthNoiseConfig(axial_std_base=0.0, axial_std_quad=0.0, edge_drop_prob=0.0,
                           edge_band_drop_prob=0.0, hole_fraction=0.0, lateral_std_px=1.0)
    out = apply_depth_noise(d, np.random.default_rng(0), cfg)
    assert set(np.unique(out)) <= {np.float32(0.6), np.float32(1.0)}
    changed = out != d
    assert changed.any()
    assert not changed[:, :W // 2 - 5].any() and not changed[:, W // 2 + 5:].any()


def test_deterministic_for_a_seed():
    d = _step()
    rgb = np.random.default_rng(3).integers(0, 255, (H, W, 3), dtype=np.uint8)
    a = apply_depth_noise(d, np.random.default_rng(7), rgb=rgb)
    b = apply_depth_noise(d, np.random.default_rng(7), rgb=rgb)
    c = apply_depth_noise(d, np.random.default_rng(8), rgb=rgb)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)


@pytest.mark.parametrize("kwargs", [dict(edge_drop_prob=1.5), dict(axial_std_quad=-0.1),
                                    dict(hole_fraction=-0.01)])
def test_bad_noise_config_is_a_user_error(kwargs):
    with pytest.raises(UserError):
        DepthNoiseConfig(**kwargs)
