"""Other BOP producers' layouts, converted from one of our data sets, for reader tests.

- :func:`to_blenderproc_pbr`: BlenderProc's BOP writer (a ``train_pbr`` split): JPG rgb, depth
  PNGs at ``depth_scale`` 0.1, no ``mask/`` folder (only ``mask_visib/``), image ids spread
  over the 1000 frames a BlenderProc scene holds (zero-padded to 6 digits), and
  ``models_info.json`` without symmetry entries.
- :func:`to_ycbv_real`: the BOP ``ycbv`` data set's ``train_real`` / ``test`` splits: PNG rgb,
  depth at ``depth_scale`` 0.1, ``mask/`` and ``mask_visib/``, scene ids from 48 (YCB-Video's
  test scenes are 48-59) and image ids from 1.

Both keep every pose, mask and depth value of the source, so a reader can be checked against
the source sample by sample.
"""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2

from rede.core import bop


def _copy_models(src: Path, dst: Path, strip_symmetries: bool) -> None:
    shutil.copytree(src / "models", dst / "models")
    if (src / "camera.json").is_file():
        shutil.copy(src / "camera.json", dst / "camera.json")
    if strip_symmetries:
        path = dst / "models" / "models_info.json"
        info = json.loads(path.read_text())
        for entry in info.values():
            entry.pop("symmetries_discrete", None)
            entry.pop("symmetries_continuous", None)
        path.write_text(json.dumps(info))


def _convert(src: Path, src_split: str, dst: Path, dst_split: str, scene_offset: int,
             im_map, rgb_ext: str, with_amodal: bool) -> Path:
    for sid in bop.list_scenes(src, src_split):
        sdir = bop.scene_dir(src, src_split, sid)
        odir = dst / dst_split / f"{sid + scene_offset:06d}"
        for sub in ("rgb", "depth", "mask_visib") + (("mask",) if with_amodal else ()):
            (odir / sub).mkdir(parents=True, exist_ok=True)
        cams = json.loads((sdir / "scene_camera.json").read_text())
        gts = json.loads((sdir / "scene_gt.json").read_text())
        infos = json.loads((sdir / "scene_gt_info.json").read_text())
        out_cams, out_gts, out_infos = {}, {}, {}
        for key in sorted(cams, key=int):
            im, new = int(key), im_map(int(key))
            rgb = bop.load_rgb(bop.image_path(sdir, "rgb", im))
            cv2.imwrite(str(odir / "rgb" / f"{new:06d}.{rgb_ext}"),
                        cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 95])
            depth = bop.load_depth(bop.image_path(sdir, "depth", im), cams[key]["depth_scale"])
            cv2.imwrite(str(odir / "depth" / f"{new:06d}.png"), bop.depth_to_png(depth, 0.1))
            for gt_id in range(len(gts[key])):
                for sub in ("mask_visib",) + (("mask",) if with_amodal else ()):
                    shutil.copy(sdir / sub / f"{im:06d}_{gt_id:06d}.png",
                                odir / sub / f"{new:06d}_{gt_id:06d}.png")
            out_cams[str(new)] = dict(cams[key], depth_scale=0.1)
            out_gts[str(new)] = gts[key]
            out_infos[str(new)] = infos[key]
        for name, data in (("scene_camera", out_cams), ("scene_gt", out_gts),
                           ("scene_gt_info", out_infos)):
            (odir / f"{name}.json").write_text(json.dumps(data))
    return dst


def to_blenderproc_pbr(src: Path, src_split: str, dst: Path) -> Path:
    """``dst`` with a BlenderProc-style ``train_pbr`` split of ``src/src_split``."""
    _copy_models(src, dst, strip_symmetries=True)
    return _convert(src, src_split, dst, "train_pbr", 0, lambda im: 333 * im, "jpg", False)


def to_ycbv_real(src: Path, src_split: str, dst: Path, dst_split: str = "train_real") -> Path:
    """``dst`` with a BOP-ycbv-style ``dst_split`` of ``src/src_split``."""
    _copy_models(src, dst, strip_symmetries=False)
    return _convert(src, src_split, dst, dst_split, 48, lambda im: im + 1, "png", True)
