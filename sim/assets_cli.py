"""``rede assets``: object assets. Actions: ``fetch-ycb`` (download the YCB-Video models),
``list`` (the object table of a source), ``grasps`` (build and cache the grasp sets the
pick-from-clutter environment uses).

Follows rede/cli.py's protocol: :func:`add_arguments` (argparse only) and :func:`run`.
"""
from __future__ import annotations

import argparse
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="assets_action", metavar="ACTION")
    parser.set_defaults(_assets_parser=parser)

    p = sub.add_parser("fetch-ycb", help="download the 21 YCB-Video object models",
                       description="Download the YCB-Video objects (google_16k meshes) from "
                                   "the YCB site into the official layout, with objects.json.")
    p.add_argument("--out", type=Path, default=None,
                   help="output folder (default: <cache>/ycb, cache = $REDE_CACHE_DIR or "
                        "~/.cache/rede-sim)")
    p.add_argument("--base-url", default=None,
                   help="mirror of the YCB site (default: the YCB benchmarks S3 site)")
    p.add_argument("--objects", nargs="+", default=None, metavar="ID",
                   help="only these objects: YCB ids (006_mustard_bottle), short names or "
                        "YCB-Video numbers (default: all 21)")
    p.add_argument("--force", action="store_true", help="download again even if complete")
    p.add_argument("--retries", type=int, default=4,
                   help="attempts after the first on network errors, with back-off (default: 4)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")

    p = sub.add_parser("list", help="print the object table of an object source",
                       description="Print id, name, mass, symmetry and diameter of each object.")
    p.add_argument("--objects", default=None, metavar="SRC",
                   help="'procedural', 'ycb' (the fetch-ycb folder) or a folder of meshes "
                        "(default: $REDE_YCB_DIR, else procedural)")
    p.add_argument("--units", default="m", choices=("m", "cm", "mm"),
                   help="units of a plain mesh folder (default: m)")


    p = sub.add_parser("grasps", help="build (and cache) the grasp sets of an object source",
                       description="Sample antipodal grasps (--effector suction: seal grasps "
                                   "of the suction cup), filter them for collisions and "
                                   "verify them by simulated lifts with the floating Panda hand; "
                                   "cached under <cache>/grasps (what rede grasp and the "
                                   "rede/PickClutter-v0 environment load).")
    p.add_argument("--objects", default=None, metavar="SRC",
                   help="'procedural', 'ycb' or a folder of meshes (default: $REDE_YCB_DIR, "
                        "else procedural)")
    p.add_argument("--units", default="m", choices=("m", "cm", "mm"),
                   help="units of a plain mesh folder (default: m)")
    p.add_argument("--names", nargs="+", default=None, metavar="NAME",
                   help="only these objects (ids or names)")
    p.add_argument("--config", type=Path, default=None,
                   help="YAML with GraspConfig fields (section 'grasps' if present)")
    p.add_argument("--workers", type=int, default=1, help="parallel build processes (default: 1)")
    p.add_argument("--draw", type=Path, default=None, metavar="DIR",
                   help="also draw each grasp set as DIR/<name>.png")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    from rede.core.config import add_config_arguments
    from sim.grasp.grasps import GraspConfig
    add_config_arguments(p, GraspConfig)


def run(args: argparse.Namespace) -> int:
    action = getattr(args, "assets_action", None)
    if action == "grasps":
        return _grasps(args)
    if action == "fetch-ycb":
        return _fetch(args)
    if action == "list":
        return _list(args)
    args._assets_parser.print_help()
    return 2


def _fetch(args) -> int:
    from sim.scene.ycb_fetch import (
        YCB_BASE_URL,
        fetch_ycb,
        is_complete,
        resolve_ycb_ids,
    )
    out = fetch_ycb(args.out, objects=args.objects, base_url=args.base_url or YCB_BASE_URL,
                    force=args.force, progress=not args.quiet, retries=args.retries)
    ids = resolve_ycb_ids(args.objects)
    done = sum(is_complete(out / i) for i in ids)
    print(f"{done}/{len(ids)} YCB-Video objects in {out}")
    return 0


def _list(args) -> int:
    from sim.scene.objects import load_objects, object_diameter
    specs = load_objects(args.objects, units=args.units)
    print(f"{'id':>3}  {'name':<26} {'mass_kg':>8}  {'symmetric':<9} {'diameter_mm':>11}")
    for s in specs:
        print(f"{s.obj_id:>3}  {s.name:<26} {s.mass:>8.3f}  {str(s.symmetric).lower():<9} "
              f"{object_diameter(s) * 1000:>11.1f}")
    return 0


def _grasps(args) -> int:
    from rede.core.config import build_config, load_yaml
    from sim.grasp.grasp_plots import draw_grasps
    from sim.grasp.grasps import GraspConfig, build_grasp_sets
    from sim.scene.objects import load_mesh, load_objects, select_objects
    section = None
    if args.config is not None and isinstance(load_yaml(args.config).get("grasps"), dict):
        section = "grasps"
    cfg = build_config(GraspConfig, args, args.config, section)
    specs = load_objects(args.objects, units=args.units)
    if args.names:
        specs = select_objects(specs, args.names)
    sets = build_grasp_sets(specs, cfg, progress=not args.quiet, workers=args.workers)
    print(f"{'id':>3}  {'name':<26} {'grasps':>6} {'simulated':>9} {'seconds':>8}")
    for s in specs:
        g = sets[s.obj_id]
        print(f"{s.obj_id:>3}  {s.name:<26} {len(g):>6} {g.stats.get('simulated', 0):>9} "
              f"{g.stats.get('seconds', 0.0):>8.1f}")
        if args.draw is not None:
            draw_grasps(load_mesh(s), g, args.draw / f"{s.name}.png",
                        title=f"{s.name}: {len(g)} {cfg.effector} grasps", effector=cfg.effector)
    empty = [s.name for s in specs if not len(sets[s.obj_id])]
    if empty:
        what = "the hand" if cfg.effector == "jaw" else "the suction cup"
        print(f"no grasp fits {what} for: {', '.join(empty)}")
    return 0
