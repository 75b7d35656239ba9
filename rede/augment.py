"""Training augmentations of an RGB-D object crop (numpy / OpenCV, explicit RNG).

Three stages, in the order :func:`rede.data.crop_and_sample` applies them:

- :func:`augment_roi` on the native-resolution region around the object, before points are
  sampled: pasted occluders (random textured polygons that hide part of the object: they
  paint the RGB, remove their pixels from the mask and put their own depth, or none, there);
- :func:`add_depth_noise`: Gaussian noise on the valid depths of the sampled pixels;
- :func:`augment_photometric` on the resized colour crop: colour jitter (brightness,
  contrast, saturation, hue) and Gaussian RGB noise.

Every function takes an explicit ``np.random.Generator`` and returns new arrays.
"""
from __future__ import annotations

import functools
from dataclasses import dataclass, field

import cv2
import numpy as np

from rede.core.config import ConfigError

_GRAY = np.array([0.299, 0.587, 0.114], np.float32)


@dataclass
class AugmentConfig:
    brightness: float = field(default=0.2, metadata={"help": "brightness factor in [1-b, 1+b]"})
    contrast: float = field(default=0.2, metadata={"help": "contrast factor in [1-c, 1+c]"})
    saturation: float = field(default=0.2, metadata={"help": "saturation factor in [1-s, 1+s]"})
    hue: float = field(default=0.03, metadata={"help": "hue shift in [-h, h] of the colour circle"})
    rgb_noise_std: float = field(default=3.0, metadata={"help": "RGB Gaussian noise, 0-255 levels"})
    depth_noise_std: float = field(default=0.001, metadata={
        "help": "depth Gaussian noise on valid pixels, metres"})
    occluder_prob: float = field(default=0.3, metadata={"help": "probability of pasting occluders"})
    max_occluders: int = field(default=2, metadata={"help": "largest number of occluders"})
    occluder_size: tuple[float, float] = field(default=(0.15, 0.45), metadata={
        "help": "occluder radius range, as a fraction of the crop's side"})
    occluder_max_cover: float = field(default=0.5, metadata={
        "help": "occluders together hide at most this fraction of the object's mask"})
    occluder_depth_offset: tuple[float, float] = field(default=(0.01, 0.1), metadata={
        "help": "how far in front of the object an occluder lies, metres"})
    occluder_invalid_prob: float = field(default=0.25, metadata={
        "help": "probability that an occluder has no depth (a sensor hole)"})

    def __post_init__(self):
        for name in ("brightness", "contrast", "saturation"):
            if not 0.0 <= getattr(self, name) < 1.0:
                raise ConfigError(f"augment {name} must be in [0, 1), got {getattr(self, name)}")
        if not 0.0 <= self.hue <= 0.5:
            raise ConfigError(f"augment hue must be in [0, 0.5], got {self.hue}")
        for name in ("occluder_prob", "occluder_max_cover", "occluder_invalid_prob"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ConfigError(f"augment {name} must be in [0, 1], got {getattr(self, name)}")
        if self.rgb_noise_std < 0 or self.depth_noise_std < 0 or self.max_occluders < 0:
            raise ConfigError("augment noise levels and max_occluders must be >= 0")
        for name in ("occluder_size", "occluder_depth_offset"):
            lo, hi = getattr(self, name)
            if not 0.0 <= lo <= hi:
                raise ConfigError(f"augment {name} must be an increasing pair, got {(lo, hi)}")


# --------------------------------------------------------------------------- photometric
def color_jitter(rgb: np.ndarray, rng: np.random.Generator, cfg: AugmentConfig) -> np.ndarray:
    """(H, W, 3) uint8 RGB -> (H, W, 3) uint8, with random brightness, contrast, saturation, hue.

    Brightness ``x * b``, contrast ``(x - m) * c + m`` (``m`` the mean grey level) and
    saturation ``g + (x - g) * s`` (``g`` the pixel's grey level) are applied in that order,
    folded into one affine colour transform (``cv2.transform``, saturating); then the hue is
    rotated in HSV.
    """
    b = rng.uniform(1 - cfg.brightness, 1 + cfg.brightness)
    c = rng.uniform(1 - cfg.contrast, 1 + cfg.contrast)
    s = rng.uniform(1 - cfg.saturation, 1 + cfg.saturation)
    img = np.ascontiguousarray(rgb, np.uint8)
    mean_gray = float(np.dot(cv2.mean(img)[:3], _GRAY))
    sat = s * np.eye(3) + (1 - s) * np.outer(np.ones(3), _GRAY)   # sat @ (1, 1, 1) = (1, 1, 1)
    affine = np.concatenate([c * b * sat, np.full((3, 1), (1 - c) * b * mean_gray)], 1)
    out = cv2.transform(img, affine)
    if cfg.hue > 0:
        shift = int(round(rng.uniform(-cfg.hue, cfg.hue) * 180))  # OpenCV hue: 0..179
        if shift:
            hsv = cv2.LUT(cv2.cvtColor(out, cv2.COLOR_RGB2HSV), _hue_shift_table(shift % 180))
            out = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)
    return out


@functools.lru_cache(maxsize=180)
def _hue_shift_table(shift: int) -> np.ndarray:
    """(1, 256, 3) uint8 ``cv2.LUT`` table of an 8-bit HSV image: hue ``h -> (h + shift) %
    180`` (OpenCV's hue runs over 0..179), saturation and value unchanged."""
    table = np.tile(np.arange(256, dtype=np.uint8)[:, None], (1, 3))
    table[:180, 0] = (np.arange(180) + shift) % 180
    return table.reshape(1, 256, 3)


@functools.lru_cache(maxsize=1)
def _normal_quantiles() -> np.ndarray:
    """(2^16,) float32: the standard normal's quantiles at ``(i + 0.5) / 2^16``."""
    from scipy.special import ndtri

    return ndtri((np.arange(1 << 16) + 0.5) / (1 << 16)).astype(np.float32)


def standard_normal_u16(rng: np.random.Generator, shape) -> np.ndarray:
    """``shape`` float32 draws of a standard normal by inverse transform sampling: the
    quantiles of 2^16 equal-probability bins (``ndtri((i + 0.5) / 2^16)``), indexed by
    uniform 16-bit integers, four from each raw 64-bit draw of ``rng``'s bit generator.

    Several times faster than ``Generator.standard_normal``, whose draws were a large part
    of a training crop's CPU time (docs/learning.md, "The step's CPU cut further").  The
    distribution is truncated at +-4.3 sigma and quantised to 2^16 levels, far below one
    grey level at any noise level that keeps an image readable."""
    return _normal_quantiles().take(_uniform_u16(rng, int(np.prod(shape)))).reshape(shape)


def _uniform_u16(rng: np.random.Generator, n: int) -> np.ndarray:
    """(n,) uniform uint16 draws, four from each raw 64-bit draw of ``rng``'s bit generator
    (the indices of :func:`standard_normal_u16` and :func:`add_rgb_noise`)."""
    return rng.bit_generator.random_raw((n + 3) // 4).view(np.uint16)[:n]


@functools.lru_cache(maxsize=8)
def _rounded_noise(std: float) -> np.ndarray:
    """(2^16,) ``round(std * q)`` for the quantiles ``q`` of :func:`standard_normal_u16`:
    the noise in grey levels, as uint8 biased by +128 where it fits (std up to about 29),
    else int16."""
    table = np.round(_normal_quantiles() * np.float32(std)).astype(np.int16)
    if table.min() >= -128 and table.max() <= 127:
        return (table + 128).astype(np.uint8)
    return table


def add_rgb_noise(rgb: np.ndarray, rng: np.random.Generator, std: float) -> np.ndarray:
    """(H, W, 3) uint8 + N(0, std^2) per channel (:func:`standard_normal_u16`), clipped and
    rounded -> (H, W, 3) uint8.

    ``x`` is whole, so ``round(clip(x + n)) = clip(x + round(n))``: the noise is looked up
    already rounded (:func:`_rounded_noise`, indexed by the same 16-bit draws) and added in
    one saturating OpenCV pass."""
    if std <= 0:
        return np.array(rgb, np.uint8, copy=True)
    rgb = np.ascontiguousarray(rgb, np.uint8)
    noise = _rounded_noise(float(std)).take(_uniform_u16(rng, rgb.size)).reshape(rgb.shape)
    if noise.dtype == np.uint8:                  # x + (n + 128) - 128, saturated once
        return cv2.addWeighted(rgb, 1.0, noise, 1.0, -128.0, dtype=cv2.CV_8U)
    noisy = np.add(rgb, noise, dtype=np.int16)
    return np.clip(noisy, 0, 255, out=noisy).astype(np.uint8)


def augment_photometric(rgb: np.ndarray, rng: np.random.Generator, cfg: AugmentConfig) -> np.ndarray:
    """Colour jitter then RGB noise: (H, W, 3) uint8 -> (H, W, 3) uint8."""
    return add_rgb_noise(color_jitter(rgb, rng, cfg), rng, cfg.rgb_noise_std)


# --------------------------------------------------------------------------- geometric
def valid_depth(depth: np.ndarray) -> np.ndarray:
    """(H, W) bool: finite and positive depth."""
    d = np.asarray(depth)
    return np.isfinite(d) & (d > 0)


def add_depth_noise(depth: np.ndarray, rng: np.random.Generator, std: float) -> np.ndarray:
    """(H, W) float32 metres + N(0, std^2) on valid pixels only (missing stays 0 / NaN)."""
    out = np.array(depth, np.float32, copy=True)
    if std <= 0:
        return out
    valid = valid_depth(out)
    out[valid] += rng.standard_normal(int(valid.sum()), np.float32) * np.float32(std)
    out[valid & (out <= 0)] = 0.0
    return out


def random_texture(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    """(h, w, 3) uint8: a noisy solid colour, two-colour stripes, or smooth colour noise."""
    kind = int(rng.integers(3))
    if kind == 0:
        base = rng.uniform(0, 255, 3).astype(np.float32)
        tex = base + standard_normal_u16(rng, (h, w, 3)) * np.float32(rng.uniform(0, 20))
    elif kind == 1:            # the band index of each pixel picks one of the two colours
        colours = rng.uniform(0, 255, (2, 3)).astype(np.float32).astype(np.uint8)
        theta, period = rng.uniform(0, np.pi), rng.uniform(3, 12)
        along = (np.arange(w, dtype=np.float32) * np.cos(theta))[None] \
            + (np.arange(h, dtype=np.float32) * np.sin(theta))[:, None]     # (h, w)
        return colours.take(np.floor(along * (1.0 / period)).astype(np.intp) & 1, axis=0)
    else:
        g = int(rng.integers(2, 7))
        low = rng.uniform(0, 255, (g, g, 3)).astype(np.float32)
        tex = cv2.resize(low, (w, h), interpolation=cv2.INTER_LINEAR)
    return np.clip(tex, 0, 255).astype(np.uint8)


def paste_occluders(rgb: np.ndarray, depth: np.ndarray, mask: np.ndarray,
                    rng: np.random.Generator, cfg: AugmentConfig
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Paste 1..``max_occluders`` random textured polygons over the object.

    rgb (H, W, 3) uint8, depth (H, W) float32 metres, mask (H, W) bool -> new arrays of the
    same shapes.  Each occluder overlaps the mask (its centre is a mask pixel); its pixels
    leave the mask, and get either no depth (probability ``occluder_invalid_prob``) or a
    slanted plane ``occluder_depth_offset`` in front of the nearest object point it covers
    (and at least half that offset in front of every one).  An
    occluder that would bring the hidden part of the mask over ``occluder_max_cover`` is
    not pasted.
    """
    rgb, depth, mask0 = rgb.copy(), np.array(depth, np.float32, copy=True), np.asarray(mask, bool)
    mask = mask0.copy()
    ys, xs = np.nonzero(mask)
    if len(xs) == 0 or cfg.max_occluders == 0:
        return rgb, depth, mask
    H, W = mask.shape
    obj_z = depth[ys, xs]
    obj_z = obj_z[valid_depth(obj_z)]
    budget = int(cfg.occluder_max_cover * len(xs))
    for _ in range(int(rng.integers(1, cfg.max_occluders + 1))):
        i = int(rng.integers(len(xs)))
        radius = rng.uniform(*cfg.occluder_size) * max(H, W)
        nv = int(rng.integers(3, 9))
        ang = np.sort(rng.uniform(0, 2 * np.pi, nv))
        rad = radius * rng.uniform(0.4, 1.0, nv)
        poly = np.stack([xs[i] + rad * np.cos(ang), ys[i] + rad * np.sin(ang)], 1)
        occ8 = np.zeros((H, W), np.uint8)
        cv2.fillPoly(occ8, [np.round(poly).astype(np.int32)], 1)
        bx, by, bw, bh = cv2.boundingRect(occ8)
        if bw == 0:
            continue
        box = (slice(by, by + bh), slice(bx, bx + bw))
        o = occ8[box].view(bool)
        hidden = int(np.count_nonzero(o & mask[box]))
        if hidden > budget:
            continue
        budget -= hidden
        # (masked copies of whole boxes: cheaper than boolean indexing at these sizes)
        np.copyto(rgb[box], random_texture(rng, bh, bw), where=o[..., None])
        mask[box] &= ~o
        d = depth[box]
        if len(obj_z) == 0 or rng.random() < cfg.occluder_invalid_prob:
            np.copyto(d, 0.0, where=o)
            continue
        # a slanted plane in front of every object point it covers (by at least offset / 2)
        under = np.min(d, where=o & mask0[box] & valid_depth(d), initial=np.inf)
        offset = rng.uniform(*cfg.occluder_depth_offset)
        z0 = (under if np.isfinite(under) else obj_z.min()) - offset
        gu, gv = rng.uniform(-0.5, 0.5, 2) * offset / max(bw, bh)
        z = (z0 + gu * (np.arange(bw) - bw / 2))[None] + gv * (np.arange(bh) - bh / 2)[:, None]
        np.copyto(d, np.where(z > 0.01, z, 0.0).astype(np.float32), where=o)
    return rgb, depth, mask


def augment_roi(rgb: np.ndarray, depth: np.ndarray, mask: np.ndarray, rng: np.random.Generator,
                cfg: AugmentConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Occluders with probability ``occluder_prob`` (shapes as in :func:`paste_occluders`).

    Depth noise is not added here: :func:`rede.data.crop_and_sample` adds it to the sampled
    points' depths only (:func:`add_depth_noise` per pixel would cost as much as the rest).
    """
    if cfg.max_occluders > 0 and cfg.occluder_prob > 0 and rng.random() < cfg.occluder_prob:
        return paste_occluders(rgb, depth, mask, rng, cfg)
    return rgb, depth, mask
