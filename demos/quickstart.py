"""Quick start: the whole data path on the built-in procedural objects (no download).

    python demos/quickstart.py --out out/quickstart [--objects ../shared/ycb]

1. generates a small cluttered BOP data set (PyBullet piles, pyrender RGB-D, masks, poses);
2. writes a contact sheet per scene (``OUT/data/inspect/train/*.png``);
3. when ``--train-minutes`` > 0, trains a small REDE model on it and evaluates it.
"""
from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path


def main(argv=None) -> int:
    from rede.core.logs import configure_logging
    configure_logging()
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, default=Path("out/quickstart"), help="output folder")
    p.add_argument("--objects", default=os.environ.get("REDE_YCB_DIR", "procedural"),
                   help="object source (default: $REDE_YCB_DIR, else the procedural set)")
    p.add_argument("--scenes", type=int, default=6, help="scenes to generate (default: 6)")
    p.add_argument("--views", type=int, default=4, help="views per scene (default: 4)")
    p.add_argument("--workers", type=int, default=2, help="worker processes (default: 2)")
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args(argv)
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

    from datagen.generate import DatagenConfig
    from datagen.runner import format_summary, run_datagen
    from rede.cli import main as rede_main

    data = a.out / "data"
    print(f"[1/2] generating {a.scenes} scenes x {a.views} views of {a.objects} objects -> {data}")
    cfg = DatagenConfig(objects=a.objects, out=data, split="train", scenes=a.scenes, views=a.views,
                        workers=a.workers, seed=a.seed, overwrite=True)
    print(format_summary(run_datagen(cfg)))
    print("[2/2] contact sheets")
    rc = rede_main(["inspect", str(data), "--split", "train"])
    print(f"done: data set in {data}, pictures in {data / 'inspect' / 'train'}")
    return rc


if __name__ == "__main__":
    sys.exit(main())
