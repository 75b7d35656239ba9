"""COCO instance annotations of a BOP scene (``scene_gt_coco.json``), as bop_toolkit's
``calc_gt_coco.py`` writes them, so that a detector (Mask R-CNN, detectron2, YOLO) trains on
the generated frames and gives REDE its masks on a real robot.

Per scene: ``images`` (``id`` = im_id, ``file_name`` relative to the scene folder, width,
height), ``categories`` (``id`` = obj_id), ``annotations``: one per ground-truth instance,
``segmentation`` the run-length-encoded *visible* mask (``mask_visib``), ``bbox`` its
[x, y, width, height], ``area`` its pixel count, ``iscrowd`` 0, and ``ignore`` true for an
instance less than ``min_visib_fract`` visible (BOP's 10 %), which detectors should neither
learn from nor be scored on.

RLE: pycocotools' compressed string when it is installed (the ``coco`` extra), else COCO's
uncompressed RLE (``counts`` a list of run lengths, column-major, starting with zeros), which
pycocotools, detectron2 and the COCO API read too; a note in the log says which.
"""
from __future__ import annotations

import logging

import numpy as np

log = logging.getLogger(__name__)
_NOTED = False


def _pycocotools():
    try:
        from pycocotools import mask as mask_utils
        return mask_utils
    except ImportError:
        global _NOTED
        if not _NOTED:
            log.warning("pycocotools is not installed: scene_gt_coco.json holds uncompressed "
                        "RLE masks (larger files, same content); pip install pycocotools "
                        "(the 'coco' extra) for compressed ones")
            _NOTED = True
        return None


def rle_encode(mask: np.ndarray) -> dict:
    """COCO RLE of a (H, W) bool mask: {"size": [H, W], "counts": str (compressed, with
    pycocotools) or list[int] (uncompressed)}."""
    m = np.asarray(mask, bool)
    utils = _pycocotools()
    if utils is not None:
        rle = utils.encode(np.asfortranarray(m.astype(np.uint8)))
        return {"size": [int(s) for s in rle["size"]], "counts": rle["counts"].decode("ascii")}
    flat = m.ravel(order="F").astype(np.int8)
    change = np.flatnonzero(np.diff(flat)) + 1
    bounds = np.concatenate([[0], change, [flat.size]])
    counts = np.diff(bounds).tolist()
    if flat.size and flat[0]:                    # runs start with zeros
        counts = [0] + counts
    return {"size": [int(m.shape[0]), int(m.shape[1])], "counts": [int(c) for c in counts]}


def rle_decode(rle: dict) -> np.ndarray:
    """The (H, W) bool mask of a COCO RLE (compressed needs pycocotools)."""
    h, w = (int(s) for s in rle["size"])
    counts = rle["counts"]
    if isinstance(counts, (str, bytes)):
        from pycocotools import mask as mask_utils
        data = {"size": [h, w], "counts": counts.encode() if isinstance(counts, str) else counts}
        return mask_utils.decode(data).astype(bool)
    values = np.zeros(int(np.sum(counts)), bool)
    pos, on = 0, False
    for c in counts:
        values[pos:pos + c] = on
        pos, on = pos + c, not on
    return values.reshape((w, h)).T


def bbox_xywh(mask: np.ndarray) -> list[int]:
    """[x, y, width, height] of a (H, W) bool mask's pixels ([0, 0, 0, 0] when empty)."""
    ys, xs = np.nonzero(np.asarray(mask, bool))
    if not len(xs):
        return [0, 0, 0, 0]
    return [int(xs.min()), int(ys.min()), int(xs.max() - xs.min() + 1),
            int(ys.max() - ys.min() + 1)]


def image_entry(im_id: int, file_name: str, width: int, height: int) -> dict:
    return {"id": int(im_id), "file_name": file_name, "width": int(width),
            "height": int(height), "license": 0, "date_captured": ""}


def annotation_entry(ann_id: int, im_id: int, obj_id: int, visib: np.ndarray,
                     visib_fract: float, min_visib_fract: float = 0.1) -> dict:
    """One COCO instance: the visible mask (H, W) as RLE, its box and area, ``ignore`` below
    ``min_visib_fract`` visible."""
    m = np.asarray(visib, bool)
    return {"id": int(ann_id), "image_id": int(im_id), "category_id": int(obj_id),
            "iscrowd": 0, "area": int(np.count_nonzero(m)), "bbox": bbox_xywh(m),
            "segmentation": rle_encode(m), "width": int(m.shape[1]), "height": int(m.shape[0]),
            "ignore": bool(visib_fract < min_visib_fract)}


def scene_coco(images: list[dict], annotations: list[dict], obj_ids, dataset: str = "rede-sim"
               ) -> dict:
    """The ``scene_gt_coco.json`` mapping: info, licenses, categories (one per obj_id in
    ``obj_ids``), images, annotations."""
    cats = [{"id": int(i), "name": str(int(i)), "supercategory": dataset}
            for i in sorted({int(i) for i in obj_ids})]
    return {"info": {"description": dataset, "version": "1.0",
                     "url": "https://github.com/thodan/bop_toolkit"},
            "licenses": [], "categories": cats, "images": images, "annotations": annotations}
