"""Segmentation-mask degradation, for the paper's noisy-mask ablation.

A real segmenter's mask is too small or too large at the border, slightly misplaced, and has
holes.  :func:`degrade_mask` imitates that with a random erosion *or* dilation, a random shift
and elliptic cut-outs, each sized relative to the mask's bounding box, and keeps at least
``min_keep_fract`` of the true mask (retrying, then falling back to the input), so that a
non-empty mask never becomes empty unless ``drop_prob`` forces it (a detector miss).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from rede.core.config import ConfigError


@dataclass
class MaskNoiseConfig:
    erode_prob: float = field(default=0.35, metadata={"help": "probability of an erosion"})
    dilate_prob: float = field(default=0.35, metadata={
        "help": "probability of a dilation (instead of an erosion; erode + dilate <= 1)"})
    morph_fract: float = field(default=0.08, metadata={
        "help": "largest erosion/dilation radius, as a fraction of the mask box's shorter side"})
    morph_max_px: int = field(default=8, metadata={"help": "cap on the erosion/dilation radius (px)"})
    shift_prob: float = field(default=0.5, metadata={"help": "probability of a random shift"})
    shift_fract: float = field(default=0.08, metadata={
        "help": "largest shift, as a fraction of the mask box's width / height"})
    blob_prob: float = field(default=0.5, metadata={"help": "probability of elliptic cut-outs"})
    max_blobs: int = field(default=3, metadata={"help": "largest number of cut-outs"})
    blob_radius: tuple[float, float] = field(default=(0.05, 0.2), metadata={
        "help": "cut-out radius range, as a fraction of the mask box's longer side"})
    min_keep_fract: float = field(default=0.6, metadata={
        "help": "a degraded mask keeps at least this fraction of the true mask's pixels"})
    max_tries: int = field(default=5, metadata={
        "help": "draws tried before falling back to the undegraded mask"})
    drop_prob: float = field(default=0.0, metadata={
        "help": "probability of returning an empty mask (a detector miss)"})

    def __post_init__(self):
        for name in ("erode_prob", "dilate_prob", "shift_prob", "blob_prob", "min_keep_fract",
                     "drop_prob"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise ConfigError(f"mask noise {name} must be in [0, 1], got {v}")
        if self.erode_prob + self.dilate_prob > 1.0 + 1e-9:
            raise ConfigError(f"mask noise erode_prob + dilate_prob must be <= 1, got "
                              f"{self.erode_prob} + {self.dilate_prob}")
        lo, hi = self.blob_radius
        if not 0.0 <= lo <= hi:
            raise ConfigError(f"mask noise blob_radius must be an increasing pair, got {self.blob_radius}")
        if self.max_tries < 1 or self.max_blobs < 0 or self.morph_max_px < 0:
            raise ConfigError("mask noise max_tries must be >= 1, max_blobs and morph_max_px >= 0")


def degrade_mask(mask: np.ndarray, rng: np.random.Generator,
                 cfg: MaskNoiseConfig | None = None) -> np.ndarray:
    """A noisy copy of ``mask`` (H, W) bool -> (H, W) bool.

    Empty input gives an empty output; a non-empty input gives a non-empty output keeping at
    least ``cfg.min_keep_fract`` of its pixels, unless ``cfg.drop_prob`` forces an empty one.
    Works on the mask's bounding box (plus a margin), so its cost does not grow with the image.
    """
    cfg = cfg or MaskNoiseConfig()
    mask = np.ascontiguousarray(mask, bool)
    if mask.ndim != 2:
        raise ValueError(f"degrade_mask wants an (H, W) mask, got {mask.shape}")
    m8 = mask.view(np.uint8)
    x, y, w, h = cv2.boundingRect(m8)
    if w == 0 or h == 0:
        return mask.copy()
    if cfg.drop_prob > 0 and rng.random() < cfg.drop_prob:
        return np.zeros_like(mask)
    max_r = _morph_radius_cap(w, h, cfg)
    margin = int(math.ceil(cfg.shift_fract * max(w, h))) + max_r + 2
    H, W = mask.shape
    ys = slice(max(0, y - margin), min(H, y + h + margin))
    xs = slice(max(0, x - margin), min(W, x + w + margin))
    sub = m8[ys, xs]
    n0 = int(cv2.countNonZero(sub))
    out = sub
    for _ in range(cfg.max_tries):
        cand = _degrade_once(sub, rng, cfg, w, h, max_r)
        if cv2.countNonZero(cand & sub) >= cfg.min_keep_fract * n0 and cv2.countNonZero(cand):
            out = cand
            break
    full = np.zeros_like(mask)
    full[ys, xs] = out.astype(bool)
    return full


def _morph_radius_cap(w: int, h: int, cfg: MaskNoiseConfig) -> int:
    return int(min(cfg.morph_max_px, max(1, round(cfg.morph_fract * min(w, h)))))


def _degrade_once(sub: np.ndarray, rng: np.random.Generator, cfg: MaskNoiseConfig,
                  w: int, h: int, max_r: int) -> np.ndarray:
    """One random degradation of ``sub`` (h', w') uint8 {0, 1} -> same shape uint8 {0, 1}."""
    out = sub.copy()
    r = rng.random()
    if max_r > 0 and r < cfg.erode_prob + cfg.dilate_prob:
        rad = int(rng.integers(1, max_r + 1))
        kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * rad + 1, 2 * rad + 1))
        op = cv2.erode if r < cfg.erode_prob else cv2.dilate
        out = op(out, kernel)
    if rng.random() < cfg.shift_prob:
        sx, sy = int(round(cfg.shift_fract * w)), int(round(cfg.shift_fract * h))
        out = shift_mask(out, int(rng.integers(-sx, sx + 1)), int(rng.integers(-sy, sy + 1)))
    if cfg.max_blobs > 0 and rng.random() < cfg.blob_prob:
        ys, xs = np.nonzero(out)
        size = max(w, h)
        for _ in range(int(rng.integers(1, cfg.max_blobs + 1))):
            if len(xs) == 0:
                break
            i = int(rng.integers(len(xs)))
            axes = tuple(max(1, int(round(a * size))) for a in rng.uniform(*cfg.blob_radius, 2))
            cv2.ellipse(out, (int(xs[i]), int(ys[i])), axes, float(rng.uniform(0, 180)), 0, 360,
                        0, thickness=-1)
    return out


def shift_mask(mask: np.ndarray, dx: int, dy: int) -> np.ndarray:
    """``mask`` (H, W) moved by ``dx`` columns and ``dy`` rows, zero-filled (no wrap-around)."""
    out = np.zeros_like(mask)
    H, W = mask.shape
    if abs(dx) >= W or abs(dy) >= H:
        return out
    out[max(0, dy):H + min(0, dy), max(0, dx):W + min(0, dx)] = \
        mask[max(0, -dy):H - max(0, dy), max(0, -dx):W - max(0, dx)]
    return out
