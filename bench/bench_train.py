"""Training throughput: samples per second of ``rede train``'s loop, with and without the
crop cache.

    python bench/bench_train.py --data data/ycb_sim [--steps 60] [--workers 2] [--threads 1] [--amp]

Runs the library's training loop (:func:`rede.train.train`, the shipped recipe
``configs/ycb_sim/train.yaml``, no validation) for ``--steps`` steps twice: decoding every
sample's frame (``crop_cache: false``, how the first models were trained) and from the crop
cache (:mod:`rede.crop_cache`, built before the timing starts, once per data set and crop
setting).  The offset loss alone is timed (``--pose-loss`` adds the DOE pose loss from the
first step).  ``--amp`` adds a third arm: the crop cache with the network under bf16
autocast (``amp: true``; on the CPU, bf16).  Prints samples/s of each and their ratio to
decoding frames (target: at least 3x).
"""
from __future__ import annotations

import argparse
import dataclasses
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main(argv=None) -> int:
    from rede.core.logs import configure_logging
    configure_logging()
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", type=Path, required=True, help="BOP data set (rede datagen)")
    p.add_argument("--split", default="train")
    p.add_argument("--steps", type=int, default=60)
    p.add_argument("--workers", type=int, default=2, help="data-loader workers")
    p.add_argument("--threads", type=int, default=1, help="torch threads")
    p.add_argument("--pose-loss", action="store_true", help="time the pose loss too")
    p.add_argument("--config", type=Path, help="TrainConfig YAML (default: the recipe)")
    p.add_argument("--amp", action="store_true",
                   help="also time the crop cache with bf16 autocast (amp: true)")
    a = p.parse_args(argv)

    import torch

    from rede.core.config import build_config
    from rede.crop_cache import build_crop_cache, default_cache_root
    from rede.train import TrainConfig, build_datasets, train

    torch.set_num_threads(a.threads)
    recipe = a.config or Path(__file__).resolve().parents[1] / "configs/ycb_sim/train.yaml"
    base = build_config(TrainConfig, None, recipe)
    base = dataclasses.replace(base, epochs=1, max_steps_per_epoch=a.steps, val_fraction=0.0,
                               num_workers=a.workers, log_every=10 ** 6,
                               pose_loss_start_epoch=0 if a.pose_loss else 10 ** 6)
    _, train_ds, _, _ = build_datasets(base, a.data, a.split)
    t = time.perf_counter()
    build_crop_cache(train_ds.source, default_cache_root(), base.data.crop_size,
                     base.data.crop_scale, base.data.crop_margin, workers=a.workers,
                     progress=True)
    print(f"crop cache of {len(train_ds)} samples ready in {time.perf_counter() - t:.1f} s "
          f"(once per data set)")
    arms = [("decoding frames", False, False), ("crop cache", True, False)]
    if a.amp:
        arms.append(("crop cache + bf16", True, True))
    rates = {}
    for name, cached, amp in arms:
        cfg = dataclasses.replace(base, crop_cache=cached, amp=amp, amp_dtype="bf16")
        with tempfile.TemporaryDirectory() as tmp:
            t = time.perf_counter()
            res = train(cfg, a.data, a.split, Path(tmp) / "run", progress=False)
            dt = time.perf_counter() - t
        rates[name] = res["step"] * cfg.batch_size / dt
        print(f"{name:18s}: {res['step']} steps of {cfg.batch_size} in {dt:6.1f} s = "
              f"{rates[name]:6.1f} samples/s ({a.workers} workers, {a.threads} torch thread(s))")
    for name, _, _ in arms[1:]:
        print(f"ratio {name} / decoding frames: {rates[name] / rates['decoding frames']:.2f}x")
    return 0


if __name__ == "__main__":
    sys.exit(main())
