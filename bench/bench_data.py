"""Time the REDE data pipeline per sample on one core, for 640x480 frames.

    python bench/bench_data.py [--repeats 200]

Reports wall and CPU milliseconds per sample (CPU time is the fairer figure on a shared
machine) for :func:`rede.data.crop_and_sample` alone (the inference preprocessing; target
< 5 ms), with training augmentation, for a noisy mask, and for a whole
:class:`rede.data.BOPPoseDataset` item including image decoding (JPEG RGB, PNG depth/mask).
"""
from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from rede.augment import AugmentConfig  # noqa: E402
from rede.core import bop  # noqa: E402
from rede.data import BOPPoseDataset, DataConfig, crop_and_sample  # noqa: E402
from rede.masks import MaskNoiseConfig, degrade_mask  # noqa: E402

H, W = 480, 640
K = np.array([[1066.8, 0, 313.0], [0, 1067.5, 241.3], [0, 0, 1]])


def synthetic_frame(rng: np.random.Generator):
    """A 640x480 frame with one ~170x130 px object: rgb, depth (m), mask, pose."""
    v, u = np.mgrid[0:H, 0:W]
    rgb = np.stack([(u * 0.3) % 255, (v * 0.5) % 255, (u + v) % 255], -1)
    rgb = np.clip(rgb + rng.normal(0, 8, rgb.shape), 0, 255).astype(np.uint8)
    depth = (0.9 + 0.0002 * v).astype(np.float32)
    mask = np.zeros((H, W), np.uint8)
    cv2.ellipse(mask, (300, 250), (85, 65), 15, 0, 360, 1, -1)
    mask = mask.astype(bool)
    depth[mask] = 0.6 + 0.00005 * (u[mask] - 300)
    depth[rng.random((H, W)) < 0.02] = 0.0
    return rgb, depth, mask


def timeit(fn, repeats: int) -> tuple[float, float]:
    """(wall, CPU) milliseconds per call; CPU time is the fairer figure on a shared machine."""
    fn()
    t, c = time.perf_counter(), time.process_time()
    for _ in range(repeats):
        fn()
    return ((time.perf_counter() - t) / repeats * 1000.0, (time.process_time() - c) / repeats * 1000.0)


def show(S, name: str, ms: tuple[float, float], note: str = "") -> None:
    print(f"S={S:>3}  {name:36s} wall {ms[0]:6.2f} ms  cpu {ms[1]:6.2f} ms  {note}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=200)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    rng = np.random.default_rng(0)
    rgb, depth, mask = synthetic_frame(rng)
    for S in (128, 160):
        cfg = DataConfig(crop_size=S)
        aug = AugmentConfig(occluder_prob=1.0)
        r = [
            ("crop_and_sample", timeit(lambda: crop_and_sample(rgb, depth, mask, K, cfg, rng), args.repeats)),
            ("+ augmentation (occluders always)", timeit(
                lambda: crop_and_sample(rgb, depth, mask, K, cfg, rng, aug), args.repeats)),
            ("degrade_mask", timeit(lambda: degrade_mask(mask, rng, MaskNoiseConfig()), args.repeats)),
        ]
        for name, ms in r:
            show(S, name, ms)
    with tempfile.TemporaryDirectory() as d:
        root = Path(d)
        (root / "models").mkdir()
        import trimesh
        box = trimesh.creation.box(extents=(0.1, 0.08, 0.12))
        bop.save_ply(bop.model_path(root, 1), box.vertices * 1000, box.faces)
        bop.save_json(root / "models" / "models_info.json", {1: bop.model_info(box.vertices * 1000)})
        T = np.eye(4)
        T[:3, 3] = (0, 0, 0.6)
        with bop.SceneWriter(root, "test", 0, rgb_format="jpg") as w:
            for im_id in range(4):
                w.add_frame(im_id, rgb, depth, K, None, [1], T[None], mask[None], mask[None])
        for train, name in ((False, "dataset item (eval)"), (True, "dataset item (train, augmented)")):
            ds = BOPPoseDataset(root, "test", DataConfig(crop_size=128), train=train)
            i = iter(range(10**9))
            ms = timeit(lambda: ds[next(i) % len(ds)], max(20, args.repeats // 4))
            show(128, name, ms, "(includes JPEG/PNG decoding)")
        ms = timeit(lambda: ds.source.load(0), max(20, args.repeats // 4))
        show("", "image decoding alone", ms)
    return 0


if __name__ == "__main__":
    sys.exit(main())
