"""The configuration of ``rede/PickClutter-v0`` (:class:`PickClutterConfig`, loadable from YAML
like every stage's), its robot settings and the malformed-action error."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from rede.core.config import ConfigError, from_dict
from rede.core.errors import UserError
from sim.grasp.grasps import GraspConfig
from sim.grasp.task import PickConfig
from sim.scene.builder import SceneConfig

ENV_ID = "rede/PickClutter-v0"
ROBOTS = ("hand", "arm", "suction", "auto")
#: the end effectors each robot setting brings, in the order they are tried
ROBOT_EFFECTORS = {"hand": ("jaw",), "arm": ("jaw",), "suction": ("suction",),
                   "auto": ("jaw", "suction")}
ZFAR = 20.0
PARK = np.array([[1.0, 0, 0, 0], [0, -1.0, 0, 0], [0, 0, -1.0, 1.5], [0, 0, 0, 1.0]])
PARK_SUCTION = PARK.copy()
PARK_SUCTION[0, 3] = 0.6


class InvalidActionError(UserError):
    """An action does not have the structure of the action space; the message says how."""


@dataclass
class PickClutterConfig:
    """Everything an episode of ``rede/PickClutter-v0`` depends on."""
    objects: str | None = field(default=None, metadata={
        "help": "object source: a folder, 'ycb' or 'procedural' (default: $REDE_YCB_DIR, "
                "else procedural)"})
    object_names: tuple[str, ...] | None = field(default=None, metadata={
        "help": "only these objects of the source (ids or names)"})
    objects_per_episode: tuple[int, int] = field(default=(5, 5), metadata={
        "help": "inclusive range of objects dropped into the tray"})
    robot: str = field(default="auto", metadata={
        "help": "hand: floating Panda hand; arm: the full Panda arm; suction: a floating "
                "suction cup; auto: the floating hand and cup, per pick the one whose grasp "
                "set fits the target as it lies", "choices": ROBOTS})
    width: int = field(default=320, metadata={"help": "image width, px"})
    height: int = field(default=240, metadata={"help": "image height, px"})
    camera_distance: tuple[float, float] = field(default=(0.85, 1.0), metadata={
        "help": "camera distance range from the tray centre, m"})
    camera_elevation: tuple[float, float] = field(default=(65.0, 89.0), metadata={
        "help": "camera elevation range above the tray plane, degrees"})
    camera_jitter: float = field(default=0.02, metadata={
        "help": "std of the camera look-at point about the tray centre, m"})
    min_visible_pixels: int = field(default=40, metadata={
        "help": "an object with fewer visible pixels is not reported as visible"})
    depth_noise: bool = field(default=False, metadata={
        "help": "apply the depth-sensor noise model (sim.scene.noise) to the observed depth"})
    shading: str = field(default="fast", metadata={
        "help": "renderer shading: fast or pbr", "choices": ("fast", "pbr")})
    max_steps: int | None = field(default=None, metadata={
        "help": "step limit per episode (default: twice the most objects)"})
    max_consecutive_failures: int = field(default=2, metadata={
        "help": "failed picks in a row that end (truncate) the episode"})
    view_distance: float = field(default=1.3, metadata={"help": "viewing camera distance, m"})
    view_elevation: float = field(default=40.0, metadata={
        "help": "viewing camera elevation, degrees"})
    view_azimuth: float = field(default=-130.0, metadata={
        "help": "viewing camera azimuth about world z, degrees"})
    wall_clock_info: bool = field(default=False, metadata={
        "help": "add wall-clock seconds to info['timing'] (then info is not deterministic)"})
    object_filter: str = field(default="pickable", metadata={
        "help": "which objects of the source are targets: all; graspable (a non-empty grasp "
                "set of one of the robot's effectors); pickable (graspable from above by one "
                "of them in at least min_pickable of their resting poses, weighted by "
                "probability)", "choices": ("all", "graspable", "pickable")})
    min_pickable: float = field(default=0.5, metadata={
        "help": "the pickable filter's threshold, a fraction of resting-pose probability "
                "(0.9 with robot=hand and clutter=false: the benchmark before suction)"})
    clutter: bool = field(default=True, metadata={
        "help": "objects that are not targets still go into the piles, as clutter (false: "
                "piles hold targets only)"})
    surface_points: int = field(default=3000, metadata={
        "help": "model surface points for the ADD-S in info"})
    scene: SceneConfig = field(default_factory=lambda: SceneConfig(drop_extent=(0.16, 0.16)))
    grasp: GraspConfig = field(default_factory=GraspConfig)
    pick: PickConfig = field(default_factory=PickConfig)

    def __post_init__(self):
        for name, cls in (("scene", SceneConfig), ("grasp", GraspConfig), ("pick", PickConfig)):
            if isinstance(getattr(self, name), dict):
                setattr(self, name, from_dict(cls, getattr(self, name), name))
        if self.robot not in ROBOTS:
            raise ConfigError(f"robot must be one of {ROBOTS}, got {self.robot!r}")
        lo, hi = self.objects_per_episode
        if not 1 <= int(lo) <= int(hi):
            raise ConfigError(f"objects_per_episode must be (min, max) with 1 <= min <= max, "
                              f"got {self.objects_per_episode!r}")
        self.objects_per_episode = (int(lo), int(hi))
        if self.width < 16 or self.height < 16:
            raise ConfigError(f"image size must be at least 16 x 16, got {self.width} x {self.height}")
        if self.max_steps is not None and self.max_steps < 1:
            raise ConfigError(f"max_steps must be >= 1, got {self.max_steps!r}")
        if self.object_filter not in ("all", "graspable", "pickable"):
            raise ConfigError(f"object_filter must be all, graspable or pickable, got "
                              f"{self.object_filter!r}")
        if self.max_consecutive_failures < 1:
            raise ConfigError(f"max_consecutive_failures must be >= 1, got "
                              f"{self.max_consecutive_failures!r}")
        if self.object_names is not None:
            self.object_names = tuple(str(n) for n in self.object_names)
        self.scene.objects_per_scene = self.objects_per_episode
        self.scene.support = "tray"
