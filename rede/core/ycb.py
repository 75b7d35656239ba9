"""The YCB-Video object table and the official YCB folder layout.

``rede/core/ycbv_objects.json`` holds, per YCB id (``"002_master_chef_can"``...): the short
name, the YCB-Video object id, the mass, whether ADD-S scores it (symmetric_for_adds) and
``T_g16k_to_ycbv``, the transform from the ``google_16k`` mesh frame to the YCB-Video model
frame. The generator (:mod:`sim.scene.objects`, :mod:`sim.scene.ycb_fetch`) and the estimator's YCB-Video
reader (:mod:`rede.ycbv`) both read it here.
"""
from __future__ import annotations

import json
from functools import lru_cache
from importlib import resources
from pathlib import Path

YCB_SUBDIR = "google_16k"   # <folder>/<id>/google_16k/textured.obj


@lru_cache(maxsize=1)
def ycbv_table() -> dict[str, dict]:
    """Per YCB id: name, ycbv_obj_id, mass_kg, symmetric_for_adds, T_g16k_to_ycbv (16 floats,
    row-major, metres)."""
    text = resources.files("rede.core").joinpath("ycbv_objects.json").read_text()
    return json.loads(text)


def ycbv_objects() -> tuple[str, ...]:
    """The 21 YCB ids in YCB-Video id order."""
    table = ycbv_table()
    return tuple(sorted(table, key=lambda k: table[k]["ycbv_obj_id"]))


def is_ycb_layout(folder: Path) -> bool:
    """Whether ``folder`` holds ``objects.json`` or ``<id>/google_16k/`` sub-folders."""
    folder = Path(folder)
    return (folder / "objects.json").is_file() or any(
        (d / YCB_SUBDIR).is_dir() for d in folder.iterdir() if d.is_dir())
