"""A tiny REDE training set-up shared by test_train / test_api / test_evaluate.

The data set is :mod:`fixtures_bop` (a ray-cast box and cylinder, written with
``rede.core.bop.SceneWriter``) as split ``train``; the network is a shrunken light preset on
96-point, 32 px crops, so that an epoch over its ~22 samples takes a fraction of a second on
one CPU thread.
"""
from __future__ import annotations

import dataclasses
from pathlib import Path

import fixtures_bop
import torch

from rede.checkpoint import save_checkpoint
from rede.core.config import to_dict
from rede.data import DataConfig
from rede.keypoints import load_object_table
from rede.network import NetworkConfig, REDENet
from rede.train import TrainConfig, train

SPLIT = "train"


def build(root: Path, n_scenes: int = 3) -> Path:
    return fixtures_bop.build_dataset(root, split=SPLIT, n_scenes=n_scenes)


def tiny_config(**overrides) -> TrainConfig:
    cfg = TrainConfig(
        epochs=8, batch_size=4, lr=3e-3, num_workers=0, seed=0, val_fraction=0.0,
        pose_loss_start_epoch=4, n_residual_points=64, n_residual_model_points=128,
        device="cpu", log_every=2,
        network=NetworkConfig(cnn_widths=(8, 16, 32, 64), point_dims=(32, 64), fusion_dim=64,
                              global_dim=128, head_dims=(64, 32)),
        data=DataConfig(num_points=96, crop_size=32, min_valid_points=20, n_model_points=200))
    return dataclasses.replace(cfg, **overrides)


def train_tiny(root: Path, out: Path, **overrides) -> dict:
    return train(tiny_config(**overrides), root, SPLIT, out, progress=False)


def untrained_checkpoint(root: Path, path: Path, cfg: TrainConfig | None = None) -> Path:
    """The network as ``train`` initialises it (seeded), saved as a checkpoint."""
    cfg = cfg or tiny_config()
    d = cfg.data
    objects = load_object_table(root, d.obj_ids, d.n_model_points, d.n_fps_keypoints)
    cfg = dataclasses.replace(cfg, network=dataclasses.replace(
        cfg.network, n_objects=len(objects), num_keypoints=d.n_fps_keypoints + 1))
    torch.manual_seed(cfg.seed)
    model = REDENet(cfg.network)
    return save_checkpoint(path, model, None, 0, to_dict(cfg), objects)
