"""Per-object crops decoded once, for training (``TrainConfig.crop_cache``).

Without it every training sample decodes its frame's 640x480 JPEG, depth PNG and mask PNG,
once per object and per epoch, which dominates a training step on the CPU.  The cache
stores, per sample of a frame source, the square crop box of :func:`rede.data.square_box`
(from the ground-truth visible mask, as :func:`rede.data.crop_and_sample` computes it)
resampled once to ``side x side`` pixels:

- ``rgb (n, side, side, 3) uint8``: the colour crop, resized as ``crop_and_sample`` resizes it;
- ``depth (n, side, side) uint16``: depth in 0.1 mm units (0 = missing) at the original
  pixel that each cache pixel's centre falls in (nearest neighbour), so that points
  back-projected from it (:func:`rede.data.sample_cached_crop`) are the frame's own pixels;
- ``mask (n, side, side) bool``: the visible mask at the same pixels;
- ``box (n, 4)``, ``K (n, 3, 3)``, ``T (n, 4, 4)``, ``obj_id (n,)``, ``frame (n, 3)``.

Augmentation (occluders, depth noise, colour jitter) is applied to the cached crop at each
draw, so an epoch still sees new samples.  When ``side`` equals the network's crop size the
colour crop is the one ``crop_and_sample`` makes; the sampled points differ from it only in
that, for an object larger than ``side`` pixels, they are drawn from a ``side x side`` grid
of its pixels instead of from all of them.

Storage: numpy ``.npy`` files under one folder (memory-mapped on reading, so data-loader
workers share the pages), about 55 KB per sample at ``side`` 96; the folder is written under
a temporary name and renamed when complete, and its name holds a hash of the samples' list
and the crop settings, so a changed data set or setting builds a new cache.
"""
from __future__ import annotations

import copy
import hashlib
import json
import logging
import os
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np

log = logging.getLogger(__name__)

#: Depth units of the cache: 0.1 mm (uint16 holds up to 6.5 m).
DEPTH_UNIT = 1e-4
ARRAYS = ("rgb", "depth", "mask", "box", "K", "T", "obj_id", "frame")
VERSION = 1


@dataclass
class CachedCrop:
    """One cached sample (see the module docstring for the arrays' meaning)."""
    rgb: np.ndarray        # (side, side, 3) uint8
    depth: np.ndarray      # (side, side) float32 metres, 0 = missing
    mask: np.ndarray       # (side, side) bool
    box: np.ndarray        # (4,) int64 [x0, y0, x1, y1] in the frame
    K: np.ndarray          # (3, 3)
    T_cam_model: np.ndarray  # (4, 4)
    obj_id: int
    frame: tuple[int, int, int]


def source_pixels(box: np.ndarray, side: int) -> tuple[np.ndarray, np.ndarray]:
    """The frame pixel (column, row) under each cache pixel's centre: box (4,) -> (u (side,),
    v (side,)) int64, frame coordinates (may lie outside the frame where the box does)."""
    x0, y0, x1, _ = (int(b) for b in box)
    step = (x1 - x0) / side
    offs = np.floor((np.arange(side) + 0.5) * step).astype(np.int64)
    return x0 + offs, y0 + offs


def _take(image: np.ndarray, u: np.ndarray, v: np.ndarray, fill) -> np.ndarray:
    """image[v][:, u] for (side,) index vectors that may leave the image -> (side, side, ...)."""
    H, W = image.shape[:2]
    inside = (v[:, None] >= 0) & (v[:, None] < H) & (u[None] >= 0) & (u[None] < W)
    out = image[np.clip(v, 0, H - 1)][:, np.clip(u, 0, W - 1)]     # fancy indexing: a copy
    out[~inside] = fill
    return out


def crop_record(rgb: np.ndarray, depth: np.ndarray, mask: np.ndarray, box: np.ndarray,
                side: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The cache arrays of one object: rgb (H, W, 3) uint8, depth (H, W) metres, mask (H, W)
    bool, box (4,) -> (rgb (side, side, 3) uint8, depth (side, side) uint16, mask (side, side)
    bool)."""
    from rede.data import extract_roi, resize_colour

    crop = resize_colour(extract_roi(rgb, box), side)
    u, v = source_pixels(box, side)
    d = _take(np.asarray(depth, np.float32), u, v, 0.0)
    d = np.where(np.isfinite(d) & (d > 0), d, 0.0)
    d16 = np.clip(np.round(d / DEPTH_UNIT), 0, 65535).astype(np.uint16)
    m = _take(np.asarray(mask, bool), u, v, False)
    return crop, d16, m


def cache_key(source, side: int, crop_scale: float, crop_margin: int) -> str:
    """A hash of the samples' list (their refs, and their poses where the source has them),
    the data set's folder (resolved: ``data/x`` and ``/abs/data/x`` share one cache) and the
    crop settings."""
    h = hashlib.sha256()
    root = getattr(source, "root", "")
    h.update(json.dumps([VERSION, int(side), float(crop_scale), int(crop_margin),
                         str(Path(root).resolve()) if str(root) else "",
                         str(getattr(source, "split", ""))]).encode())
    h.update(np.ascontiguousarray(source.refs, np.int64).tobytes())
    poses = getattr(source, "T_cam_model", None)       # BOPFrameSource has them
    if poses is not None:
        h.update(np.ascontiguousarray(poses, np.float64).tobytes())
    return h.hexdigest()[:16]


def _frames(source) -> list[list[int]]:
    """Indices of ``source`` grouped by frame (scene_id, im_id), in order."""
    refs = np.asarray(source.refs)
    groups: dict[tuple[int, int], list[int]] = {}
    for i, (s, im) in enumerate(refs[:, :2].tolist()):
        groups.setdefault((s, im), []).append(i)
    return list(groups.values())


def _load_same_frame(source, i: int, frame):
    """Sample ``i`` of the frame already decoded as ``frame`` (only its mask is read when
    the source takes ``images=``, as :class:`rede.data.BOPFrameSource` does)."""
    try:
        return source.load(i, images=(frame.rgb, frame.depth))
    except TypeError:
        return source.load(i)


def _fill(args) -> int:
    """Worker: write the cache records of the frames ``groups`` into the open arrays."""
    folder, groups, side, crop_scale, crop_margin, source = args
    import cv2

    from rede.data import square_box

    cv2.setNumThreads(1)
    arrays = {k: np.load(folder / f"{k}.npy", mmap_mode="r+") for k in ARRAYS}
    done = 0
    for group in groups:
        frame = source.load(group[0])
        for i in group:
            f = frame if i == group[0] else _load_same_frame(source, i, frame)
            m = np.ascontiguousarray(f.mask, bool)
            x, y, w, h = cv2.boundingRect(m.view(np.uint8))
            box = square_box((x, y, max(w, 1), max(h, 1)), crop_scale, crop_margin)
            rgb, d16, mask = crop_record(f.rgb, f.depth, m, box, side)
            arrays["rgb"][i], arrays["depth"][i], arrays["mask"][i] = rgb, d16, mask
            arrays["box"][i] = box
            arrays["K"][i] = f.K
            arrays["T"][i] = f.T_cam_model
            arrays["obj_id"][i] = f.obj_id
            arrays["frame"][i] = f.frame
            done += 1
    for a in arrays.values():
        a.flush()
    return done


def default_cache_root() -> Path:
    """``$REDE_CACHE_DIR/crops`` (default ``~/.cache/rede-sim/crops``), the project's cache."""
    base = os.environ.get("REDE_CACHE_DIR")
    # sim.scene.objects.default_cache_dir says the same, but importing sim pulls in pybullet
    return (Path(base).expanduser() if base else Path.home() / ".cache" / "rede-sim") / "crops"


class CropCache:
    """The cached crops of a frame source (see the module docstring); ``cache[i]`` ->
    :class:`CachedCrop` of the source's sample ``i``."""

    def __init__(self, folder: Path):
        self.folder = Path(folder)
        meta = json.loads((self.folder / "meta.json").read_text())
        self.side, self.n = int(meta["side"]), int(meta["n"])
        self._arrays = None

    def _open(self) -> dict:
        if self._arrays is None:      # opened lazily: in each data-loader worker, not pickled
            # plain ndarray views of the (read-only) memory maps, which they keep open:
            # indexing a np.memmap runs Python code per access, a third of a crop's read
            self._arrays = {k: np.load(self.folder / f"{k}.npy", mmap_mode="r").view(np.ndarray)
                            for k in ARRAYS}
        return self._arrays

    def __getstate__(self):
        return {"folder": self.folder, "side": self.side, "n": self.n, "_arrays": None,
                "rows": self.rows}

    rows = None      # a view's rows of the whole cache (see :meth:`view`)

    def __len__(self) -> int:
        return self.n if self.rows is None else len(self.rows)

    def view(self, refs) -> "CropCache":
        """The crops of the samples ``refs`` ((n, >= 3) scene_id, im_id, gt_id rows, e.g. a
        :class:`rede.train.SceneSubset`'s), in that order: one cache of a whole split serves
        every subset of it (held-out scenes, objects, the first scenes)."""
        frames = self._open()["frame"]
        where = {tuple(r): i for i, r in enumerate(np.asarray(frames).tolist())}
        try:
            rows = np.array([where[tuple(r[:3])] for r in np.asarray(refs).tolist()], np.int64)
        except KeyError as e:
            raise KeyError(f"sample {e.args[0]} is not in the crop cache {self.folder}") from None
        out = copy.copy(self)
        out.rows = rows
        return out

    def __getitem__(self, i: int) -> CachedCrop:
        if self.rows is not None:
            i = int(self.rows[i])
        a = self._open()
        fr = a["frame"][i]
        return CachedCrop(a["rgb"][i],
                          np.multiply(a["depth"][i], np.float32(DEPTH_UNIT), dtype=np.float32),
                          a["mask"][i], np.array(a["box"][i], np.int64),
                          np.array(a["K"][i], np.float64), np.array(a["T"][i], np.float64),
                          int(a["obj_id"][i]), (int(fr[0]), int(fr[1]), int(fr[2])))


def build_crop_cache(source, cache_root: Path, side: int, crop_scale: float = 1.1,
                     crop_margin: int = 4, workers: int = 0, progress: bool = False
                     ) -> CropCache:
    """The :class:`CropCache` of ``source`` (a frame source with ``refs``, e.g.
    :class:`rede.data.BOPFrameSource`) under ``cache_root``, built once (each frame decoded
    once, ``workers`` processes) and reused while the samples and settings are the same."""
    from rede.core.logs import progress_bar

    key = cache_key(source, side, crop_scale, crop_margin)
    folder = Path(cache_root) / f"crops_{side}_{key}"
    if (folder / "meta.json").is_file():
        return CropCache(folder)
    n = len(source)
    tmp = folder.with_name(folder.name + f".tmp{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    shapes = {"rgb": ((n, side, side, 3), np.uint8), "depth": ((n, side, side), np.uint16),
              "mask": ((n, side, side), np.bool_), "box": ((n, 4), np.int64),
              "K": ((n, 3, 3), np.float64), "T": ((n, 4, 4), np.float64),
              "obj_id": ((n,), np.int64), "frame": ((n, 3), np.int64)}
    for k, (shape, dtype) in shapes.items():
        np.lib.format.open_memmap(tmp / f"{k}.npy", mode="w+", dtype=dtype, shape=shape).flush()
    groups = _frames(source)
    chunks = [groups[i:i + 16] for i in range(0, len(groups), 16)]
    jobs = [(tmp, c, side, crop_scale, crop_margin, source) for c in chunks]
    log.info("caching %d crops of %d frames at %d px into %s", n, len(groups), side, folder)
    with progress_bar(total=n, desc="crop cache", unit="crop", enabled=progress) as bar:
        if workers > 0:
            import multiprocessing as mp

            with mp.get_context("fork").Pool(workers) as pool:
                for done in pool.imap_unordered(_fill, jobs):
                    bar.update(done)
        else:
            for job in jobs:
                bar.update(_fill(job))
    (tmp / "meta.json").write_text(json.dumps({"version": VERSION, "side": side, "n": n,
                                               "crop_scale": crop_scale,
                                               "crop_margin": crop_margin}))
    try:
        os.replace(tmp, folder)
    except OSError:                   # another process finished the same cache first
        shutil.rmtree(tmp, ignore_errors=True)
    return CropCache(folder)
