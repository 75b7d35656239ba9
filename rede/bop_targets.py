"""BOP test targets (``test_targets_bop19.json``): a frame source restricted to them.

The BOP challenge evaluates, per image, ``inst_count`` instances of each listed object
(``[{"scene_id", "im_id", "obj_id", "inst_count"}, ...]``), not every annotation of the
split.  :class:`BOPTargetSource` keeps exactly those: for each target the ``inst_count``
ground-truth instances of the object in that image with the largest ``visib_fract`` (BOP
counts the instances at least 10 % visible).  Every target instance is kept, however little of
it shows, so that one whose crop is unusable counts as a failure in ``rede eval``.

Masks are the ground-truth visible masks (``mask_visib``).  BOP's official protocol runs the
estimator on *detections* (the estimator must find the objects itself) and scores with
VSD / MSSD / MSPD; here the masks are given and the scores are ADD(-S), so the numbers measure
pose estimation from a perfect segmentation and are not comparable with the BOP leaderboard.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from rede.core import bop
from rede.data import BOPFrameSource, DataError

TARGETS_FILE = "test_targets_bop19.json"
TARGET_KEYS = ("scene_id", "im_id", "obj_id", "inst_count")


def load_targets(path: Path) -> np.ndarray:
    """``test_targets_bop19.json`` -> (T, 4) int64 rows (scene_id, im_id, obj_id, inst_count).

    Raises :class:`rede.core.bop.BOPFormatError` naming the file when it is missing or an
    entry is malformed.
    """
    path = Path(path)
    data = bop.load_json(path, int_keys=False)
    if not isinstance(data, list):
        raise bop.BOPFormatError(f"{path}: expected a list of targets, got {type(data).__name__}")
    rows = []
    for j, t in enumerate(data):
        try:
            rows.append([int(t[k]) for k in TARGET_KEYS])
        except (TypeError, KeyError, ValueError):
            raise bop.BOPFormatError(f"{path}: target {j} is not {{scene_id, im_id, obj_id, "
                                     f"inst_count}} integers: {t!r}") from None
        if rows[-1][3] < 1:
            raise bop.BOPFormatError(f"{path}: target {j} has inst_count {rows[-1][3]} < 1")
    return np.asarray(rows, np.int64).reshape(-1, 4)


class BOPTargetSource(BOPFrameSource):
    """The target instances of split ``split`` of the BOP data set ``root`` (a frame source;
    see the module docstring).  ``targets``: a targets file, or (T, 4) rows as
    :func:`load_targets` returns; ``obj_ids``: keep the targets of these objects only.

    Raises :class:`rede.core.bop.BOPFormatError` when a target names an image that the split
    lacks, or more instances than the image holds.
    """

    def __init__(self, root: Path, split: str, targets, obj_ids=None):
        self.root, self.split = Path(root), split
        where = str(targets) if isinstance(targets, (str, Path)) else "the targets"
        rows = load_targets(targets) if isinstance(targets, (str, Path)) else \
            np.asarray(targets, np.int64).reshape(-1, 4)
        wanted = None if obj_ids is None else {int(i) for i in obj_ids}
        scenes: dict[int, dict] = {}
        refs, poses, Ks, scales = [], [], [], []
        available = set(bop.list_scenes(self.root, split))
        for scene_id, im_id, obj_id, count in rows.tolist():
            if wanted is not None and obj_id not in wanted:
                continue
            if scene_id not in available:
                raise bop.BOPFormatError(f"{where}: scene {scene_id} is not in "
                                         f"{self.root / split}")
            if scene_id not in scenes:
                scenes[scene_id] = bop.load_scene(self.root, split, scene_id)
            scene = scenes[scene_id]
            anns, cam = scene["gt"].get(im_id), scene["camera"].get(im_id)
            if anns is None or cam is None:
                raise bop.BOPFormatError(f"{where}: image {im_id} of scene {scene_id} is not "
                                         f"annotated in {scene['dir']}")
            inst = [g for g, a in enumerate(anns) if a.obj_id == obj_id]
            if len(inst) < count:
                raise bop.BOPFormatError(
                    f"{where}: scene {scene_id} image {im_id} holds {len(inst)} instances of "
                    f"object {obj_id}, the target asks for {count}")
            inst.sort(key=lambda g: (-anns[g].visib_fract, g))
            for gt_id in sorted(inst[:count]):
                refs.append((scene_id, im_id, gt_id, obj_id))
                poses.append(anns[gt_id].T_cam_model)
                Ks.append(cam["K"])
                scales.append(cam["depth_scale"])
        if not refs:
            raise DataError("no target" + ("" if wanted is None else
                                            f" of objects {sorted(wanted)}")
                            + f" in {where} for {self.root / split}")
        self.refs = np.asarray(refs, np.int64).reshape(-1, 4)   # scene_id, im_id, gt_id, obj_id
        self.T_cam_model = np.asarray(poses, np.float64)
        self.K = np.asarray(Ks, np.float64)
        self.depth_scale = np.asarray(scales, np.float64)


def write_targets(path: Path, targets) -> Path:
    """Write (T, 4) rows (scene_id, im_id, obj_id, inst_count) as a BOP targets file."""
    rows = np.asarray(targets, np.int64).reshape(-1, 4)
    bop.save_json(Path(path), [dict(zip(TARGET_KEYS, map(int, r))) for r in rows])
    return Path(path)


def targets_of_split(root: Path, split: str, min_visib_fract: float = 0.1) -> np.ndarray:
    """The targets BOP would list for a split: per image and object, the number of instances
    at least ``min_visib_fract`` visible -> (T, 4) rows (scene_id, im_id, obj_id, inst_count)."""
    rows = []
    for scene_id in bop.list_scenes(root, split):
        gt = bop.load_scene(root, split, scene_id)["gt"]
        for im_id in sorted(gt):
            counts: dict[int, int] = {}
            for a in gt[im_id]:
                if a.visib_fract >= min_visib_fract:
                    counts[a.obj_id] = counts.get(a.obj_id, 0) + 1
            rows += [(scene_id, im_id, o, c) for o, c in sorted(counts.items())]
    return np.asarray(rows, np.int64).reshape(-1, 4)
