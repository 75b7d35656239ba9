"""Strict JSON out of numpy-laden results: one converter and one atomic writer, for the BOP
files, the evaluation reports and the grasp benchmark's reports."""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from rede.core.atomic import atomic_write_bytes


def to_json(obj, sort_key=None):
    """``obj`` (dicts, lists, tuples, numpy arrays and scalars, Paths, plain values) as plain
    JSON values: dict keys as strings (ordered by ``sort_key(key)`` when given), arrays as
    lists, numpy scalars as Python numbers, Paths as strings, non-finite floats as None."""
    if isinstance(obj, dict):
        items = sorted(obj.items(), key=lambda kv: sort_key(kv[0])) if sort_key else obj.items()
        return {str(k): to_json(v, sort_key) for k, v in items}
    if isinstance(obj, (list, tuple)):
        return [to_json(v, sort_key) for v in obj]
    if isinstance(obj, np.ndarray):
        return [to_json(v, sort_key) for v in obj.tolist()]
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, Path):
        return str(obj)
    return obj


def write_json(path: str | Path, obj, indent: int = 1, sort_key=None) -> Path:
    """``obj`` as strict JSON (:func:`to_json`) with a final newline, written atomically."""
    path = Path(path)
    atomic_write_bytes(path, (json.dumps(to_json(obj, sort_key), indent=indent) + "\n").encode())
    return path
