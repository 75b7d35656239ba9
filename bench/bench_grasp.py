"""Picks per minute in rede/PickClutter-v0 with oracle poses: the floating effectors (hand,
suction cup, auto: both) and the full arm.

    python bench/bench_grasp.py --objects ../shared/ycb --episodes 5

Per robot: clutter-removal episodes (VGN protocol; piles drawn from the whole object set,
objects the robot cannot pick stay as clutter) with the oracle pose source, and the wall
clock per pick split into planning, execution (physics) and rendering, plus simulated seconds
per pick.  Grasp sets come from the cache (``rede assets grasps`` builds them); the first
environment's start-up (object loading, grasp-set preparation) is timed separately.

Targets (one core): the floating effectors (hand, suction, auto) >= 50 picks/min, the arm
>= 15 picks/min.
"""
from __future__ import annotations

import argparse
import os
import time

import numpy as np


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--objects", default=os.environ.get("REDE_YCB_DIR", "../shared/ycb"))
    p.add_argument("--episodes", type=int, default=3)
    p.add_argument("--objects-per-episode", type=int, default=6)
    p.add_argument("--robots", nargs="+", default=["auto", "hand", "suction", "arm"])
    a = p.parse_args(argv)

    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    from sim.grasp.env import PickClutterEnv
    from sim.grasp.pose_sources import OraclePoseSource
    from sim.grasp.runner import run_episode

    print(f"{'robot':7s} {'picks':>5s} {'success':>7s} {'picks/min':>9s} {'plan s':>7s} "
          f"{'exec s':>7s} {'render s':>8s} {'sim s':>6s} {'start s':>8s}")
    for robot in a.robots:
        t0 = time.perf_counter()
        env = PickClutterEnv(objects=a.objects, robot=robot, wall_clock_info=True,
                             objects_per_episode=(a.objects_per_episode, a.objects_per_episode))
        start = time.perf_counter() - t0
        timings, picks = [], []
        orig_step = env.step

        def timed_step(action):
            out = orig_step(action)
            timings.append(out[4]["timing"])
            return out
        env.step = timed_step
        for seed in range(a.episodes):
            picks += run_episode(env, OraclePoseSource(), seed)[1]
        env.close()
        wall = sum(p["wall_seconds"] for p in picks)

        def mean(key):
            return float(np.mean([t.get(key, 0.0) for t in timings]))
        print(f"{robot:7s} {len(picks):5d} {np.mean([p['success'] for p in picks]):7.2f} "
              f"{60 * len(picks) / wall:9.1f} {mean('plan_wall'):7.2f} {mean('pick_wall'):7.2f} "
              f"{mean('render_wall'):8.2f} {mean('sim_seconds'):6.2f} {start:8.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
