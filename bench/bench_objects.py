"""Time the object-set layer: procedural build, YCB loading, symmetry estimation.

    python bench/bench_objects.py [--ycb DIR]

Reports wall and CPU seconds (CPU time is the fairer figure on a shared machine) for
building the procedural set in a fresh cache (target < 5 s), loading the YCB folder with a
cold cache (hull soups converted to multi-part OBJ) and a warm one, loading each visual mesh
once, and :func:`sim.scene.symmetry.bop_symmetries` on each object flagged symmetric (target
< 1 s each), with what it finds.
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from sim.scene.objects import load_mesh, load_objects  # noqa: E402
from sim.scene.procedural import build_procedural_set  # noqa: E402
from sim.scene.symmetry import bop_symmetries  # noqa: E402


def timed(fn, *args, **kwargs):
    w, c = time.perf_counter(), time.process_time()
    out = fn(*args, **kwargs)
    return out, time.perf_counter() - w, time.process_time() - c


def describe(sym: dict) -> str:
    parts = []
    for e in sym.get("symmetries_continuous", []):
        parts.append(f"continuous axis {np.round(e['axis'], 3).tolist()}")
    for m in sym.get("symmetries_discrete", []):
        R = np.asarray(m).reshape(4, 4)[:3, :3]
        angle = np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1)))
        parts.append(f"{angle:.0f}deg")
    return ", ".join(parts) or "none"


def main() -> None:
    default_ycb = Path(__file__).resolve().parents[2] / "shared" / "ycb"
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ycb", type=Path, default=Path(os.environ.get("REDE_YCB_DIR", default_ycb)))
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        cache = Path(tmp)
        _, w, c = timed(build_procedural_set, cache)
        print(f"procedural build (fresh cache): {w:.2f} s wall, {c:.2f} s CPU (target < 5 s)")
        _, w, c = timed(build_procedural_set, cache)
        print(f"procedural build (built):       {w * 1000:.1f} ms wall")
        if not (args.ycb / "objects.json").is_file():
            print(f"no YCB folder at {args.ycb}; skipping the YCB timings")
            return
        specs, w, c = timed(load_objects, args.ycb, cache_dir=cache)
        print(f"YCB load, cold cache: {w:.2f} s wall, {c:.2f} s CPU ({len(specs)} objects)")
        specs, w, c = timed(load_objects, args.ycb, cache_dir=cache)
        print(f"YCB load, warm cache: {w:.2f} s wall, {c:.2f} s CPU")
        _, w, c = timed(lambda: [load_mesh(s) for s in specs])
        print(f"YCB visual meshes, first load: {w / len(specs) * 1000:.0f} ms wall per object")
        for s in specs:
            if not s.symmetric:
                continue
            v = load_mesh(s).vertices * 1000.0
            sym, w, c = timed(bop_symmetries, v, True)
            print(f"  symmetry {s.name:<24} {w:.2f} s wall, {c:.2f} s CPU: {describe(sym)}")


if __name__ == "__main__":
    main()
