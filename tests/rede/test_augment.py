"""Mask degradation and RGB-D augmentations: shapes, dtypes, seeding and their promises."""
import cv2
import numpy as np
import pytest

from rede import augment as A
from rede.core.config import ConfigError
from rede.masks import MaskNoiseConfig, degrade_mask, shift_mask


def _ellipse_mask(H=120, W=160):
    m = np.zeros((H, W), np.uint8)
    cv2.ellipse(m, (70, 60), (30, 20), 20, 0, 360, 1, -1)
    return m.astype(bool)


def _rgbd(seed=0, H=64, W=64):
    rng = np.random.default_rng(seed)
    rgb = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
    depth = rng.uniform(0.4, 0.6, (H, W)).astype(np.float32)
    depth[:4] = 0.0
    depth[4:6, :10] = np.nan
    mask = np.zeros((H, W), bool)
    mask[16:48, 12:52] = True
    return rgb, depth, mask


# --------------------------------------------------------------------------- masks
def test_noisy_masks_differ_but_keep_most_of_the_object():
    gt = _ellipse_mask()
    cfg = MaskNoiseConfig()
    changed = 0
    for s in range(40):
        noisy = degrade_mask(gt, np.random.default_rng(s), cfg)
        assert noisy.shape == gt.shape and noisy.dtype == bool
        assert noisy.any()
        assert (noisy & gt).sum() >= cfg.min_keep_fract * gt.sum()
        changed += not np.array_equal(noisy, gt)
    assert changed >= 35
    a = degrade_mask(gt, np.random.default_rng(7), cfg)
    np.testing.assert_array_equal(a, degrade_mask(gt, np.random.default_rng(7), cfg))


def test_each_degradation_does_what_it_says():
    gt = _ellipse_mask()
    off = dict(erode_prob=0.0, dilate_prob=0.0, shift_prob=0.0, blob_prob=0.0)
    rng = np.random.default_rng(0)
    eroded = degrade_mask(gt, rng, MaskNoiseConfig(**{**off, "erode_prob": 1.0}))
    assert eroded.sum() < gt.sum() and not (eroded & ~gt).any()
    dilated = degrade_mask(gt, rng, MaskNoiseConfig(**{**off, "dilate_prob": 1.0}))
    assert dilated.sum() > gt.sum() and not (gt & ~dilated).any()
    holes = degrade_mask(gt, rng, MaskNoiseConfig(**{**off, "blob_prob": 1.0}))
    assert holes.sum() < gt.sum() and not (holes & ~gt).any()
    shifted = [degrade_mask(gt, np.random.default_rng(s), MaskNoiseConfig(**{**off, "shift_prob": 1.0}))
               for s in range(10)]
    assert all(abs(int(m.sum()) - int(gt.sum())) == 0 for m in shifted)  # far from the border
    assert any(not np.array_equal(m, gt) for m in shifted)
    np.testing.assert_array_equal(degrade_mask(gt, rng, MaskNoiseConfig(**off)), gt)


def test_masks_never_empty_unless_forced():
    tiny = np.zeros((50, 50), bool)
    tiny[20:22, 30:32] = True
    harsh = MaskNoiseConfig(erode_prob=1.0, dilate_prob=0.0, morph_max_px=5, blob_prob=1.0,
                            blob_radius=(0.5, 1.0))
    for s in range(20):
        assert degrade_mask(tiny, np.random.default_rng(s), harsh).any()
    empty = np.zeros((50, 50), bool)
    assert not degrade_mask(empty, np.random.default_rng(0)).any()
    forced = degrade_mask(tiny, np.random.default_rng(0), MaskNoiseConfig(drop_prob=1.0))
    assert forced.shape == tiny.shape and not forced.any()


def test_shift_mask_zero_fills():
    m = np.zeros((5, 6), bool)
    m[0, 0] = m[4, 5] = True
    s = shift_mask(m, 1, 2)
    assert s[2, 1] and s.sum() == 1        # the other pixel left the image, no wrap-around
    assert not shift_mask(m, 6, 0).any()


def test_bad_mask_noise_config_is_a_config_error():
    with pytest.raises(ConfigError, match="erode_prob"):
        MaskNoiseConfig(erode_prob=0.8, dilate_prob=0.5)
    with pytest.raises(ConfigError, match="min_keep_fract"):
        MaskNoiseConfig(min_keep_fract=1.5)


# --------------------------------------------------------------------------- photometric
def test_photometric_keeps_shape_dtype_and_is_seeded():
    rgb, _, _ = _rgbd()
    cfg = A.AugmentConfig()
    out = A.augment_photometric(rgb, np.random.default_rng(3), cfg)
    assert out.shape == rgb.shape and out.dtype == np.uint8
    np.testing.assert_array_equal(out, A.augment_photometric(rgb, np.random.default_rng(3), cfg))
    assert not np.array_equal(out, A.augment_photometric(rgb, np.random.default_rng(4), cfg))
    assert not np.array_equal(out, rgb)


def test_color_jitter_identity_and_brightness():
    rgb, _, _ = _rgbd()
    still = A.AugmentConfig(brightness=0, contrast=0, saturation=0, hue=0)
    np.testing.assert_array_equal(A.color_jitter(rgb, np.random.default_rng(0), still), rgb)
    gray = np.full((8, 8, 3), 100, np.uint8)
    bright = A.AugmentConfig(brightness=0.5, contrast=0, saturation=0, hue=0)
    means = [A.color_jitter(gray, np.random.default_rng(s), bright).mean() for s in range(10)]
    assert min(means) < 95 and max(means) > 105
    hue = A.AugmentConfig(brightness=0, contrast=0, saturation=0, hue=0.3)
    red = np.zeros((4, 4, 3), np.uint8)
    red[..., 0] = 200
    shifted = [A.color_jitter(red, np.random.default_rng(s), hue) for s in range(5)]
    assert any(s[..., 1:].max() > 50 for s in shifted)   # hue moved away from pure red


def test_standard_normal_u16_is_a_reproducible_standard_normal():
    from scipy import stats

    x = A.standard_normal_u16(np.random.default_rng(0), (200_000,))
    assert x.dtype == np.float32 and x.shape == (200_000,)
    assert abs(x.mean()) < 0.01 and x.std() == pytest.approx(1.0, abs=0.01)
    assert stats.kstest(x, "norm").pvalue > 0.01
    assert 4.0 < np.abs(x).max() < 4.4           # the outermost bins: +-4.32 sigma
    np.testing.assert_array_equal(A.standard_normal_u16(np.random.default_rng(5), (3, 4)),
                                  A.standard_normal_u16(np.random.default_rng(5), (3, 4)))
    assert not np.array_equal(A.standard_normal_u16(np.random.default_rng(5), (3, 4)),
                              A.standard_normal_u16(np.random.default_rng(6), (3, 4)))


def test_rgb_noise_std():
    img = np.full((100, 100, 3), 128, np.uint8)
    out = A.add_rgb_noise(img, np.random.default_rng(0), 5.0)
    assert out.dtype == np.uint8 and out.std() == pytest.approx(5.0, rel=0.1)
    np.testing.assert_array_equal(A.add_rgb_noise(img, np.random.default_rng(0), 0.0), img)


@pytest.mark.parametrize("std", [3.0, 12.0, 40.0])   # 40: the int16 table
def test_rgb_noise_is_the_rounded_clipped_sum_of_the_u16_normal(std):
    img = np.random.default_rng(1).integers(0, 256, (64, 48, 3)).astype(np.uint8)
    img[:8] = 0                                  # saturation at both ends
    img[8:16] = 255
    out = A.add_rgb_noise(img, np.random.default_rng(7), std)
    noise = A.standard_normal_u16(np.random.default_rng(7), img.shape) * np.float32(std)
    want = np.clip(img.astype(np.float32) + noise, 0, 255).round().astype(np.uint8)
    assert out.dtype == np.uint8 and out.shape == img.shape
    np.testing.assert_array_equal(out, want)
    assert (out[:8] == 0).mean() > 0.4 and (out[8:16] == 255).mean() > 0.4
    # the same draws as standard_normal_u16: what the generator gives next is unchanged
    r1, r2 = np.random.default_rng(3), np.random.default_rng(3)
    A.add_rgb_noise(img, r1, std)
    A.standard_normal_u16(r2, img.shape)
    assert r1.integers(1 << 30) == r2.integers(1 << 30)


def test_hue_shift_table_is_a_modular_shift_of_the_hue_only():
    hsv = np.random.default_rng(2).integers(0, 256, (20, 30, 3)).astype(np.uint8)
    hsv[..., 0] %= 180
    for shift in (1, 5, 175, 179):
        out = cv2.LUT(hsv, A._hue_shift_table(shift))
        np.testing.assert_array_equal(out[..., 0], (hsv[..., 0].astype(int) + shift) % 180)
        np.testing.assert_array_equal(out[..., 1:], hsv[..., 1:])


# --------------------------------------------------------------------------- geometric
def test_depth_noise_only_on_valid_pixels():
    _, depth, _ = _rgbd()
    out = A.add_depth_noise(depth, np.random.default_rng(0), 0.002)
    assert out.dtype == np.float32 and out.shape == depth.shape
    valid = np.isfinite(depth) & (depth > 0)
    assert np.all(out[depth == 0] == 0) and np.all(np.isnan(out[np.isnan(depth)]))
    diff = out[valid] - depth[valid]
    assert diff.std() == pytest.approx(0.002, rel=0.1) and abs(diff.mean()) < 2e-4


def test_random_textures_of_each_kind():
    kinds = {}
    for seed in range(60):
        kind = int(np.random.default_rng(seed).integers(3))    # random_texture's first draw
        tex = A.random_texture(np.random.default_rng(seed), 37, 53)
        assert tex.dtype == np.uint8 and tex.shape == (37, 53, 3)
        kinds.setdefault(kind, []).append(tex)
    assert set(kinds) == {0, 1, 2}
    for tex in kinds[0]:                          # a solid colour with pixel noise
        assert len(np.unique(tex.reshape(-1, 3), axis=0)) > 50
    for tex in kinds[1]:                          # stripes of two colours
        colours, count = np.unique(tex.reshape(-1, 3), axis=0, return_counts=True)
        assert len(colours) <= 2 and (len(colours) == 1 or count.min() > 37)


def test_occluders_hide_part_of_the_object_consistently():
    rgb, depth, mask = _rgbd()
    cfg = A.AugmentConfig(max_occluders=2, occluder_invalid_prob=0.0)
    hits = 0
    for s in range(20):
        r2, d2, m2 = A.paste_occluders(rgb, depth, mask, np.random.default_rng(s), cfg)
        assert (r2.shape, r2.dtype, d2.dtype, m2.dtype) == (rgb.shape, np.uint8, np.float32, bool)
        assert not (m2 & ~mask).any()                                  # only removes pixels
        assert m2.sum() >= (1 - cfg.occluder_max_cover) * mask.sum() - 1
        hidden = mask & ~m2
        if hidden.any():
            hits += 1
            # occluder pixels lie in front of the object and changed colour somewhere
            assert np.all(d2[hidden] < depth[hidden])
            assert (r2[hidden] != rgb[hidden]).any()
        still = mask & m2                       # visible object pixels are left alone
        np.testing.assert_array_equal(r2[still], rgb[still])
        np.testing.assert_array_equal(d2[still], depth[still])
        np.testing.assert_array_equal(m2 | hidden, mask)
    assert hits >= 15
    a = A.paste_occluders(rgb, depth, mask, np.random.default_rng(1), cfg)
    b = A.paste_occluders(rgb, depth, mask, np.random.default_rng(1), cfg)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)


def test_occluders_without_depth_invalidate_it():
    rgb, depth, mask = _rgbd()
    cfg = A.AugmentConfig(occluder_invalid_prob=1.0)
    _, d2, m2 = A.paste_occluders(rgb, depth, mask, np.random.default_rng(0), cfg)
    hidden = mask & ~m2
    assert hidden.any() and np.all(d2[hidden] == 0)


def test_augment_roi_does_not_touch_its_inputs():
    rgb, depth, mask = _rgbd()
    copies = rgb.copy(), depth.copy(), mask.copy()
    out = A.augment_roi(rgb, depth, mask, np.random.default_rng(0), A.AugmentConfig(occluder_prob=1.0))
    assert [o.shape for o in out] == [rgb.shape, depth.shape, mask.shape]
    for x, y in zip((rgb, depth, mask), copies):
        np.testing.assert_array_equal(x, y)
