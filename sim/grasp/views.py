"""What the environment's camera sees: the overhead camera pose of an episode, the robot's
visual meshes as scene items for the renderer, and a scene whose lights stay centred on the
pile."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from rede.core.transforms import invert_rigid
from sim.grasp.env_config import PickClutterConfig
from sim.scene.bullet import pose_to_matrix
from sim.scene.camera import look_at
from sim.scene.scene_state import SceneItem, SceneState


def overhead_camera(rng: np.random.Generator, cfg: PickClutterConfig,
                    target: np.ndarray) -> np.ndarray:
    """(4, 4) T_world_cam looking down at ``target`` (3,) from the configured shell."""
    dist = rng.uniform(*cfg.camera_distance)
    elev = np.radians(rng.uniform(*cfg.camera_elevation))
    azim = rng.uniform(0, 2 * np.pi)
    look = np.asarray(target, float) + rng.normal(0.0, cfg.camera_jitter, 3) * (1, 1, 0)
    eye = look + dist * np.array([np.cos(elev) * np.cos(azim), np.cos(elev) * np.sin(azim),
                                  np.sin(elev)])
    return look_at(eye, look)


def robot_items(client, body: int) -> list[SceneItem]:
    """The visual meshes of a PyBullet ``body`` (a URDF robot) at their current world poses,
    as scene items the renderer draws (kind "distractor")."""
    items = []
    for v in client.getVisualShapeData(body):
        link, scale, path = v[1], v[3], v[4].decode()
        if not path or not Path(path).is_file():
            continue
        if link < 0:
            pos, quat = client.getBasePositionAndOrientation(body)
            info = client.getDynamicsInfo(body, -1)
            T_link = pose_to_matrix(pos, quat) @ invert_rigid(pose_to_matrix(info[3], info[4]))
        else:
            s = client.getLinkState(body, link, computeForwardKinematics=1)
            T_link = pose_to_matrix(s[4], s[5])
        T = T_link @ pose_to_matrix(v[5], v[6])
        rgba = tuple(float(c) for c in v[7])
        items.append(SceneItem(kind="distractor", mesh_path=Path(path), pose=T,
                               scale=tuple(float(s) for s in scale), rgba=rgba))
    return items


class _FixedCenter(SceneState):
    """A scene whose lights and floor stay centred where the episode's pile started."""

    def __init__(self, items, center):
        super().__init__(items=items)
        self._center = np.asarray(center, float)

    def center(self) -> np.ndarray:
        return self._center.copy()
