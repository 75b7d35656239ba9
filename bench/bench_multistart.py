"""Time multi-start ICP (``--multi-start``) per object against the plain pipeline.

    python bench/bench_multistart.py --ckpt checkpoints/ycb_light/model.pt --data data/ycb_sim \
        --split test --samples 64 --threads 1

On ``--samples`` evenly spread instances of a BOP split (batches of ``--batch-size``), times
:meth:`rede.api.PoseEstimator.infer` with the default stages (network + DOE + refiner), with
ICP, and with multi-start ICP, and prints milliseconds per object and the multi-start
stage's own share, and the same for the search before 2026-12-13 (no axial starts, 8 refined
hypotheses, 128 coarse points: ``EARLIER``) on the same batches.  Multi-start ICP is an optional, model-based stage: it has no latency
target (the network + DOE + refiner target of issue 4 is ``bench/bench_inference.py``'s).
"""
from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

import torch

#: The multi-start search before the 30-degree axial starts (MultiStartConfig fields).
EARLIER = {"axial_steps": 0, "top": 8, "coarse_points": 128}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--ckpt", type=Path, default=Path("checkpoints/ycb_light/model.pt"))
    p.add_argument("--data", type=Path, default=Path("data/ycb_sim"))
    p.add_argument("--split", default="test")
    p.add_argument("--samples", type=int, default=64)
    p.add_argument("--batch-size", type=int, default=16)
    p.add_argument("--threads", type=int, default=1)
    a = p.parse_args(argv)
    torch.set_num_threads(a.threads)

    from rede.api import PoseEstimator
    from rede.data import BOPFrameSource, PoseDataset
    from rede.evaluate import EvalItems, collate_eval, evenly_spaced

    pe = PoseEstimator.from_checkpoint(a.ckpt, multi_start=True)
    cfg = pe.data_cfg
    source = BOPFrameSource(a.data, a.split, cfg.min_visib_fract, cfg.min_valid_points,
                            tuple(pe.obj_ids))
    items = EvalItems(PoseDataset(source, pe.objects, cfg), evenly_spaced(len(source), a.samples))
    batches = [collate_eval([items[j] for j in range(i, min(i + a.batch_size, len(items)))])
               ["batch"] for i in range(0, len(items), a.batch_size)]
    batches = [b for b in batches if b is not None]
    n = sum(len(b["obj_id"]) for b in batches)
    pe.infer(batches[0])                                            # warm-up (surface index)

    def per_object(**stages) -> float:
        t0 = time.perf_counter()
        for b in batches:
            pe.infer(b, **stages)
        return 1000.0 * (time.perf_counter() - t0) / n

    base = per_object(icp=False)
    pe.settings.multi_start = False
    with_icp = per_object(icp=True)
    pe.settings.multi_start = True
    multi = per_object()
    default_cfg = pe.multi_start_cfg
    pe.multi_start_cfg = dataclasses.replace(default_cfg, **EARLIER)
    earlier = per_object()
    pe.multi_start_cfg = default_cfg
    print(f"{n} objects of {a.data / a.split}, batch {a.batch_size}, {a.threads} thread(s)")
    print(f"network + DOE + refiner : {base:8.1f} ms/object")
    print(f"  + ICP                 : {with_icp:8.1f} ms/object")
    print(f"  + multi-start ICP     : {multi:8.1f} ms/object "
          f"(the stage: {multi - base:.1f} ms, {100 * (multi - base) / multi:.0f} %)")
    print(f"  + earlier multi-start : {earlier:8.1f} ms/object ({EARLIER})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
