"""Data generation speed: ``rede datagen`` end to end against a render-only loop over the same
scenes, in one run.

    python bench/bench_datagen.py --objects ../shared/ycb --scenes 24 --views 8 --workers 2

End to end = physics settling + camera sampling + rendering (RGB-D, instance ids, amodal masks)
+ depth noise + writing PNG/JPG/JSON, measured as wall-clock frames/s of the whole command
from the moment its worker pool starts (the one-off export of the models before it is not
counted). Render-only = the renderer's work alone (set_scene + render per view) on the same
scenes with the same number of processes, measured inside the workers (so it excludes start-up
and physics).

The speed of a shared host drifts by 20-30 % within a minute, which is as long as one phase
takes, so the phases alternate: render-only, end to end, render-only, end to end, ... and each
end-to-end run is compared with the mean of the render-only runs just before and after it.
``--rounds`` end-to-end runs are made (each into a split of its own); the medians over the
rounds are the result, and every round is printed, with the share of the workers' wall time
spent in ``Renderer.render`` (a drift-free view of the same thing: it leaves out set_scene).
Targets (issue 2): >= 5 frames/s end to end with 2 workers on a 2-core CPU, and end to end
>= 60 % of render-only.
"""
from __future__ import annotations

import argparse
import os
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path

import numpy as np


def _plan(args):
    objects, cfg, scene_ids = args
    from datagen.generate import plan_scene
    return [plan_scene(objects, cfg, i) for i in scene_ids]


def _render_only(args):
    cfg, scene_ids, plans = args
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    os.environ.setdefault("LP_NUM_THREADS", "1")  # as rede datagen's parallel workers
    from datagen.generate import _renderer, scene_seeds

    renderer = _renderer(cfg.intrinsics(), cfg.render)
    renderer.set_scene(plans[0][0], np.random.default_rng(0))
    renderer.render(plans[0][1][0])  # warm-up (shader compilation, mesh upload)
    t0 = time.perf_counter()
    frames = 0
    for (state, T_wc), i in zip(plans, scene_ids):
        renderer.set_scene(state, np.random.default_rng(scene_seeds(cfg.seed, i)[2]))
        for T in T_wc:
            renderer.render(T)
            frames += 1
    return frames, time.perf_counter() - t0


def render_only_fps(cfg, chunks, plans) -> float:
    """Frames/s of the render-only loop, ``len(chunks)`` processes, each over its scenes."""
    with ProcessPoolExecutor(len(chunks), mp_context=get_context("spawn")) as pool:
        res = list(pool.map(_render_only, [(cfg, c, p) for c, p in zip(chunks, plans)]))
    return sum(r[0] for r in res) / max(r[1] for r in res)


def main(argv=None) -> int:
    from rede.core.logs import configure_logging
    configure_logging()
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--objects", default=os.environ.get("REDE_YCB_DIR", "../shared/ycb"))
    p.add_argument("--scenes", type=int, default=24)
    p.add_argument("--views", type=int, default=8)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--objects-per-scene", type=int, nargs=2, default=(6, 10))
    p.add_argument("--rounds", type=int, default=3, help="end-to-end runs, each between two "
                   "render-only runs (the medians are reported)")
    p.add_argument("--out", type=Path, help="keep the data set here (default: a temp folder)")
    a = p.parse_args(argv)

    import dataclasses

    from datagen.generate import DatagenConfig
    from datagen.runner import resolve_objects, run_datagen

    with tempfile.TemporaryDirectory() as tmp:
        out = a.out or Path(tmp) / "bench"
        cfg = DatagenConfig(objects=str(a.objects), out=out, scenes=a.scenes, views=a.views,
                            workers=a.workers, seed=123, overwrite=True,
                            scene=dataclasses.replace(DatagenConfig().scene,
                                                      objects_per_scene=tuple(a.objects_per_scene)))
        objects = resolve_objects(cfg)
        ids = list(range(a.scenes))
        chunks = [ids[w::a.workers] for w in range(a.workers) if ids[w::a.workers]]
        with ProcessPoolExecutor(len(chunks), mp_context=get_context("spawn")) as pool:
            plans = list(pool.map(_plan, [(objects, cfg, c) for c in chunks]))  # physics, untimed
        rows = []
        render_before = render_only_fps(cfg, chunks, plans)
        for k in range(a.rounds):
            run_cfg = dataclasses.replace(cfg, split=f"bench{k}", overwrite=k == 0, resume=k > 0)
            s = run_datagen(run_cfg, progress=True)   # k > 0: the models are already written
            render_after = render_only_fps(cfg, chunks, plans)
            rows.append((s, render_before, render_after))
            render_before = render_after
    print(f"scenes {a.scenes} x {a.views} views, {a.objects_per_scene[0]}-{a.objects_per_scene[1]} "
          f"objects, 640x480, {a.workers} workers, {a.rounds} rounds")
    ratios, e2es = [], []
    for k, (s, r0, r1) in enumerate(rows):
        e2e, render_fps = s["frames_per_s"], (r0 + r1) / 2
        ratios.append(e2e / render_fps)
        e2es.append(e2e)
        print(f"round {k}: end to end {e2e:5.2f} frames/s ({s['frames']} frames in {s['seconds']:.1f} s; "
              f"summed over workers: physics {s['physics_s']:.1f} s, render {s['render_s']:.1f} s, "
              f"noise {s['noise_s']:.1f} s, writing {s['write_s']:.1f} s); render only {render_fps:5.2f} "
              f"(mean of {r0:.2f} before and {r1:.2f} after); ratio {ratios[-1]:.2f}; render share of "
              f"the workers' time {s['render_s'] / (a.workers * s['seconds']):.2f}")
    e2e, ratio = float(np.median(e2es)), float(np.median(ratios))
    print(f"end to end (rede datagen), median: {e2e:6.2f} frames/s")
    print(f"ratio end-to-end / render-only, median: {ratio:.2f}")
    print(f"targets: >= 5 frames/s end to end [{'met' if e2e >= 5 else 'NOT met'}], "
          f"ratio >= 0.60 [{'met' if ratio >= 0.6 else 'NOT met'}]")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
