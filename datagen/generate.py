"""One synthetic scene, end to end: settle a pile in PyBullet, sample cameras, render every view,
add sensor noise, and write the BOP scene folder atomically.

:func:`generate_scene_folder` is the unit of work that every backend (in-process, process pool,
Ray) runs; it depends only on its arguments, and every random draw comes from
``SeedSequence([seed, scene_id])``, so a scene is the same whichever worker makes it.
"""
from __future__ import annotations

import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from datagen.models import MODEL_FRAMES, model_transform
from rede.core import bop
from rede.core.config import ConfigError
from sim.scene.builder import SceneConfig, build_scene, draw_object_count
from sim.scene.bullet import Bullet, PhysicsConfig
from sim.scene.camera import CameraConfig, CameraIntrinsics, sample_camera_poses
from sim.scene.noise import DepthNoiseConfig, apply_depth_noise
from sim.scene.objects import ObjectSpec
from sim.scene.render import RenderConfig

#: Constraint-solver iterations when settling datagen scenes: 20 instead of the simulator's 50
#: settles a pile in less than half the CPU time; the poses are whatever physics produced
#: and the masks are rendered, so nothing else depends on it.  The grasp environment keeps 50.
DATAGEN_SOLVER_ITERATIONS = 20


def _datagen_scene() -> SceneConfig:
    return SceneConfig(physics=PhysicsConfig(solver_iterations=DATAGEN_SOLVER_ITERATIONS))


@dataclass
class DatagenConfig:
    """``rede datagen``: what to generate and where. Nested sections come from the YAML file."""
    objects: str | None = field(default=None, metadata={
        "help": "objects: a YCB-layout folder, a folder of OBJ/PLY meshes, or 'procedural' "
                "(default: $REDE_YCB_DIR, else procedural)"})
    units: str = field(default="m", metadata={"help": "units of a plain mesh folder: m, cm or mm"})
    select: list[str] | None = field(default=None, metadata={
        "help": "use only these objects (names or ids)"})
    out: Path | None = field(default=None, metadata={"help": "output BOP data set folder"})
    split: str = field(default="train", metadata={"help": "split name (train, test, ...)"})
    scenes: int = field(default=10, metadata={"help": "number of scenes"})
    first_scene: int = field(default=0, metadata={"help": "id of the first scene"})
    views: int = field(default=8, metadata={"help": "camera views (frames) per scene"})
    seed: int = field(default=0, metadata={"help": "base seed; scene i uses (seed, i)"})
    workers: int = field(default=2, metadata={"help": "worker processes"})
    backend: str = field(default="local", metadata={"help": "local or ray",
                                                     "choices": ["local", "ray"]})
    resume: bool = field(default=False, metadata={"help": "keep complete scenes, redo the rest"})
    overwrite: bool = field(default=False, metadata={"help": "replace an existing split"})
    width: int = field(default=640, metadata={"help": "image width (intrinsics scaled)"})
    height: int = field(default=480, metadata={"help": "image height (intrinsics scaled)"})
    rgb_format: str = field(default="jpg", metadata={"help": "jpg or png", "choices": ["jpg", "png"]})
    coco: bool = field(default=True, metadata={
        "help": "also write scene_gt_coco.json per scene (COCO instances of the visible masks, "
                "for training detectors)"})
    coco_min_visib_fract: float = field(default=0.1, metadata={
        "help": "COCO instances less visible than this are marked ignore"})
    model_frame: str = field(default="mesh", metadata={
        "help": "frame of written models and poses: mesh (google_16k) or ycbv",
        "choices": list(MODEL_FRAMES)})
    scene: SceneConfig = field(default_factory=_datagen_scene)
    camera: CameraConfig = field(default_factory=CameraConfig)
    render: RenderConfig = field(default_factory=RenderConfig)
    depth_noise: DepthNoiseConfig = field(default_factory=DepthNoiseConfig)

    def __post_init__(self):
        for name in ("scenes", "views", "workers"):
            if getattr(self, name) < 1:
                raise ConfigError(f"--{name} must be at least 1, got {getattr(self, name)}")
        if self.first_scene < 0:
            raise ConfigError(f"--first-scene must be >= 0, got {self.first_scene}")
        if self.width < 16 or self.height < 16:
            raise ConfigError(f"image size {self.width}x{self.height} is too small")
        if self.backend not in ("local", "ray"):
            raise ConfigError(f"--backend must be local or ray, got {self.backend!r}")
        if self.model_frame not in MODEL_FRAMES:
            raise ConfigError(f"--model-frame must be one of {MODEL_FRAMES}, got {self.model_frame!r}")

    def intrinsics(self) -> CameraIntrinsics:
        return CameraIntrinsics().scaled(self.width, self.height)


def scene_seeds(seed: int, scene_id: int) -> tuple[np.random.SeedSequence, ...]:
    """Independent streams for (physics, cameras, rendering, noise) of one scene."""
    return tuple(np.random.SeedSequence([seed, scene_id]).spawn(4))


def scene_size(objects: list[ObjectSpec], cfg: "DatagenConfig", scene_id: int) -> int:
    """The number of objects in the first drop of scene ``scene_id`` (the scene has it unless
    that drop is redrawn): a cheap estimate of the scene's cost, without any physics."""
    return draw_object_count(np.random.default_rng(scene_seeds(cfg.seed, scene_id)[0]), cfg.scene,
                             len(objects))


_HELD: dict = {}  # kind -> (key, object): this process's renderer and physics client


def _held(kind: str, key: str, make):
    """This process's ``kind`` object for ``key``: made by ``make()`` on first use and kept for
    the next scenes; when the key changes, the old one is closed and a new one made."""
    held = _HELD.get(kind)
    if held is None or held[0] != key:
        if held is not None:
            _HELD.pop(kind)[1].close()
        held = _HELD[kind] = (key, make())
    return held[1]


def _renderer(intr: CameraIntrinsics, cfg: RenderConfig):
    """This process's renderer: meshes are loaded once per worker."""
    def make():
        os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
        from sim.scene.render import (
            Renderer,  # imports pyrender: only inside the worker
        )
        return Renderer(intr, cfg)
    return _held("renderer", repr((intr, cfg)), make)


def _physics(cfg: PhysicsConfig) -> Bullet:
    """This process's DIRECT client for ``cfg``.  :func:`~sim.scene.builder.build_scene` resets it before
    every drop, and a reset world settles bit-identically to a fresh one (tests/sim/scene/test_scene.py), so
    reusing it only saves the connection, the support's URDF parse and the hull files (~15 % of
    a scene's physics time)."""
    return _held("physics", repr(cfg), lambda: Bullet(cfg))


def plan_scene(objects: list[ObjectSpec], cfg: DatagenConfig, scene_id: int):
    """The geometry of one scene, without rendering: (SceneState, T_world_cams (V, 4, 4))."""
    s_phys, s_cam, _, _ = scene_seeds(cfg.seed, scene_id)
    state = build_scene(_physics(cfg.scene.physics), objects, cfg.scene, np.random.default_rng(s_phys))
    T_wc = sample_camera_poses(np.random.default_rng(s_cam), cfg.views, state.center(), cfg.camera)
    return state, T_wc


def generate_scene_folder(objects: list[ObjectSpec], cfg: DatagenConfig, scene_id: int) -> dict:
    """Make and write scene ``scene_id`` of ``cfg.split`` under ``cfg.out``; returns timings."""
    t0 = time.perf_counter()
    state, T_wc = plan_scene(objects, cfg, scene_id)
    t_phys = time.perf_counter() - t0
    _, _, s_render, s_noise = scene_seeds(cfg.seed, scene_id)
    rng_render, rng_noise = np.random.default_rng(s_render), np.random.default_rng(s_noise)
    intr = cfg.intrinsics()
    renderer = _renderer(intr, cfg.render)
    renderer.set_scene(state, rng_render)
    placed = state.objects
    obj_ids = [it.spec.obj_id for it in placed]
    T_mesh_model = np.stack([np.linalg.inv(model_transform(it.spec, cfg.model_frame)) for it in placed])
    T_world_model = state.object_poses() @ T_mesh_model
    t_render = t_noise = t_write = 0.0
    with bop.SceneWriter(cfg.out, cfg.split, scene_id, rgb_format=cfg.rgb_format,
                         coco=cfg.coco, coco_min_visib_fract=cfg.coco_min_visib_fract,
                         category_ids=[s.obj_id for s in objects]) as writer:
        for im_id, T in enumerate(T_wc):
            t1 = time.perf_counter()
            out = renderer.render(T)
            t2 = time.perf_counter()
            depth = apply_depth_noise(out.depth, rng_noise, cfg.depth_noise, rgb=out.rgb)
            t3 = time.perf_counter()
            T_cw = np.linalg.inv(T)
            visib = out.inst[None] == np.arange(len(placed))[:, None, None]
            writer.add_frame(im_id, out.rgb, depth, intr.K, T_cw, obj_ids, T_cw @ T_world_model,
                             out.amodal, visib)
            t_render += t2 - t1
            t_noise += t3 - t2
            t_write += time.perf_counter() - t3
    total = time.perf_counter() - t0
    return {"scene_id": scene_id, "frames": len(T_wc), "attempts": state.attempts,
            "physics_s": t_phys, "render_s": t_render, "noise_s": t_noise, "write_s": t_write,
            "total_s": total}
