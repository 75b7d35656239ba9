"""Training / evaluation samples for REDE from a BOP data set.

One sample is one annotated object instance in one frame (with ``visib_fract`` at least
``min_visib_fract``).  Preprocessing is :func:`crop_and_sample`, a pure function shared with
inference (``rede.api``):

1. a square box around the mask's bounding box (side ``max(w, h) * crop_scale + 2 *
   crop_margin``, centred on it; parts outside the image are zero-padded, never shifted,
   so the object stays centred and the scale stays faithful);
2. optionally :func:`rede.augment.augment_roi` (occluders) on that native-resolution region;
3. ``num_points`` pixels of the mask with valid depth (optionally with Gaussian depth noise),
   back-projected to camera-frame points
   (all of them once, then repeats, when there are fewer), and ``choose``: each point's
   pixel index in the resized ``S x S`` crop, row-major, to gather colour features;
4. the colour crop resized to ``S x S`` (optionally :func:`rede.augment.augment_photometric`),
   normalised with the ImageNet mean and std, channels first.

Frames come from a *frame source* (:class:`BOPFrameSource` here; anything with ``__len__``,
``obj_id(i)`` and ``load(i) -> AnnotatedFrame`` will do), so that another layout can feed the
same :class:`PoseDataset`.  Randomness is drawn per item from
``SeedSequence([seed, epoch, index, ...])``: no RNG state is shared between data-loader
workers, and a data set gives the same samples for the same ``(seed, epoch)``.  Call
:meth:`PoseDataset.set_epoch` before each epoch; the epoch lives in shared memory, so
persistent data-loader workers (forked after the data set was made) see it.  Training can
draw from a :class:`rede.crop_cache.CropCache` instead of decoding frames
(:meth:`PoseDataset.use_crop_cache`, :func:`sample_cached_crop`).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional, Protocol

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset

from rede.augment import (
    AugmentConfig,
    add_depth_noise,
    augment_photometric,
    augment_roi,
    valid_depth,
)
from rede.core import bop
from rede.core.config import ConfigError
from rede.core.errors import UserError
from rede.core.transforms import backproject_pixels
from rede.keypoints import ObjectTable, load_object_table
from rede.masks import MaskNoiseConfig, degrade_mask

IMAGENET_MEAN = np.array([0.485, 0.456, 0.406], np.float32)
IMAGENET_STD = np.array([0.229, 0.224, 0.225], np.float32)
MASK_SOURCES = ("gt", "noisy")
#: Absolute floor on the valid points of a sample, whatever ``min_valid_points`` says.
MIN_POINTS = 3
#: Draws per item (new mask noise / augmentation) before another item replaces it.
ATTEMPTS_PER_ITEM = 2
#: Replacement items tried before giving up on an index.
MAX_HOPS = 20


class DataError(UserError):
    """The data set has no usable sample (the message names the folder)."""


@dataclass
class DataConfig:
    num_points: int = field(default=500, metadata={"help": "points sampled per object"})
    crop_size: int = field(default=128, metadata={"help": "side of the square colour crop (px)"})
    crop_scale: float = field(default=1.1, metadata={
        "help": "crop side = max(bbox w, h) * crop_scale + 2 * crop_margin"})
    crop_margin: int = field(default=4, metadata={"help": "extra crop border (px)"})
    min_visib_fract: float = field(default=0.1, metadata={
        "help": "skip instances less visible than this"})
    min_valid_points: int = field(default=30, metadata={
        "help": "skip instances with fewer masked pixels of valid depth"})
    mask_source: str = field(default="gt", metadata={
        "help": "object mask: the ground-truth visible mask, or a degraded copy of it",
        "choices": list(MASK_SOURCES)})
    mask_noise: MaskNoiseConfig = field(default_factory=MaskNoiseConfig)
    augment: bool = field(default=True, metadata={"help": "augment training samples"})
    augmentation: AugmentConfig = field(default_factory=AugmentConfig)
    n_model_points: int = field(default=500, metadata={
        "help": "model surface points per object (loss / residuals)"})
    n_fps_keypoints: int = field(default=8, metadata={
        "help": "farthest-point keypoints per object (the box centre is added)"})
    verify_points: int = field(default=0, metadata={
        "help": "also sample this many mask points with full-resolution colours "
                "(verify_points / verify_colours: rede.multistart's verification); 0: none"})
    # typing.Optional, not "| None": rede.core.config's CLI helper only recognises typing.Union
    obj_ids: Optional[tuple[int, ...]] = field(default=None, metadata={
        "help": "use only these object ids (default: all models)"})

    def __post_init__(self):
        if self.mask_source not in MASK_SOURCES:
            raise ConfigError(f"mask_source must be one of {MASK_SOURCES}, got {self.mask_source!r}")
        for name in ("num_points", "n_model_points"):
            if getattr(self, name) < 1:
                raise ConfigError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.verify_points < 0:
            raise ConfigError(f"verify_points must be >= 0, got {self.verify_points}")
        if self.crop_size < 8:
            raise ConfigError(f"crop_size must be >= 8, got {self.crop_size}")
        if self.crop_scale < 1.0 or self.crop_margin < 0:
            raise ConfigError("crop_scale must be >= 1 and crop_margin >= 0")
        if not 0.0 <= self.min_visib_fract <= 1.0:
            raise ConfigError(f"min_visib_fract must be in [0, 1], got {self.min_visib_fract}")
        if self.obj_ids is not None:
            self.obj_ids = tuple(int(i) for i in self.obj_ids)


# --------------------------------------------------------------------------- preprocessing
#: The depth crop (``depth_roi``, for :mod:`rede.multistart`'s free-space test) covers the
#: colour crop's box scaled by this about its centre: a wrong pose hypothesis often sticks
#: out of the object's visible box.
DEPTH_ROI_SCALE = 2.0


def scale_box(box: np.ndarray, factor: float) -> np.ndarray:
    """A square box [x0, y0, x1, y1] scaled by ``factor`` about its centre -> (4,) int64."""
    side = int(box[2] - box[0])
    new = max(1, int(round(side * factor)))
    x0 = int(box[0]) + (side - new) // 2
    y0 = int(box[1]) + (side - new) // 2
    return np.array([x0, y0, x0 + new, y0 + new], np.int64)


def square_box(bbox_xywh, crop_scale: float = 1.1, crop_margin: int = 4) -> np.ndarray:
    """BOP box [x, y, w, h] -> square crop box (4,) int64 ``[x0, y0, x1, y1]`` (x1, y1 exclusive).

    Centred on the box, side ``round(max(w, h) * crop_scale) + 2 * crop_margin``; it may
    extend past the image (see :func:`extract_roi`).
    """
    x, y, w, h = (float(v) for v in bbox_xywh)
    side = max(1, int(round(max(w, h) * crop_scale)) + 2 * int(crop_margin))
    x0 = int(np.floor(x + w / 2 - side / 2 + 0.5))
    y0 = int(np.floor(y + h / 2 - side / 2 + 0.5))
    return np.array([x0, y0, x0 + side, y0 + side], np.int64)


def extract_roi(image: np.ndarray, box: np.ndarray, fill=0) -> np.ndarray:
    """``image[y0:y1, x0:x1]`` of (H, W, ...) for a box that may leave the image -> (h, w, ...).

    Outside pixels are ``fill``.  A view of ``image`` when the box lies inside it.
    """
    x0, y0, x1, y1 = (int(v) for v in box)
    H, W = image.shape[:2]
    if x0 >= 0 and y0 >= 0 and x1 <= W and y1 <= H:
        return image[y0:y1, x0:x1]
    out = np.full((y1 - y0, x1 - x0) + image.shape[2:], fill, image.dtype)
    ix0, iy0, ix1, iy1 = max(x0, 0), max(y0, 0), min(x1, W), min(y1, H)
    if ix0 < ix1 and iy0 < iy1:
        out[iy0 - y0:iy1 - y0, ix0 - x0:ix1 - x0] = image[iy0:iy1, ix0:ix1]
    return out


def sample_indices(n: int, k: int, rng: np.random.Generator) -> np.ndarray:
    """(k,) indices into ``n`` items: distinct when ``n >= k``, else every item, then repeats."""
    if n >= k:
        return rng.choice(n, k, replace=False)
    return np.concatenate([rng.permutation(n), rng.integers(0, n, k - n)])


#: ``x -> (x / 255 - mean) / std`` per channel as the 3 x 4 affine map of ``cv2.transform``
_NORMALIZE = np.concatenate([np.diag(1.0 / (255.0 * IMAGENET_STD.astype(np.float64))),
                             (-IMAGENET_MEAN / IMAGENET_STD).astype(np.float64)[:, None]], 1)


def normalize_rgb(rgb: np.ndarray) -> np.ndarray:
    """(S, S, 3) uint8 -> (3, S, S) float32, ImageNet mean/std normalised (one
    ``cv2.transform`` pass, much cheaper than numpy broadcasting on a training crop)."""
    x = cv2.transform(np.ascontiguousarray(rgb, np.float32), _NORMALIZE)
    return np.ascontiguousarray(x.reshape(rgb.shape).transpose(2, 0, 1))


def resize_colour(rgb_r: np.ndarray, S: int) -> np.ndarray:
    """A square colour region (n, n, 3) uint8 resized to (S, S, 3): area averaging when it
    shrinks, bilinear when it grows (the network's colour crop)."""
    interp = cv2.INTER_AREA if rgb_r.shape[0] > S else cv2.INTER_LINEAR
    return cv2.resize(np.ascontiguousarray(rgb_r), (S, S), interpolation=interp)


def _sample_roi(rgb_r: np.ndarray, depth_r: np.ndarray, mask_r: np.ndarray, cfg: DataConfig,
                rng: np.random.Generator, augment: AugmentConfig | None):
    """Occluders on a region, then ``cfg.num_points`` of its masked pixels with valid depth
    and their (noisy) depths -> (rgb_r, depth_r, us_all, vs_all, us, vs, z), region pixel
    coordinates; None when too few pixels are usable.  The random draws, in this order, are
    those of :func:`crop_and_sample` and :func:`sample_cached_crop` alike."""
    if augment is not None:
        rgb_r, depth_r, mask_r = augment_roi(rgb_r, depth_r, mask_r, rng, augment)
    vs_all, us_all = np.nonzero(mask_r & valid_depth(depth_r))
    if len(us_all) < max(MIN_POINTS, cfg.min_valid_points):
        return None
    sel = sample_indices(len(us_all), cfg.num_points, rng)
    us, vs = us_all[sel], vs_all[sel]
    z = depth_r[vs, us]
    if augment is not None and augment.depth_noise_std > 0:
        z = add_depth_noise(z, rng, augment.depth_noise_std)
        z = np.where(z > 0, z, depth_r[vs, us])    # never turn a valid depth invalid
    return rgb_r, depth_r, us_all, vs_all, us, vs, z


def crop_and_sample(rgb: np.ndarray, depth: np.ndarray, mask: np.ndarray, K: np.ndarray,
                    cfg: DataConfig, rng: np.random.Generator | None = None,
                    augment: AugmentConfig | None = None) -> dict | None:
    """The network input for one object (see the module docstring), or None when unusable.

    rgb (H, W, 3) uint8, depth (H, W) float metres (0 / NaN / inf = missing), mask (H, W)
    bool, K (3, 3).  ``augment``: training augmentations, None at inference.
    Returns {"rgb" (3, S, S) float32, "points" (N, 3) float32 metres, "choose" (N,) int64,
    "box" (4,) int64 [x0, y0, x1, y1] in the image, "depth_roi" (S, S) float32 metres (the
    depth of "depth_box" (4,) int64, the box scaled by :data:`DEPTH_ROI_SCALE`,
    nearest-neighbour resized, 0 = missing: the free-space test of :mod:`rede.multistart`),
    "n_valid" int}; None when fewer than
    ``max(3, cfg.min_valid_points)`` mask pixels have valid depth (empty mask, no depth...).
    """
    rng = np.random.default_rng(0) if rng is None else rng
    mask = np.ascontiguousarray(mask, bool)
    x, y, w, h = cv2.boundingRect(mask.view(np.uint8))
    if w == 0 or h == 0:
        return None
    box = square_box((x, y, w, h), cfg.crop_scale, cfg.crop_margin)
    roi = _sample_roi(extract_roi(rgb, box), extract_roi(depth, box), extract_roi(mask, box),
                      cfg, rng, augment)
    if roi is None:
        return None
    rgb_r, depth_r, us_all, vs_all, us, vs, z = roi
    n_valid = len(us_all)
    points = backproject_pixels(us + box[0], vs + box[1], z, K).astype(np.float32)
    side, S = int(box[2] - box[0]), int(cfg.crop_size)
    scale = S / side
    cu = np.minimum(((us + 0.5) * scale).astype(np.int64), S - 1)
    cv = np.minimum(((vs + 0.5) * scale).astype(np.int64), S - 1)
    crop = resize_colour(rgb_r, S)
    if augment is not None:
        crop = augment_photometric(crop, rng, augment)
    depth_box = scale_box(box, DEPTH_ROI_SCALE)
    depth_s = cv2.resize(np.ascontiguousarray(extract_roi(depth, depth_box), np.float32), (S, S),
                         interpolation=cv2.INTER_NEAREST)
    depth_s[~valid_depth(depth_s)] = 0.0
    out = {"rgb": normalize_rgb(crop), "points": points, "choose": cv * S + cu,
           "box": box, "depth_roi": depth_s, "depth_box": depth_box, "n_valid": n_valid}
    if cfg.verify_points > 0:
        sel = sample_indices(n_valid, cfg.verify_points, rng)
        vu, vv = us_all[sel], vs_all[sel]
        out["verify_points"] = backproject_pixels(vu + box[0], vv + box[1], depth_r[vv, vu],
                                           K).astype(np.float32)
        out["verify_colours"] = np.ascontiguousarray(rgb_r[vv, vu, :3], np.uint8)
    return out


def sample_cached_crop(crop, cfg: DataConfig, rng: np.random.Generator,
                       augment: AugmentConfig | None = None) -> dict | None:
    """:func:`crop_and_sample` from a :class:`rede.crop_cache.CachedCrop` (training only).

    The cached crop is the object's square box resampled to ``side x side``; occluders,
    depth noise and colour jitter are applied to it as ``crop_and_sample`` applies them to
    the frame's region, points are back-projected at the frame pixels the cache recorded,
    and the colour crop is resized to ``cfg.crop_size`` when ``side`` differs.  Returns
    {"rgb", "points", "choose", "box", "n_valid"} as :func:`crop_and_sample`, or None.
    """
    from rede.crop_cache import source_pixels

    roi = _sample_roi(crop.rgb, crop.depth, crop.mask, cfg, rng, augment)
    if roi is None:
        return None
    rgb_r, _, us_all, _, us, vs, z = roi
    n_valid = len(us_all)
    side, S = rgb_r.shape[0], int(cfg.crop_size)
    pu, pv = source_pixels(crop.box, side)
    points = backproject_pixels(pu[us], pv[vs], z, crop.K).astype(np.float32)
    if side != S:
        cu = np.minimum(((us + 0.5) * (S / side)).astype(np.int64), S - 1)
        cv = np.minimum(((vs + 0.5) * (S / side)).astype(np.int64), S - 1)
        rgb_r = resize_colour(rgb_r, S)
    else:
        cu, cv = us.astype(np.int64), vs.astype(np.int64)
    if augment is not None:
        rgb_r = augment_photometric(rgb_r, rng, augment)
    return {"rgb": normalize_rgb(rgb_r), "points": points, "choose": cv * S + cu,
            "box": np.asarray(crop.box, np.int64), "n_valid": n_valid}


# --------------------------------------------------------------------------- frame sources
@dataclass
class AnnotatedFrame:
    """One annotated object in one frame, as a frame source delivers it."""
    rgb: np.ndarray            # (H, W, 3) uint8
    depth: np.ndarray          # (H, W) float32 metres, 0 = missing
    mask: np.ndarray           # (H, W) bool, the visible mask
    K: np.ndarray              # (3, 3)
    T_cam_model: np.ndarray    # (4, 4) metres
    obj_id: int
    frame: tuple[int, int, int]  # (scene_id, im_id, gt_id)


class FrameSource(Protocol):
    def __len__(self) -> int: ...
    def obj_id(self, i: int) -> int: ...
    def load(self, i: int) -> AnnotatedFrame: ...


class BOPFrameSource:
    """The annotated instances of one split of a BOP data set, indexed from the JSON files.

    Keeps instances with ``visib_fract >= min_visib_fract`` and, where scene_gt_info.json
    gives pixel counts, at least ``min_pixels`` visible pixels and valid-depth pixels; images
    are read only in :meth:`load`.  The index is held in flat numpy arrays (cheap to fork).
    """

    def __init__(self, root: Path, split: str, min_visib_fract: float = 0.1, min_pixels: int = 0,
                 obj_ids=None):
        self.root, self.split = Path(root), split
        wanted = None if obj_ids is None else {int(i) for i in obj_ids}
        refs, poses, Ks, scales = [], [], [], []
        for scene_id in bop.list_scenes(self.root, split):
            scene = bop.load_scene(self.root, split, scene_id)
            has_info = (scene["dir"] / "scene_gt_info.json").is_file()
            for im_id in sorted(scene["gt"]):
                cam = scene["camera"].get(im_id)
                if cam is None:
                    raise bop.BOPFormatError(f"image {im_id} has no camera in "
                                             f"{scene['dir'] / 'scene_camera.json'}")
                for gt_id, a in enumerate(scene["gt"][im_id]):
                    if wanted is not None and a.obj_id not in wanted:
                        continue
                    if a.visib_fract < min_visib_fract:
                        continue
                    if has_info and (a.bbox_visib[2] <= 0 or a.px_count_visib < min_pixels
                                     or a.px_count_valid < min_pixels):
                        continue
                    refs.append((scene_id, im_id, gt_id, a.obj_id))
                    poses.append(a.T_cam_model)
                    Ks.append(cam["K"])
                    scales.append(cam["depth_scale"])
        if not refs:
            raise DataError(f"no annotated object with visib_fract >= {min_visib_fract}"
                            + ("" if wanted is None else f" among objects {sorted(wanted)}")
                            + f" in {self.root / split}")
        self.refs = np.asarray(refs, np.int64).reshape(-1, 4)   # scene_id, im_id, gt_id, obj_id
        self.T_cam_model = np.asarray(poses, np.float64)
        self.K = np.asarray(Ks, np.float64)
        self.depth_scale = np.asarray(scales, np.float64)

    def __len__(self) -> int:
        return len(self.refs)

    def obj_id(self, i: int) -> int:
        return int(self.refs[i, 3])

    def load(self, i: int, images: tuple[np.ndarray, np.ndarray] | None = None
             ) -> AnnotatedFrame:
        """Sample ``i``; ``images``: its frame's (rgb, depth), already decoded (only the
        mask is read then)."""
        scene_id, im_id, gt_id, obj_id = (int(v) for v in self.refs[i])
        sdir = bop.scene_dir(self.root, self.split, scene_id)
        if images is None:
            images = (bop.load_rgb(bop.image_path(sdir, "rgb", im_id)),
                      bop.load_depth(bop.image_path(sdir, "depth", im_id), self.depth_scale[i]))
        return AnnotatedFrame(
            rgb=images[0], depth=images[1],
            mask=bop.load_mask(bop.image_path(sdir, "mask_visib", im_id, gt_id)),
            K=self.K[i], T_cam_model=self.T_cam_model[i], obj_id=obj_id,
            frame=(scene_id, im_id, gt_id))


# --------------------------------------------------------------------------- datasets
class PoseDataset(Dataset):
    """Fixed-size tensor samples for REDE from any frame source (see the module docstring).

    Item keys: ``rgb`` (3, S, S) float32, ``points`` (N, 3) float32 camera metres, ``choose``
    (N,) int64, ``R`` (3, 3), ``t`` (3,) float32 (camera from model), ``model_points``
    (M, 3), ``keypoints`` (K, 3) float32 model frame, ``obj_id``, ``obj_index`` int64,
    ``symmetric`` bool, ``diameter`` float32, ``frame`` (3,) int64 (scene_id, im_id, gt_id),
    ``K`` (3, 3) float32, ``box`` (4,) int64, ``depth_roi`` (S, S) float32, ``depth_box``
    (4,) int64, ``n_valid`` int64.  The offset targets are not an item key: training takes
    them from the batch (:func:`rede.loss.keypoint_offsets`).

    An item whose sample is unusable (too few valid points after masking / augmentation) is
    redrawn, then replaced by a random other item (deterministically); :class:`DataError`
    only when ``MAX_HOPS`` replacements in a row fail too.
    """

    def __init__(self, source: FrameSource, objects: ObjectTable, cfg: DataConfig | None = None,
                 train: bool = False, seed: int = 0, name: str = "data set"):
        self.source, self.objects = source, objects
        self.cfg = cfg or DataConfig()
        self.train, self.seed, self.name = bool(train), int(seed), name
        # in shared memory, so that persistent data-loader workers see set_epoch
        self._epoch = torch.zeros(1, dtype=torch.int64).share_memory_()
        self.crops = None
        self._per_object: dict[int, dict] = {}
        missing = sorted({source.obj_id(i) for i in range(len(source))} - set(objects))
        if missing:
            raise DataError(f"{name}: objects {missing} have no model")

    @property
    def epoch(self) -> int:
        return self._epoch.item()

    def set_epoch(self, epoch: int) -> None:
        self._epoch[0] = int(epoch)

    def use_crop_cache(self, crops) -> None:
        """Draw samples from ``crops`` (a :class:`rede.crop_cache.CropCache` of this data
        set's source, same order) instead of decoding frames: training with ground-truth
        masks only (:func:`sample_cached_crop`)."""
        if crops is not None and len(crops) != len(self):
            raise DataError(f"{self.name}: the crop cache holds {len(crops)} samples, the "
                            f"data set {len(self)}")
        if crops is not None and self.cfg.mask_source != "gt":
            raise ConfigError("the crop cache holds ground-truth masks: it cannot train with "
                              f"mask_source {self.cfg.mask_source!r}")
        self.crops = crops

    def __len__(self) -> int:
        return len(self.source)

    def _rng(self, *keys: int) -> np.random.Generator:
        return np.random.default_rng(np.random.SeedSequence([self.seed, self.epoch, *keys]))

    def __getitem__(self, index: int) -> dict:
        index = int(index)
        if not 0 <= index < len(self):
            raise IndexError(index)
        j = index
        for hop in range(MAX_HOPS):
            if self.crops is not None:
                crop = self.crops[j]
                make = lambda rng: self.make_cached_item(crop, rng)   # noqa: E731
            else:
                frame = self.source.load(j)
                make = lambda rng: self.make_item(frame, rng)         # noqa: E731
            for attempt in range(ATTEMPTS_PER_ITEM):
                item = make(self._rng(index, hop, attempt))
                if item is not None:
                    return item
            j = int(self._rng(index, hop, ATTEMPTS_PER_ITEM).integers(len(self)))
        raise DataError(f"{self.name}: no usable sample after {MAX_HOPS} tries from index "
                        f"{index} (too few masked pixels with valid depth)")

    def make_item(self, frame: AnnotatedFrame, rng: np.random.Generator) -> dict | None:
        """The tensor sample of one annotated frame, or None when it is unusable."""
        cfg = self.cfg
        mask = degrade_mask(frame.mask, rng, cfg.mask_noise) if cfg.mask_source == "noisy" \
            else frame.mask
        aug = cfg.augmentation if (self.train and cfg.augment) else None
        s = crop_and_sample(frame.rgb, frame.depth, mask, frame.K, cfg, rng, aug)
        if s is None:
            return None
        return self._item(s, frame.obj_id, frame.T_cam_model, frame.K, frame.frame)

    def make_cached_item(self, crop, rng: np.random.Generator) -> dict | None:
        """The tensor sample of a :class:`rede.crop_cache.CachedCrop`, or None (no
        ``depth_roi`` / ``depth_box``: those serve multi-start verification, not training)."""
        aug = self.cfg.augmentation if (self.train and self.cfg.augment) else None
        s = sample_cached_crop(crop, self.cfg, rng, aug)
        if s is None:
            return None
        return self._item(s, crop.obj_id, crop.T_cam_model, crop.K, crop.frame)

    def _object_tensors(self, obj_id: int) -> dict:
        """The item tensors that depend on the object alone, made once per object (and per
        process): each item gets its own copies, cheaper than converting the arrays anew."""
        tensors = self._per_object.get(obj_id)
        if tensors is None:
            obj = self.objects[obj_id]
            tensors = self._per_object[obj_id] = {
                "model_points": torch.tensor(obj.model_points),
                "keypoints": torch.tensor(obj.keypoints),
                "obj_id": torch.tensor(obj_id, dtype=torch.int64),
                "obj_index": torch.tensor(self.objects.index_of(obj_id), dtype=torch.int64),
                "symmetric": torch.tensor(obj.symmetric),
                "diameter": torch.tensor(obj.diameter, dtype=torch.float32)}
        return {k: v.clone() for k, v in tensors.items()}

    def _item(self, s: dict, obj_id: int, T_cam_model: np.ndarray, K: np.ndarray,
              frame: tuple) -> dict:
        T = np.asarray(T_cam_model, np.float32)     # R and t below are copies of its slices
        return {
            "rgb": torch.from_numpy(s["rgb"]),
            "points": torch.from_numpy(s["points"]),
            "choose": torch.from_numpy(s["choose"]),
            "R": torch.from_numpy(np.ascontiguousarray(T[:3, :3])),
            "t": torch.from_numpy(np.ascontiguousarray(T[:3, 3])),
            **self._object_tensors(obj_id),
            "frame": torch.from_numpy(np.array(frame, np.int64)),
            "K": torch.from_numpy(np.array(K, np.float32)),
            "box": torch.from_numpy(s["box"]),
            "n_valid": torch.from_numpy(np.array(s["n_valid"], np.int64)),
            **{k: torch.from_numpy(s[k]) for k in ("depth_roi", "depth_box", "verify_points",
                                                  "verify_colours") if k in s},
        }


class BOPPoseDataset(PoseDataset):
    """:class:`PoseDataset` over split ``split`` of the BOP data set at ``root``.

    ``obj_index`` counts the objects of ``cfg.obj_ids`` (default: all of models_info.json)
    in id order, so train and test sets of one data set agree on it.
    """

    def __init__(self, root: Path, split: str, cfg: DataConfig | None = None, train: bool = False,
                 seed: int = 0):
        cfg = cfg or DataConfig()
        source = BOPFrameSource(root, split, cfg.min_visib_fract, cfg.min_valid_points, cfg.obj_ids)
        objects = load_object_table(root, cfg.obj_ids, cfg.n_model_points, cfg.n_fps_keypoints)
        super().__init__(source, objects, cfg, train, seed, name=str(Path(root) / split))


def worker_init_fn(worker_id: int) -> None:
    """For ``DataLoader(worker_init_fn=...)``: one OpenCV thread per worker process."""
    cv2.setNumThreads(1)
