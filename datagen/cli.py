"""``rede datagen``: generate a synthetic BOP data set of cluttered RGB-D scenes."""
from __future__ import annotations

import argparse
from typing import TYPE_CHECKING

from rede.core.config import add_config_arguments, build_config

if TYPE_CHECKING:
    from datagen.generate import DatagenConfig


def add_arguments(p: argparse.ArgumentParser) -> None:
    from datagen.generate import DatagenConfig  # dataclasses only: cheap

    p.add_argument("--config", help="YAML file: top-level keys of DatagenConfig, with nested "
                                    "sections scene/camera/render/depth_noise")
    p.add_argument("--section", help="read this top-level section of the YAML file")
    add_config_arguments(p, DatagenConfig)
    p.add_argument("--objects-per-scene", type=int, nargs=2, metavar=("MIN", "MAX"),
                   help="objects per scene, inclusive range (scene.objects_per_scene)")
    p.add_argument("--distractors", type=int, nargs=2, metavar=("MIN", "MAX"),
                   help="random distractor objects per scene (scene.distractors)")
    p.add_argument("--noise", action=argparse.BooleanOptionalAction, default=None,
                   help="apply the depth-sensor noise model (depth_noise.enabled)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def config_from_args(args) -> "DatagenConfig":
    import dataclasses

    from datagen.generate import DatagenConfig

    cfg = build_config(DatagenConfig, args, args.config, args.section)
    scene_over = {k: tuple(v) for k, v in (("objects_per_scene", args.objects_per_scene),
                                          ("distractors", args.distractors)) if v is not None}
    if scene_over:
        cfg = dataclasses.replace(cfg, scene=dataclasses.replace(cfg.scene, **scene_over))
    if args.noise is not None:
        cfg = dataclasses.replace(cfg, depth_noise=dataclasses.replace(cfg.depth_noise,
                                                                       enabled=args.noise))
    return cfg


def run(args) -> int:
    from datagen.runner import format_summary, run_datagen

    cfg = config_from_args(args)
    summary = run_datagen(cfg, progress=not args.quiet)
    print(format_summary(summary))
    return 0
