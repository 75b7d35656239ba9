"""Does the REDE network learn orientation?  Train on a fixed budget, then score it.

    python bench/bench_learning.py --data data/ycb_sim --obj-ids 5 10 15 --scenes 40 \
        --steps 1500 --out runs/learn/baseline [--config FILE] [--set loss.beta=0 ...]

Trains ``rede train`` (the library's training loop, nothing re-implemented) on the first
``--scenes`` training scenes of the objects ``--obj-ids`` for ``--steps`` steps, then
evaluates the network alone (DOE, no refiner, no ICP) on the samples it trained on (without
augmentation) and on the held-out validation scenes of the same split, and prints, for each:
median and 90th percentile rotation error of the non-symmetric objects, keypoint error and
spread ratio, ADD(-S) AUC and the floor's (true centroid + random rotation).  A JSON line
with every figure is appended to ``--results`` (default ``OUT/../results.jsonl``), so a table of
arms can be made from it (docs/learning.md).

The learning sanity check (issue: the network must learn orientation) is this bench on three
asymmetric objects (mustard bottle 5, banana 10, power drill 15), a few hundred samples and
no augmentation: ``--sanity`` sets those and the budget (45 passes over the ~430 samples of
the first 40 scenes, about 1200 steps); it passes when the median rotation error on the
training samples is under 10 degrees.

Use one torch thread per run on the 2-core machine (``--threads 1``, the default).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

SANITY = dict(obj_ids=[5, 10, 15], scenes=40, steps=1200, epochs=45,
              sets=["data.augment=false", "pose_loss_start_epoch=1000", "val_max_samples=50"])


def parse_value(text: str):
    """A ``--set`` value: YAML scalars (numbers, true/false, null, lists)."""
    import yaml

    return yaml.safe_load(text)


def apply_sets(cfg, sets: list[str]):
    """``cfg`` with dotted ``key=value`` overrides (``loss.beta=0``) applied."""
    from rede.core.config import from_dict, to_dict

    d = to_dict(cfg)
    for item in sets:
        key, _, value = item.partition("=")
        if not _:
            raise SystemExit(f"--set wants key=value, got {item!r}")
        node = d
        *parents, leaf = key.split(".")
        for k in parents:
            node = node.setdefault(k, {})
        node[leaf] = parse_value(value)
    return from_dict(type(cfg), d, "--set")


def score(ckpt: Path, data: Path, split: str, source, max_samples: int, label: str) -> dict:
    """Network-alone figures of ``ckpt`` on the samples of ``source``."""
    from rede.api import PoseEstimator
    from rede.data import PoseDataset
    from rede.evaluate import evenly_spaced, run_estimator, summarize

    pe = PoseEstimator.from_checkpoint(ckpt, refine=False)
    cfg = dataclasses.replace(pe.data_cfg, augment=False)
    ds = PoseDataset(source, pe.objects, cfg, train=False, seed=0, name=label)
    samples = run_estimator(pe, ds, evenly_spaced(len(ds), max_samples), 16, 0)
    s = summarize(samples)
    rot = s["rotation"]["all"]
    return {"n": int(len(samples["obj_id"])), "rot_median_deg": rot["rot_median_deg"],
            "rot_p90_deg": rot["rot_p90_deg"], "kp_err_mm": rot["kp_err_mm"],
            "kp_spread_ratio": rot["kp_spread_ratio"], "adds_auc": s["mean"]["adds_auc"],
            "add_s_auc": s["mean"]["add_s_auc"],
            "add_s_below_01d": s["mean"]["add_s_below_01d"],
            "floor_add_s_auc": s["floor"]["mean"]["add_s_auc"],
            "per_object_rot_median": {r["obj_id"]: r["rot_median_deg"]
                                      for r in s["rotation"]["objects"]}}


def main(argv=None) -> int:
    from rede.core.logs import configure_logging
    configure_logging()
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", type=Path, required=True, help="BOP data set (rede datagen)")
    p.add_argument("--split", default="train")
    p.add_argument("--out", type=Path, required=True, help="run folder (must not exist)")
    p.add_argument("--obj-ids", type=int, nargs="+", help="objects to train on (default: all)")
    p.add_argument("--scenes", type=int, help="first N training scenes (default: all)")
    p.add_argument("--steps", type=int, default=1500, help="training steps")
    p.add_argument("--epochs", type=int, default=6,
                   help="epochs the steps are spread over (an epoch is at most one pass over "
                        "the samples: with few samples, give more epochs)")
    p.add_argument("--batch-size", type=int, default=16)
    p.add_argument("--config", type=Path, help="TrainConfig YAML (default: the shipped recipe)")
    p.add_argument("--set", dest="sets", action="append", default=[],
                   help="override, dotted: loss.beta=0, data.crop_size=128 (repeatable)")
    p.add_argument("--eval-samples", type=int, default=300, help="samples scored per side")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--workers", type=int, default=1, help="data-loader workers")
    p.add_argument("--results", type=Path, help="JSON-lines file the figures are appended to")
    p.add_argument("--sanity", action="store_true",
                   help="the learning sanity check: 3 asymmetric objects, few samples, no "
                        "augmentation; exit 1 unless the training median is under 10 deg")
    a = p.parse_args(argv)

    import torch

    from rede.core.config import build_config
    from rede.data import BOPFrameSource
    from rede.train import SceneSubset, TrainConfig, split_scenes, train

    torch.set_num_threads(a.threads)
    if a.sanity:
        a.obj_ids = a.obj_ids or SANITY["obj_ids"]
        a.scenes = a.scenes or SANITY["scenes"]
        a.sets = SANITY["sets"] + a.sets
        if "--steps" not in (argv or sys.argv):
            a.steps, a.epochs = SANITY["steps"], SANITY["epochs"]
    recipe = a.config or Path(__file__).resolve().parents[1] / "configs/ycb_sim/train.yaml"
    cfg = build_config(TrainConfig, None, recipe)
    per_epoch = max(1, a.steps // a.epochs)     # (fewer when an epoch is shorter)
    cfg = dataclasses.replace(cfg, epochs=a.epochs, max_steps_per_epoch=per_epoch,
                              batch_size=a.batch_size, num_workers=a.workers,
                              max_train_scenes=a.scenes, val_max_samples=100,
                              data=dataclasses.replace(cfg.data, obj_ids=tuple(a.obj_ids)
                                                       if a.obj_ids else None))
    cfg = apply_sets(cfg, a.sets)
    t0 = time.perf_counter()
    result = train(cfg, a.data, a.split, a.out, progress=False)
    seconds = time.perf_counter() - t0

    d = cfg.data
    source = BOPFrameSource(a.data, a.split, d.min_visib_fract, d.min_valid_points, d.obj_ids)
    scenes = sorted(set(int(s) for s in source.refs[:, 0]))
    train_ids, val_ids = split_scenes(scenes, cfg.val_fraction, cfg.seed)
    if cfg.max_train_scenes is not None:
        train_ids = train_ids[:cfg.max_train_scenes]
    ckpt = result["last"]
    fig = {"train": score(ckpt, a.data, a.split, SceneSubset(source, train_ids),
                          a.eval_samples, "train samples"),
           "held_out": score(ckpt, a.data, a.split, SceneSubset(source, val_ids),
                             a.eval_samples, "held-out scenes")}
    n_train = len(SceneSubset(source, train_ids))
    rec = {"run": str(a.out), "sets": a.sets, "config": str(recipe), "obj_ids": a.obj_ids,
           "scenes": a.scenes, "train_samples": n_train, "steps": result["step"],
           "batch_size": a.batch_size, "seconds": round(seconds, 1),
           "date": time.strftime("%Y-%m-%d %H:%M"), **fig}
    results = a.results or a.out.parent / "results.jsonl"
    results.parent.mkdir(parents=True, exist_ok=True)
    with open(results, "a") as f:
        f.write(json.dumps(rec) + "\n")
    print(f"{a.out}: {result['step']} steps in {seconds / 60:.1f} min on {n_train} samples")
    for side in ("train", "held_out"):
        r = fig[side]
        print(f"  {side:9s} n={r['n']:4d}  rotation median {r['rot_median_deg']:6.1f} deg, "
              f"p90 {r['rot_p90_deg']:6.1f}; keypoints {r['kp_err_mm']:5.1f} mm, spread "
              f"{r['kp_spread_ratio']:.2f}; ADD(-S) AUC {r['add_s_auc']:5.1f} (floor "
              f"{r['floor_add_s_auc']:5.1f}), < 0.1 d {r['add_s_below_01d']:5.1f}")
    if a.sanity:
        ok = fig["train"]["rot_median_deg"] < 10.0
        print("sanity check " + ("passed" if ok else "FAILED") + ": training median "
              f"{fig['train']['rot_median_deg']:.1f} deg (must be < 10)")
        return 0 if ok else 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
