"""The training crop cache: each frame decoded once, samples drawn from the cached crops."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from rede.crop_cache import build_crop_cache, source_pixels
from rede.data import (
    BOPFrameSource,
    BOPPoseDataset,
    DataConfig,
    crop_and_sample,
    sample_cached_crop,
)
from rede.loss import keypoint_offsets
from tests.fixtures import bop as fixtures_bop

CFG = DataConfig(num_points=128, crop_size=32, min_valid_points=20, n_model_points=200,
                 augment=False)


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    return fixtures_bop.build_dataset(tmp_path_factory.mktemp("bop"), n_scenes=2)


@pytest.fixture(scope="module")
def cached(root, tmp_path_factory):
    source = BOPFrameSource(root, "test", CFG.min_visib_fract, CFG.min_valid_points)
    cache = build_crop_cache(source, tmp_path_factory.mktemp("cache"), CFG.crop_size,
                             CFG.crop_scale, CFG.crop_margin)
    return source, cache


def test_cached_crop_matches_the_frame(cached):
    source, cache = cached
    assert len(cache) == len(source)
    for i in range(len(source)):
        f, c = source.load(i), cache[i]
        assert c.obj_id == f.obj_id and c.frame == f.frame
        np.testing.assert_array_equal(c.T_cam_model, f.T_cam_model)
        live = crop_and_sample(f.rgb, f.depth, f.mask, f.K, CFG, np.random.default_rng(0))
        np.testing.assert_array_equal(c.box, live["box"])
        # the colour crop is the one the inference preprocessing makes
        np.testing.assert_allclose(sample_cached_crop(c, CFG, np.random.default_rng(0))["rgb"],
                                   live["rgb"], atol=1e-6)
        # depth and mask are the frame's own pixels under each cache pixel
        u, v = source_pixels(c.box, cache.side)
        H, W = f.depth.shape
        inside = (v[:, None] >= 0) & (v[:, None] < H) & (u[None] >= 0) & (u[None] < W)
        frame_d = f.depth[np.clip(v, 0, H - 1)][:, np.clip(u, 0, W - 1)]
        np.testing.assert_allclose(c.depth[inside], frame_d[inside], atol=1e-4)
        assert (c.mask == (f.mask[np.clip(v, 0, H - 1)][:, np.clip(u, 0, W - 1)] & inside)).all()


def test_cached_points_are_back_projected_frame_pixels(cached):
    source, cache = cached
    f, c = source.load(0), cache[0]
    s = sample_cached_crop(c, CFG, np.random.default_rng(1))
    uv = s["points"] @ f.K.T
    u, v = uv[:, 0] / uv[:, 2], uv[:, 1] / uv[:, 2]
    ui, vi = np.round(u).astype(int), np.round(v).astype(int)
    np.testing.assert_allclose(u, ui, atol=1e-3)            # whole pixels of the frame
    np.testing.assert_allclose(v, vi, atol=1e-3)
    assert f.mask[vi, ui].all()
    np.testing.assert_allclose(s["points"][:, 2], f.depth[vi, ui], atol=2e-4)


def test_cache_is_reused_and_keyed_by_its_settings(cached, root):
    source, cache = cached
    again = build_crop_cache(source, cache.folder.parent, CFG.crop_size, CFG.crop_scale,
                             CFG.crop_margin)
    assert again.folder == cache.folder
    other = build_crop_cache(source, cache.folder.parent, 24, CFG.crop_scale, CFG.crop_margin)
    assert other.folder != cache.folder and other.side == 24
    # a cache of another side still gives crops of the network's size
    s = sample_cached_crop(other[0], CFG, np.random.default_rng(0))
    assert s["rgb"].shape == (3, CFG.crop_size, CFG.crop_size)
    assert (s["choose"] < CFG.crop_size ** 2).all()


def test_cache_key_does_not_depend_on_how_the_folder_is_spelled(cached, root, monkeypatch):
    from rede.crop_cache import cache_key

    source, _ = cached
    monkeypatch.chdir(root.parent)
    relative = BOPFrameSource(root.relative_to(root.parent), "test", CFG.min_visib_fract,
                              CFG.min_valid_points)
    assert str(relative.root) != str(source.root)
    args = (CFG.crop_size, CFG.crop_scale, CFG.crop_margin)
    assert cache_key(relative, *args) == cache_key(source, *args)
    # another data set's folder is another cache, even with the same samples
    copy = BOPFrameSource(root, "test", CFG.min_visib_fract, CFG.min_valid_points)
    copy.root = root.parent / "elsewhere"
    assert cache_key(copy, *args) != cache_key(source, *args)


def test_dataset_items_from_the_cache(cached, root):
    source, cache = cached
    ds = BOPPoseDataset(root, "test", CFG, train=True)
    ds.use_crop_cache(cache)
    item = ds[3]
    assert item["points"].shape == (CFG.num_points, 3)
    # the targets point from each point to the posed keypoints
    targets = keypoint_offsets(item["keypoints"], item["R"], item["t"], item["points"])
    kp = item["keypoints"].double() @ item["R"].double().T + item["t"].double()
    np.testing.assert_allclose((item["points"].unsqueeze(1) + targets).double(),
                               kp.unsqueeze(0).expand_as(targets), atol=1e-5)


def test_persistent_workers_see_the_epoch(cached, root):
    source, cache = cached
    cfg = DataConfig(**{**CFG.__dict__, "augment": True})
    ds = BOPPoseDataset(root, "test", cfg, train=True)
    ds.use_crop_cache(cache)
    loader = DataLoader(ds, batch_size=4, num_workers=1, persistent_workers=True)
    seen = []
    for epoch in (0, 1):
        ds.set_epoch(epoch)
        seen.append(next(iter(loader))["points"])
    ds.set_epoch(1)
    direct = torch.stack([ds[i]["points"] for i in range(4)])
    assert not torch.equal(seen[0], seen[1])               # a new epoch draws new samples
    torch.testing.assert_close(seen[1], direct)             # the ones of epoch 1
