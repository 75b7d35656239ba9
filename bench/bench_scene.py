"""Physics speed: settled clutter scenes of YCB objects, one core, one process.

    python bench/bench_scene.py --objects ../shared/ycb --scenes 20 --per-scene 8 --support tray

Per scene: a fresh DIRECT client, the drop, settling until at rest (redrawn when unstable),
client closed: what ``datagen`` pays per scene (``sim.scene.builder.generate_scene``). Collision
hulls are computed (and cached on disk) before timing. Reports wall-clock and CPU seconds per
scene; on a shared machine the CPU time is the one to read. Target (issue 3): <= 1.5 s per
settled scene of 8 YCB objects in a tray.
"""
from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np


def ycb_specs(folder: Path):
    from sim.scene.objects import ObjectSpec
    meta = json.loads((folder / "objects.json").read_text())
    return [ObjectSpec(name=k, obj_id=v["ycbv_obj_id"], mesh_path=folder / k / "google_16k" / "textured.obj",
                       collision_path=folder / k / "google_16k" / "textured_vhacd.stl", scale=1.0,
                       mass=v["mass_kg"], symmetric=v["symmetric_for_adds"]) for k, v in sorted(meta.items())]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--objects", type=Path, default=Path(os.environ.get("REDE_YCB_DIR", "../shared/ycb")))
    p.add_argument("--scenes", type=int, default=20)
    p.add_argument("--per-scene", type=int, default=8)
    p.add_argument("--distractors", type=int, default=0)
    p.add_argument("--support", default="tray")
    p.add_argument("--time-step", type=float, default=None)
    a = p.parse_args(argv)

    from sim.scene.builder import SceneConfig, generate_scene
    from sim.scene.bullet import Bullet, PhysicsConfig

    objects = ycb_specs(a.objects)
    physics = PhysicsConfig() if a.time_step is None else PhysicsConfig(time_step=a.time_step)
    cfg = SceneConfig(objects_per_scene=(a.per_scene, a.per_scene), support=a.support,
                      distractors=(a.distractors, a.distractors), physics=physics)
    t0 = time.perf_counter()
    with Bullet(physics) as b:
        for spec in objects:
            b.hulls(spec)
    print(f"collision hulls for {len(objects)} objects: {time.perf_counter() - t0:.1f} s "
          f"(cached on disk afterwards)")
    generate_scene(objects, cfg, 10_000)          # warm-up (imports, pybullet_data URDFs)
    wall, cpu, attempts = [], [], []
    for seed in range(a.scenes):
        w, c = time.perf_counter(), time.process_time()
        state = generate_scene(objects, cfg, seed)
        wall.append(time.perf_counter() - w)
        cpu.append(time.process_time() - c)
        attempts.append(state.attempts)
    wall, cpu = np.array(wall), np.array(cpu)
    print(f"{a.scenes} scenes, {a.per_scene} objects + {a.distractors} distractors on a {a.support}, "
          f"step {physics.time_step:.5f} s, {physics.solver_iterations} solver iterations")
    print(f"CPU  s/scene: mean {cpu.mean():.2f}  median {np.median(cpu):.2f}  max {cpu.max():.2f}")
    print(f"wall s/scene: mean {wall.mean():.2f}  median {np.median(wall):.2f}  max {wall.max():.2f}")
    print(f"attempts: mean {np.mean(attempts):.2f}  max {max(attempts)}")
    ok = cpu.mean() <= 1.5
    print(f"target: <= 1.5 s per settled scene (CPU) [{'met' if ok else 'NOT met'}]")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
