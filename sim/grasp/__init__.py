"""The grasp benchmark, the top layer of ``sim``: end effectors (the Panda hand, a suction
cup), their grasp sets, the pick task, the ``rede/PickClutter-v0`` environment, pose sources
and the ``rede grasp`` runner.

It builds its piles with :mod:`sim.scene` and may use :mod:`rede.api` through
:mod:`sim.grasp.pose_sources`; nothing below it imports it.  The names here are the public
surface; the modules behind them may move.
"""
from __future__ import annotations

import importlib

__all__ = ["PickClutterEnv", "PickClutterConfig", "PickConfig", "PickTask", "GraspConfig",
           "GraspSet", "load_or_build_grasps", "build_grasp_sets", "FloatingHand", "PandaArm",
           "GripperGeometry", "make_pose_source", "OraclePoseSource", "RedePoseSource"]

_WHERE = {"PickClutterEnv": "env", "PickClutterConfig": "env_config", "PickConfig": "task",
          "PickTask": "task", "GraspConfig": "grasps", "GraspSet": "grasps",
          "load_or_build_grasps": "grasps", "build_grasp_sets": "grasps",
          "FloatingHand": "robot", "PandaArm": "robot", "GripperGeometry": "gripper",
          "make_pose_source": "pose_sources", "OraclePoseSource": "pose_sources",
          "RedePoseSource": "pose_sources"}


def __getattr__(name: str):
    """Import the module behind a public name on first use (pybullet and gymnasium load only
    when the grasp side is used)."""
    if name not in _WHERE:
        raise AttributeError(f"module 'sim.grasp' has no attribute {name!r}")
    return getattr(importlib.import_module(f"sim.grasp.{_WHERE[name]}"), name)
