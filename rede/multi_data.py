"""Training on several BOP data sets at once: ours beside BlenderProc's ``train_pbr`` or
BOP's ycbv ``train_real``, say (``rede train --data A --data B:train_pbr``).

A data set is ``DIR`` (its split is the run's ``--split``) or ``DIR:SPLIT``
(:func:`parse_data_sets`).  :class:`ConcatSource` joins their frame sources into one: sample
``i`` of part ``k`` keeps its annotations, and its scene id becomes
``k * SCENE_STRIDE + scene_id`` so that scenes of different data sets never mix (held-out
validation scenes, scene subsets and the crop cache all work on scene ids).
:class:`ConcatCropCache` joins the parts' crop caches the same way.  The object models come
from the first data set; the others must use the same object ids (:func:`check_models`).
"""
from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from rede.core.errors import UserError

SCENE_STRIDE = 1_000_000


def parse_data_sets(items, split: str) -> list[tuple[Path, str]]:
    """[(root, split)] from ``DIR`` or ``DIR:SPLIT`` strings (or paths); ``split`` fills
    in for a bare ``DIR``."""
    out = []
    for item in items:
        text = str(item)
        root, sep, sub = text.rpartition(":")
        if sep and root and sub and "/" not in sub:
            out.append((Path(root), sub))
        else:
            out.append((Path(text), split))
    if len(set(out)) != len(out):
        raise UserError(f"a data set is given twice: {[f'{r}:{s}' for r, s in out]}")
    return out


def check_models(parts: list[tuple[Path, str]]) -> None:
    """UserError naming the data set whose objects the first one's models do not cover, or
    whose model of an object differs (diameter more than 1 % off)."""
    from rede.core import bop
    first = bop.load_models_info(parts[0][0])
    for root, _ in parts[1:]:
        info = bop.load_models_info(root)
        missing = sorted(set(info) - set(first))
        if missing:
            raise UserError(f"{root}: objects {missing} have no model in the first data set "
                            f"{parts[0][0]} (its models are used for all)")
        for obj_id, entry in info.items():
            a, b = float(first[obj_id]["diameter"]), float(entry["diameter"])
            if abs(a - b) > 0.01 * max(a, b):
                raise UserError(f"{root}: object {obj_id}'s model (diameter {b:.1f} mm) is not "
                                f"the first data set's ({a:.1f} mm)")


class ConcatSource:
    """Frame sources end to end (``__len__``, ``obj_id(i)``, ``load(i)``, ``refs``), scene
    ids offset by ``k * SCENE_STRIDE`` for part ``k``."""

    root = split = None

    def __init__(self, parts: list):
        if not parts:
            raise ValueError("ConcatSource needs at least one source")
        self.parts = list(parts)
        sizes = [len(p) for p in self.parts]
        self.starts = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
        refs = []
        for k, p in enumerate(self.parts):
            r = np.array(p.refs, np.int64, copy=True)
            r[:, 0] += k * SCENE_STRIDE
            refs.append(r)
        self.refs = np.concatenate(refs)
        self.T_cam_model = np.concatenate([p.T_cam_model for p in self.parts]) \
            if all(hasattr(p, "T_cam_model") for p in self.parts) else None

    def __len__(self) -> int:
        return int(self.starts[-1])

    def _where(self, i: int) -> tuple[int, int]:
        k = int(np.searchsorted(self.starts, i, side="right") - 1)
        return k, int(i - self.starts[k])

    def obj_id(self, i: int) -> int:
        return int(self.refs[i, 3])

    def load(self, i: int, images=None):
        k, j = self._where(int(i))
        frame = self.parts[k].load(j) if images is None else self.parts[k].load(j, images=images)
        s, im, gt = frame.frame
        return dataclasses.replace(frame, frame=(int(s) + k * SCENE_STRIDE, im, gt))


class ConcatCropCache:
    """The crop caches of a :class:`ConcatSource`'s parts as one: ``view(refs)`` takes the
    offset refs (part = scene id // ``SCENE_STRIDE``), ``cache[i]`` the ``i``-th of them."""

    def __init__(self, caches: list, index: np.ndarray | None = None):
        self.caches, self.index = list(caches), index

    def __len__(self) -> int:
        return len(self.index) if self.index is not None else sum(len(c) for c in self.caches)

    def view(self, refs) -> "ConcatCropCache":
        refs = np.asarray(refs, np.int64)
        part = refs[:, 0] // SCENE_STRIDE
        index = np.zeros((len(refs), 2), np.int64)
        views = []
        for k, cache in enumerate(self.caches):
            sel = np.flatnonzero(part == k)
            local = refs[sel].copy()
            local[:, 0] -= k * SCENE_STRIDE
            views.append(cache.view(local))
            index[sel, 0], index[sel, 1] = k, np.arange(len(sel))
        return ConcatCropCache(views, index)

    def __getitem__(self, i: int):
        if self.index is None:
            raise TypeError("index a view of a ConcatCropCache (view(refs))")
        k, j = self.index[int(i)]
        return self.caches[int(k)][int(j)]
