"""What a settled scene is, shared by the physics (``sim.scene.builder``), the renderer
(``sim.scene.render``), the data writer (``datagen``) and the grasp environment.

A scene is a flat list of :class:`SceneItem`: every rigid thing that is simulated and/or drawn,
each with its visual mesh, its scale and its world pose. World frame: metres, z up, the
support (tray or table top) centred on the origin.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from sim.scene.objects import ObjectSpec

KINDS = ("object", "distractor", "support")


@dataclass
class SceneItem:
    kind: str                          # one of KINDS; only "object" items are annotated
    mesh_path: Path                    # visual mesh file (textured OBJ/PLY, or untextured)
    pose: np.ndarray                   # (4, 4) T_world_mesh: mesh frame (after scaling) -> world
    scale: tuple[float, float, float] = (1.0, 1.0, 1.0)  # mesh units -> metres, per axis
    spec: ObjectSpec | None = None     # set for kind == "object"
    body_id: int = -1                  # PyBullet body id in the client that built the scene
    rgba: tuple[float, float, float, float] | None = None  # colour when the mesh has none

    def __post_init__(self):
        if self.kind not in KINDS:
            raise ValueError(f"SceneItem.kind must be one of {KINDS}, got {self.kind!r}")
        self.pose = np.asarray(self.pose, dtype=np.float64).reshape(4, 4)


@dataclass
class SceneState:
    items: list[SceneItem] = field(default_factory=list)
    attempts: int = 1                  # how many drops it took to get a stable scene

    @property
    def objects(self) -> list[SceneItem]:
        """The annotated objects, in a fixed order (the order of annotation / instance ids)."""
        return [it for it in self.items if it.kind == "object"]

    def object_poses(self) -> np.ndarray:
        """(n, 4, 4) T_world_model of the annotated objects, model frame in metres."""
        objs = self.objects
        return np.stack([it.pose for it in objs]) if objs else np.zeros((0, 4, 4))

    def center(self) -> np.ndarray:
        """(3,) mean position of the annotated objects (the clutter's centre), or the origin."""
        poses = self.object_poses()
        return poses[:, :3, 3].mean(0) if len(poses) else np.zeros(3)
