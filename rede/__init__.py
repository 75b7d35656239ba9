"""REDE: RGB-D 6D pose estimation with differentiable outlier elimination.

The names here are the estimator's public surface; the modules behind them may move. Each
loads on first use (``import rede`` loads no torch), and none needs PyBullet, pyrender or
Gymnasium. The core layer every package builds on is :mod:`rede.core`.
"""
from __future__ import annotations

import importlib

__version__ = "0.1.0"

_WHERE = {
    "PoseEstimator": "api", "EstimatorSettings": "api", "InputError": "api",
    "DataConfig": "data", "NetworkConfig": "network", "REDENet": "network",
    "LossConfig": "loss", "TrainConfig": "train", "load_checkpoint": "checkpoint",
    "save_checkpoint": "checkpoint", "MultiStartConfig": "multistart",
}
# rede.train.train, rede.evaluate.evaluate and rede.icp.icp keep their module paths: a
# package attribute of the same name as a submodule would be shadowed once it is imported.
__all__ = sorted(_WHERE) + ["__version__"]


def __getattr__(name: str):
    """Import the module behind a public name on first use."""
    if name not in _WHERE:
        raise AttributeError(f"module 'rede' has no attribute {name!r}")
    return getattr(importlib.import_module(f"rede.{_WHERE[name]}"), name)
