"""The BOP pose dataset and its preprocessing, on a tiny ray-cast data set."""
import shutil

import cv2
import numpy as np
import pytest
import torch
import trimesh
from scipy.spatial import cKDTree
from torch.utils.data import DataLoader

from rede.augment import AugmentConfig
from rede.core import bop
from rede.core.config import ConfigError
from rede.data import (
    IMAGENET_MEAN,
    IMAGENET_STD,
    BOPPoseDataset,
    DataConfig,
    DataError,
    crop_and_sample,
    extract_roi,
    normalize_rgb,
    square_box,
    worker_init_fn,
)
from rede.loss import keypoint_offsets
from tests.fixtures import bop as fixtures_bop

CFG = DataConfig(num_points=128, crop_size=32, min_valid_points=20, n_model_points=200)


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    return fixtures_bop.build_dataset(tmp_path_factory.mktemp("bop"), n_scenes=2)


@pytest.fixture(scope="module")
def dense_models():
    return {i: cKDTree(trimesh.sample.sample_surface(m, 60_000, seed=0)[0])
            for i, m in fixtures_bop.object_meshes().items()}


def _annotations(root, split="test"):
    out = []
    for sid in bop.list_scenes(root, split):
        for im_id, anns in bop.load_scene(root, split, sid)["gt"].items():
            out += [((sid, im_id, g), a) for g, a in enumerate(anns)]
    return out


def _frame_key(item):
    return tuple(int(v) for v in item["frame"])


def test_items_have_fixed_shapes_and_dtypes(root):
    ds = BOPPoseDataset(root, "test", CFG)
    item = ds[0]
    N, S, M = CFG.num_points, CFG.crop_size, CFG.n_model_points
    expect = {"rgb": ((3, S, S), torch.float32), "points": ((N, 3), torch.float32),
              "choose": ((N,), torch.int64), "R": ((3, 3), torch.float32),
              "t": ((3,), torch.float32), "model_points": ((M, 3), torch.float32),
              "keypoints": ((9, 3), torch.float32),
              "obj_id": ((), torch.int64), "obj_index": ((), torch.int64),
              "symmetric": ((), torch.bool), "diameter": ((), torch.float32),
              "frame": ((3,), torch.int64), "K": ((3, 3), torch.float32),
              "box": ((4,), torch.int64), "depth_roi": ((S, S), torch.float32),
              "depth_box": ((4,), torch.int64), "n_valid": ((), torch.int64)}
    assert set(item) == set(expect)
    for k, (shape, dtype) in expect.items():
        assert tuple(item[k].shape) == shape and item[k].dtype == dtype, k
    assert int(item["obj_index"]) == int(item["obj_id"]) - 1
    assert bool(item["symmetric"]) == (int(item["obj_id"]) == fixtures_bop.CYL_ID)


def test_points_lie_on_the_posed_model_and_targets_add_up(root, dense_models):
    ds = BOPPoseDataset(root, "test", CFG)
    for i in range(len(ds)):
        item = ds[i]
        R, t, p = item["R"].double(), item["t"].double(), item["points"].double()
        assert torch.isfinite(p).all()
        in_model = (p - t) @ R                       # R^T (p - t)
        d, _ = dense_models[int(item["obj_id"])].query(in_model.numpy())
        assert np.median(d) < 2e-3, (i, np.median(d))
        targets = keypoint_offsets(item["keypoints"], item["R"], item["t"], item["points"])
        kp_cam = item["keypoints"] @ item["R"].T + item["t"]
        assert targets.shape == (CFG.num_points, 9, 3)
        torch.testing.assert_close(targets + item["points"][:, None],
                                   kp_cam[None].expand_as(targets), atol=1e-6, rtol=0)


def test_items_share_no_memory(root):
    """The per-object tensors are made once per object: an item changed in place must not
    change the next item of the same object."""
    ds = BOPPoseDataset(root, "test", CFG)
    obj = int(ds[0]["obj_id"])
    same = next(i for i in range(1, len(ds)) if int(ds[i]["obj_id"]) == obj)
    first = ds[0]
    before = {k: v.clone() for k, v in ds[same].items()}
    for v in first.values():
        v.zero_() if v.dtype != torch.bool else v.logical_not_()
    after = ds[same]
    for k, v in before.items():
        assert torch.equal(after[k], v), k


def test_choose_indexes_the_crop_pixel_of_each_point(root):
    ds = BOPPoseDataset(root, "test", CFG)
    S = CFG.crop_size
    for i in range(len(ds)):
        item = ds[i]
        p, K = item["points"].double().numpy(), item["K"].double().numpy()
        uvw = p @ K.T
        u, v = uvw[:, 0] / uvw[:, 2], uvw[:, 1] / uvw[:, 2]
        x0, y0, x1, _ = item["box"].numpy()
        scale = S / (x1 - x0)
        cu = np.floor((np.round(u) - x0 + 0.5) * scale)
        cv_ = np.floor((np.round(v) - y0 + 0.5) * scale)
        np.testing.assert_array_equal(item["choose"].numpy(), (cv_ * S + cu).astype(np.int64))
        assert item["choose"].min() >= 0 and item["choose"].max() < S * S


def test_visibility_filter(root):
    anns = _annotations(root)
    for thr in (0.0, 0.1, 0.5, 0.9):
        cfg = DataConfig(num_points=64, crop_size=32, min_visib_fract=thr, min_valid_points=20)
        ds = BOPPoseDataset(root, "test", cfg)
        want = sorted(k for k, a in anns if a.visib_fract >= thr and a.px_count_visib >= 20
                      and a.px_count_valid >= 20)
        got = sorted(tuple(int(x) for x in r[:3]) for r in ds.source.refs)
        assert got == want
    assert len(BOPPoseDataset(root, "test", DataConfig(min_visib_fract=0.0))) > \
        len(BOPPoseDataset(root, "test", DataConfig(min_visib_fract=0.5)))
    only_cyl = BOPPoseDataset(root, "test", DataConfig(obj_ids=(2,), num_points=64, crop_size=32))
    assert {int(only_cyl[i]["obj_id"]) for i in range(len(only_cyl))} == {2}
    assert int(only_cyl[0]["obj_index"]) == 0
    with pytest.raises(DataError, match="visib_fract"):
        BOPPoseDataset(root, "test", DataConfig(min_visib_fract=1.0, obj_ids=(1,),
                                                min_valid_points=100_000))


def test_broken_samples_are_replaced_never_nan(root, tmp_path):
    broken = tmp_path / "broken"
    shutil.copytree(root, broken)
    sdir = bop.scene_dir(broken, "test", 0)
    # frame 0: the box's mask emptied; frame 3: the depth image wiped (no valid depth at all)
    box_mask = bop.image_path(sdir, "mask_visib", 0, 0)
    cv2.imwrite(str(box_mask), np.zeros((fixtures_bop.H, fixtures_bop.W), np.uint8))
    cv2.imwrite(str(bop.image_path(sdir, "depth", 3)),
                np.zeros((fixtures_bop.H, fixtures_bop.W), np.uint16))
    ds = BOPPoseDataset(broken, "test", CFG, train=True)
    bad = {(0, 0, 0), (0, 3, 0), (0, 3, 1)}
    refs = [tuple(int(x) for x in r[:3]) for r in ds.source.refs]
    assert bad <= set(refs)                     # the index (JSON) still lists them
    for i, ref in enumerate(refs):
        item = ds[i]
        for k, v in item.items():
            if v.is_floating_point():
                assert torch.isfinite(v).all(), (ref, k)
        assert _frame_key(item) not in bad
        if ref not in bad:
            assert _frame_key(item) == ref
    # and the replacement is deterministic
    i = refs.index((0, 3, 0))
    assert _frame_key(ds[i]) == _frame_key(BOPPoseDataset(broken, "test", CFG, train=True)[i])


def _flat_frame(rng, H: int = 60, W: int = 80):
    """A random (H, W) RGB image, a flat depth of 0.5 m and a 20 x 20 px mask."""
    rgb = rng.integers(0, 255, (H, W, 3), dtype=np.uint8)
    depth = np.full((H, W), 0.5, np.float32)
    mask = np.zeros((H, W), bool)
    mask[20:40, 30:50] = True
    return rgb, depth, mask


def test_crop_and_sample_rejects_unusable_input():
    rng = np.random.default_rng(0)
    K = fixtures_bop.K
    rgb, depth, mask = _flat_frame(rng)
    cfg = DataConfig(num_points=50, crop_size=16, min_valid_points=1)
    assert crop_and_sample(rgb, depth, np.zeros_like(mask), K, cfg, rng) is None
    assert crop_and_sample(rgb, np.zeros_like(depth), mask, K, cfg, rng) is None
    assert crop_and_sample(rgb, np.full_like(depth, np.nan), mask, K, cfg, rng) is None
    two = np.zeros_like(mask)
    two[25, 35:37] = True
    assert crop_and_sample(rgb, depth, two, K, cfg, rng) is None        # fewer than 3 points
    # partly NaN / infinite depth: only the valid pixels are used, repeated up to N
    d = depth.copy()
    d[20:40, 30:49] = np.nan
    d[20:30, 49] = np.inf
    out = crop_and_sample(rgb, d, mask, K, cfg, rng)
    assert out["n_valid"] == 10 and out["points"].shape == (50, 3)
    assert np.isfinite(out["points"]).all() and np.isfinite(out["rgb"]).all()
    assert len(np.unique(out["points"], axis=0)) == 10
    assert crop_and_sample(rgb, depth, mask, K, DataConfig(min_valid_points=401), rng) is None


def test_crop_box_is_square_centred_and_padded_at_borders():
    box = square_box([10, 20, 30, 10], crop_scale=1.0, crop_margin=5)
    np.testing.assert_array_equal(box, [5, 5, 45, 45])  # centre (25, 25), side 40
    img = np.arange(12, dtype=np.uint8).reshape(3, 4)
    np.testing.assert_array_equal(extract_roi(img, np.array([-1, -1, 2, 2])),
                                  [[0, 0, 0], [0, 0, 1], [0, 4, 5]])
    # an object cut by the image border: points still exact, crop padded with black
    rng = np.random.default_rng(0)
    H, W = 60, 80
    depth = np.full((H, W), 0.5, np.float32)
    mask = np.zeros((H, W), bool)
    mask[0:20, 0:10] = True
    rgb = np.full((H, W, 3), 255, np.uint8)
    out = crop_and_sample(rgb, depth, mask, fixtures_bop.K, DataConfig(num_points=300,
                          crop_size=22, crop_scale=1.0, crop_margin=1), rng)
    x0, y0, x1, y1 = out["box"]
    assert x1 - x0 == y1 - y0 == 22 and x0 < 0
    assert out["n_valid"] == 200 and len(np.unique(out["points"], axis=0)) == 200
    top = out["rgb"].reshape(3, -1).max(1)[:, None, None]   # white, normalised per channel
    white = np.isclose(out["rgb"], top).all(0).reshape(-1)
    assert white[out["choose"]].all()          # every point's pixel is image, not padding
    assert not white.all()                     # and the padding is there


def test_same_seed_same_samples_epochs_differ(root):
    cfg = DataConfig(num_points=64, crop_size=32, mask_source="noisy")
    a = BOPPoseDataset(root, "test", cfg, train=True, seed=5)
    b = BOPPoseDataset(root, "test", cfg, train=True, seed=5)
    for i in (0, 3, len(a) - 1):
        x, y = a[i], b[i]
        for k in x:
            torch.testing.assert_close(x[k], y[k], rtol=0, atol=0)
        torch.testing.assert_close(a[i]["rgb"], x["rgb"], rtol=0, atol=0)   # repeatable
    a.set_epoch(1)
    assert not torch.equal(a[0]["points"], b[0]["points"])
    c = BOPPoseDataset(root, "test", cfg, train=True, seed=6)
    assert not torch.equal(c[0]["points"], b[0]["points"])
    # evaluation items: no augmentation, GT masks -> the crop does not depend on the seed
    e1 = BOPPoseDataset(root, "test", CFG, train=False, seed=1)[0]
    e2 = BOPPoseDataset(root, "test", CFG, train=False, seed=2)[0]
    torch.testing.assert_close(e1["rgb"], e2["rgb"], rtol=0, atol=0)
    torch.testing.assert_close(e1["box"], e2["box"], rtol=0, atol=0)


def test_noisy_masks_change_the_points_but_stay_on_the_object(root, dense_models):
    gt = BOPPoseDataset(root, "test", CFG)
    noisy = BOPPoseDataset(root, "test", DataConfig(**{**CFG.__dict__, "mask_source": "noisy"}))
    far = []
    n_changed = 0
    for i in range(len(gt)):
        a, b = gt[i], noisy[i]
        n_changed += int(a["n_valid"] != b["n_valid"])
        R, t = b["R"].double(), b["t"].double()
        d, _ = dense_models[int(b["obj_id"])].query(((b["points"].double() - t) @ R).numpy())
        far.append(np.mean(d > 5e-3))
    assert n_changed >= len(gt) // 2
    assert np.median(far) < 0.5      # most points are still on the object


def test_training_augmentation_changes_crops(root):
    plain = BOPPoseDataset(root, "test", CFG, train=False)
    aug = BOPPoseDataset(root, "test", DataConfig(**{**CFG.__dict__, "augment": True}), train=True)
    assert not torch.equal(plain[0]["rgb"], aug[0]["rgb"])
    off = BOPPoseDataset(root, "test", DataConfig(**{**CFG.__dict__, "augment": False}), train=True)
    torch.testing.assert_close(plain[0]["rgb"], off[0]["rgb"], rtol=0, atol=0)


def test_depth_noise_moves_points_along_their_rays():
    rng = np.random.default_rng(0)
    H, W = 60, 80
    rgb = rng.integers(0, 255, (H, W, 3), dtype=np.uint8)
    depth = np.full((H, W), 0.5, np.float32)
    mask = np.zeros((H, W), bool)
    mask[10:50, 10:70] = True
    cfg = DataConfig(num_points=400, crop_size=32)
    only_depth = AugmentConfig(brightness=0, contrast=0, saturation=0, hue=0, rgb_noise_std=0,
                               occluder_prob=0, depth_noise_std=0.002)
    clean = crop_and_sample(rgb, depth, mask, fixtures_bop.K, cfg, np.random.default_rng(1))
    noisy = crop_and_sample(rgb, depth, mask, fixtures_bop.K, cfg, np.random.default_rng(1), only_depth)
    np.testing.assert_array_equal(clean["choose"], noisy["choose"])
    np.testing.assert_array_equal(clean["rgb"], noisy["rgb"])
    dz = noisy["points"][:, 2] - clean["points"][:, 2]
    assert dz.std() == pytest.approx(0.002, rel=0.15)
    ray = lambda p: p[:, :2] / p[:, 2:]      # noqa: E731  (x/z, y/z): the pixel's ray
    np.testing.assert_allclose(ray(noisy["points"]), ray(clean["points"]), atol=1e-6)


def test_dataloader_with_two_workers(root):
    ds = BOPPoseDataset(root, "test", CFG, train=True, seed=3)
    loader = DataLoader(ds, batch_size=4, shuffle=False, num_workers=2,
                        worker_init_fn=worker_init_fn)
    batches = list(loader)
    assert sum(len(b["obj_id"]) for b in batches) == len(ds)
    b0 = batches[0]
    assert b0["points"].shape == (4, CFG.num_points, 3) and b0["rgb"].shape == (4, 3, 32, 32)
    torch.testing.assert_close(b0["points"][1], ds[1]["points"], rtol=0, atol=0)


def test_bad_data_config_is_a_config_error():
    with pytest.raises(ConfigError, match="mask_source"):
        DataConfig(mask_source="sam")
    with pytest.raises(ConfigError, match="num_points"):
        DataConfig(num_points=0)


def test_verify_points_carry_full_resolution_colours_of_mask_pixels():
    rng = np.random.default_rng(0)
    K = fixtures_bop.K
    rgb, depth, mask = _flat_frame(rng)
    depth[:, 40:] = 0.6
    plain = crop_and_sample(rgb, depth, mask, K, DataConfig(num_points=50, crop_size=16), rng)
    assert "verify_points" not in plain
    out = crop_and_sample(rgb, depth, mask, K, DataConfig(num_points=50, crop_size=16,
                                                          verify_points=300),
                          np.random.default_rng(1))
    P, C = out["verify_points"], out["verify_colours"]
    assert P.shape == (300, 3) and C.shape == (300, 3) and C.dtype == np.uint8
    uvw = P @ np.asarray(K, float).T                    # project back to the pixels
    u = np.rint(uvw[:, 0] / uvw[:, 2]).astype(int)
    v = np.rint(uvw[:, 1] / uvw[:, 2]).astype(int)
    assert mask[v, u].all()
    np.testing.assert_allclose(P[:, 2], depth[v, u], atol=1e-6)
    np.testing.assert_array_equal(C, rgb[v, u])
    assert len(np.unique(P, axis=0)) == 300             # distinct pixels: 400 are there
    with pytest.raises(ConfigError, match="verify_points"):
        DataConfig(verify_points=-1)


def test_normalize_rgb_is_the_imagenet_normalisation_channels_first():
    rng = np.random.default_rng(0)
    for shape in [(96, 96, 3), (5, 7, 3), (1, 1, 3)]:
        img = rng.integers(0, 256, shape, dtype=np.uint8)
        out = normalize_rgb(img)
        ref = ((img.astype(np.float64) / 255 - IMAGENET_MEAN) / IMAGENET_STD).transpose(2, 0, 1)
        assert out.shape == (3, *shape[:2]) and out.dtype == np.float32
        assert out.flags["C_CONTIGUOUS"]
        np.testing.assert_allclose(out, ref, atol=1e-6)
