"""Scenes: object sets, PyBullet clutter piles, cameras, rendering and sensor noise, the layer
that :mod:`datagen` and :mod:`sim.grasp` build on (it imports neither).

The names here are the public surface; the modules behind them may move. Each loads on first
use, so importing ``sim.scene`` loads neither PyBullet nor pyrender (pyrender must be imported
inside each worker process, after any fork).
"""
from __future__ import annotations

import importlib

_WHERE = {
    # object sets
    "ObjectSpec": "objects", "ObjectSetError": "objects", "load_objects": "objects",
    "select_objects": "objects", "load_mesh": "objects", "default_cache_dir": "objects",
    "build_procedural_set": "procedural", "fetch_ycb": "ycb_fetch", "bop_symmetries": "symmetry",
    # physics and piles
    "Bullet": "bullet", "PhysicsConfig": "bullet", "SceneConfig": "builder",
    "SceneError": "builder", "build_scene": "builder", "generate_scene": "builder",
    "SceneState": "scene_state", "SceneItem": "scene_state",
    # cameras, rendering, noise
    "CameraConfig": "camera", "CameraIntrinsics": "camera", "look_at": "camera",
    "sample_camera_poses": "camera", "RenderConfig": "render", "Renderer": "render",
    "RenderOutput": "render", "DepthNoiseConfig": "noise", "apply_depth_noise": "noise",
    "check_egl": "system_check",
}
__all__ = sorted(_WHERE)


def __getattr__(name: str):
    """Import the module behind a public name on first use."""
    if name not in _WHERE:
        raise AttributeError(f"module 'sim.scene' has no attribute {name!r}")
    return getattr(importlib.import_module(f"sim.scene.{_WHERE[name]}"), name)
