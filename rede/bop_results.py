"""Pose estimates as a BOP19 results file, the CSV that bop_toolkit's ``eval_bop19_pose.py``
scores (VSD, MSSD, MSPD).

Format (BOP Challenge 2019 onwards): a header line ``scene_id,im_id,obj_id,score,R,t,time``,
then one line per estimate; ``R`` is the 9 entries of the rotation (model to camera),
row-major, separated by spaces; ``t`` the 3 entries of the translation in millimetres,
separated by spaces; ``time`` the seconds the method took for the whole image, the same on
every line of that image (-1 when unknown).  The file is named ``METHOD_DATASET-SPLIT.csv``
(``METHOD`` without underscores, ``DATASET`` and ``SPLIT`` without underscores or dashes,
an optional ``-SPLITTYPE`` after the split), which the scorer parses.

Pure standard library and numpy; written through a temporary file and a rename.
"""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from rede.core.atomic import atomic_write_bytes
from rede.core.errors import UserError

HEADER = "scene_id,im_id,obj_id,score,R,t,time"
_NAME = re.compile(r"^(?P<method>[A-Za-z0-9-]+)_(?P<dataset>[A-Za-z0-9]+)-(?P<split>[A-Za-z0-9]+)"
                   r"(-(?P<split_type>[A-Za-z0-9]+))?\.csv$")


def bop_name(text: str) -> str:
    """``text`` with the characters BOP's file names cannot hold (anything but letters and
    digits) removed: ``ycb_sim`` -> ``ycbsim``."""
    return re.sub(r"[^A-Za-z0-9]", "", str(text))


def results_filename(method: str, dataset: str, split: str) -> str:
    """``METHOD_DATASET-SPLIT.csv`` with each part made a valid BOP name (:func:`bop_name`;
    the method keeps its dashes)."""
    method = re.sub(r"[^A-Za-z0-9-]", "", str(method))
    return f"{method}_{bop_name(dataset)}-{bop_name(split)}.csv"


def check_results_path(path: str | Path) -> dict:
    """The parts {method, dataset, split, split_type} of a results file name; UserError
    naming the file when it does not follow ``METHOD_DATASET-SPLIT.csv``."""
    m = _NAME.match(Path(path).name)
    if m is None:
        raise UserError(f"{path}: a BOP19 results file is named METHOD_DATASET-SPLIT.csv "
                        f"(METHOD without underscores, DATASET and SPLIT letters and digits "
                        f"only), e.g. rede_ycbv-test.csv")
    return m.groupdict()


def image_times(scene_ids, im_ids, seconds) -> np.ndarray:
    """(N,) seconds per image for N estimates: the sum of ``seconds`` (N,) (each estimate's
    share of its batch) over the estimates of the same (scene_id, im_id), repeated on each."""
    keys = np.stack([np.asarray(scene_ids, np.int64), np.asarray(im_ids, np.int64)], 1)
    _, inverse = np.unique(keys, axis=0, return_inverse=True)
    inverse = inverse.reshape(-1)
    totals = np.bincount(inverse, weights=np.asarray(seconds, float))
    return totals[inverse]


def _number(x: float) -> str:
    return repr(float(x))                 # round-trips exactly


def format_results(scene_ids, im_ids, obj_ids, scores, R, t_mm, times) -> str:
    """The CSV text of N estimates: ids (N,), scores (N,), R (N, 3, 3), t_mm (N, 3),
    times (N,) seconds per image."""
    R = np.asarray(R, float).reshape(-1, 9)
    t_mm = np.asarray(t_mm, float).reshape(-1, 3)
    lines = [HEADER]
    for s, i, o, sc, r, t, tm in zip(scene_ids, im_ids, obj_ids, scores, R, t_mm, times):
        lines.append(f"{int(s)},{int(i)},{int(o)},{_number(sc)},"
                     f"{' '.join(map(_number, r))},{' '.join(map(_number, t))},{_number(tm)}")
    return "\n".join(lines) + "\n"


def write_results(path: str | Path, scene_ids, im_ids, obj_ids, scores, R, t_m, seconds
                  ) -> Path:
    """Write a BOP19 results file (the name is checked, :func:`check_results_path`): R
    (N, 3, 3) model-to-camera rotations, ``t_m`` (N, 3) translations in metres (written in
    mm), ``seconds`` (N,) each estimate's share of the computation (summed per image,
    :func:`image_times`).  Estimates with a non-finite pose are left out."""
    path = Path(path)
    check_results_path(path)
    R = np.asarray(R, float).reshape(-1, 3, 3)
    t_m = np.asarray(t_m, float).reshape(-1, 3)
    scores = np.nan_to_num(np.asarray(scores, float), nan=0.0)
    ok = np.isfinite(R).all((1, 2)) & np.isfinite(t_m).all(1)
    times = image_times(scene_ids, im_ids, np.nan_to_num(np.asarray(seconds, float)))
    sel = np.flatnonzero(ok)
    text = format_results(np.asarray(scene_ids)[sel], np.asarray(im_ids)[sel],
                          np.asarray(obj_ids)[sel], scores[sel], R[sel], 1000.0 * t_m[sel],
                          times[sel])
    atomic_write_bytes(path, text.encode())
    return path
