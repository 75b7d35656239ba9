"""Grasp-set building speed and yield per object, with the default :class:`GraspConfig`.

    python bench/bench_grasps.py --objects ../shared/ycb \\
        cracker_box tomato_soup_can mustard_bottle mug banana

Per object: antipodal candidates sampled, collision-free, simulated (floating-hand lift trials
with a jittered object pose), kept, the trial outcomes, and the wall-clock build time (after
the mesh and collision hulls are loaded, which is timed separately).  Also the arm's IK solve
time from the ready pose.

Target: a few seconds per object with the floating hand on one core (default config: at most
24 candidates simulated, 5 trials each).  Nothing is cached: every set is rebuilt.
"""
from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import numpy as np


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--objects", default=os.environ.get("REDE_YCB_DIR", "../shared/ycb"))
    p.add_argument("names", nargs="*", default=["cracker_box", "tomato_soup_can",
                                                 "mustard_bottle", "mug", "banana"])
    p.add_argument("--max-simulated", type=int, default=None)
    p.add_argument("--trials", type=int, default=None)
    p.add_argument("--png-dir", type=Path, help="also draw each grasp set here")
    a = p.parse_args(argv)

    from sim.grasp.grasp_plots import draw_grasps
    from sim.grasp.grasps import GraspConfig, build_grasp_set
    from sim.grasp.robot import PandaArm
    from sim.scene.bullet import Bullet
    from sim.scene.objects import load_mesh, load_objects, select_objects

    overrides = {k: v for k, v in (("max_simulated", a.max_simulated), ("trials", a.trials))
                 if v is not None}
    cfg = GraspConfig(**overrides)
    specs = select_objects(load_objects(a.objects), a.names)
    print(f"{'object':24s} {'sampled':>8s} {'free':>6s} {'sim':>4s} {'kept':>5s} "
          f"{'load s':>7s} {'build s':>8s}  trial outcomes")
    total = 0.0
    for spec in specs:
        t0 = time.perf_counter()
        load_mesh(spec)
        with Bullet() as b:                        # warm the collision-hull cache
            b.add_mesh_body(spec, np.eye(4))
        t_load = time.perf_counter() - t0
        t0 = time.perf_counter()
        gs = build_grasp_set(spec, cfg)
        t_build = time.perf_counter() - t0
        total += t_build
        s = gs.stats
        print(f"{spec.name:24s} {s['sampled']:8d} {s['collision_free']:6d} {s['simulated']:4d} "
              f"{s['kept']:5d} {t_load:7.2f} {t_build:8.2f}  {s['trials']}")
        if a.png_dir:
            draw_grasps(load_mesh(spec), gs, a.png_dir / f"{spec.name}.png", title=spec.name)
    print(f"mean build time {total / max(len(specs), 1):.2f} s per object")

    with Bullet() as b:
        arm = PandaArm(b)
        T = arm.tcp_pose()
        T[:3, 3] += (0.1, 0.1, -0.2)
        t0 = time.perf_counter()
        n = 50
        for _ in range(n):
            arm.inverse_kinematics(T, np.asarray(arm.rest_pose))
        print(f"arm IK from the ready pose: {1e3 * (time.perf_counter() - t0) / n:.2f} ms")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
