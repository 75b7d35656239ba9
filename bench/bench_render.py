"""Rendering cost per frame: 640x480, 8 textured YCB objects standing in the pybullet_data tray.

    python bench/bench_render.py --objects ../shared/ycb --frames 10 [--shading fast|pbr]

Times (wall clock and process CPU, which includes llvmpipe's threads) per stage: the colour
pass (with its depth), the per-object passes (amodal masks and the instance map), and the
depth noise;
plus the renderer's creation and set_scene (first: loads the meshes; later: cached).
The set-up is the data generator's: random lights and textures, floor, background.
Target (issue 2): the whole frame (render + noise) within ~0.35 s on one core, so that two
workers make 5 frames/s on a 2-core CPU.  Set LP_NUM_THREADS=1 to mimic one core per worker.
"""
from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import numpy as np

NAMES = ["003_cracker_box", "004_sugar_box", "005_tomato_soup_can", "006_mustard_bottle",
         "025_mug", "035_power_drill", "021_bleach_cleanser", "010_potted_meat_can"]


def build_state(ycb: Path):
    import pybullet_data

    from sim.scene.render import load_trimesh
    from sim.scene.scene_state import SceneItem, SceneState
    tray = Path(pybullet_data.getDataPath()) / "tray" / "tray_textured.obj"
    items = [SceneItem("support", tray, np.eye(4), scale=(0.5, 0.5, 0.5))]
    grid = [(x, y) for x in (-0.11, 0.0, 0.11) for y in (-0.11, 0.0, 0.11) if (x, y) != (0, 0)]
    for k, (name, (x, y)) in enumerate(zip(NAMES, grid)):
        path = ycb / name / "google_16k" / "textured.obj"
        m = load_trimesh(str(path))[0]
        a = 0.7 * k
        T = np.eye(4)
        T[:2, :2] = [[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]
        c = T[:3, :3] @ m.bounds.mean(0)
        T[:3, 3] = [x - c[0], y - c[1], 0.005 - m.bounds[0, 2]]
        items.append(SceneItem("object", path, T))
    return SceneState(items)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--objects", type=Path,
                   default=Path(os.environ.get("REDE_YCB_DIR", "../shared/ycb")))
    p.add_argument("--frames", type=int, default=10)
    p.add_argument("--shading", default="fast", choices=["fast", "pbr"])
    a = p.parse_args(argv)
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    from sim.scene.camera import CameraConfig, CameraIntrinsics, sample_camera_poses
    from sim.scene.noise import apply_depth_noise
    from sim.scene.render import RenderConfig, Renderer

    state = build_state(a.objects)
    rng = np.random.default_rng(0)
    t = time.perf_counter()
    renderer = Renderer(CameraIntrinsics(), RenderConfig(shading=a.shading))
    t_init = time.perf_counter() - t
    t = time.perf_counter()
    renderer.set_scene(state, rng)
    t_first = time.perf_counter() - t
    t = time.perf_counter()
    renderer.set_scene(state, rng)
    t_again = time.perf_counter() - t
    poses = sample_camera_poses(rng, a.frames + 1, state.center(), CameraConfig())
    renderer.render(poses[0])                      # warm-up: uploads, shader compilation
    rows = []
    for T in poses[1:]:
        c0, w0 = time.process_time(), time.perf_counter()
        out = renderer.render(T)
        c1, w1 = time.process_time(), time.perf_counter()
        apply_depth_noise(out.depth, rng, rgb=out.rgb)
        c2, w2 = time.process_time(), time.perf_counter()
        rows.append([out.timings["rgb"], out.timings["objects"],
                     w2 - w1, w2 - w0, c1 - c0, c2 - c1, c2 - c0])
    renderer.close()
    med = np.median(np.array(rows), axis=0) * 1000
    print(f"renderer creation {t_init:.2f} s; set_scene first {t_first:.2f} s, cached "
          f"{t_again * 1000:.0f} ms; shading={a.shading}, "
          f"LP_NUM_THREADS={os.environ.get('LP_NUM_THREADS', 'default')}")
    print(f"median over {a.frames} frames, 640x480, {len(state.objects)} objects + tray:")
    print(f"  wall: rgb + depth {med[0]:.0f} ms, object passes ({len(state.objects)}: amodal "
          f"masks + instance map) {med[1]:.0f} ms, noise {med[2]:.0f} ms, frame {med[3]:.0f} ms")
    print(f"  cpu:  render {med[4]:.0f} ms, noise {med[5]:.0f} ms, frame {med[6]:.0f} ms")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
