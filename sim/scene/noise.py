"""A cheap time-of-flight depth-sensor model, in the spirit of BlenderProc's Kinect Azure noise.

Applied to a clean rendered depth map (metres, 0 = no measurement) after the masks are taken:

1. lateral jitter: every pixel reads the depth of a neighbour displaced by a rounded Gaussian
   offset of std ``lateral_std_px`` (ragged silhouettes);
2. axial noise: Gaussian with a standard deviation growing quadratically with depth,
   ``std(z) = axial_std_base + axial_std_quad * z**2``;
3. dropped pixels (set to 0): at depth discontinuities (a neighbour differs by more than
   ``edge_threshold`` + ``edge_threshold_rel * z``; the edge itself and, with a lower
   probability, a randomly dilated band around it), on dark surfaces (the drop probability
   ramps up as the RGB intensity falls below ``dark_threshold``), and in random small holes.

Zero stays zero.  Everything is vectorised (numpy / OpenCV); about 10 ms for 640x480.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache

import cv2
import numpy as np
from scipy.special import ndtri

from rede.core.errors import UserError


class NoiseConfigError(UserError):
    """A depth-noise configuration value is out of range; the message names it."""


@dataclass
class DepthNoiseConfig:
    enabled: bool = field(default=True, metadata={"help": "apply the depth-sensor model"})
    axial_std_base: float = field(default=0.0006, metadata={"help": "axial noise std at z=0, m"})
    axial_std_quad: float = field(default=0.0012,
                                  metadata={"help": "axial std growth, m per m^2 of depth"})
    lateral_std_px: float = field(default=0.5,
                                  metadata={"help": "std of the per-pixel lateral shift, px"})
    edge_threshold: float = field(default=0.01,
                                  metadata={"help": "neighbour depth jump marking an edge, m"})
    edge_threshold_rel: float = field(default=0.02,
                                      metadata={"help": "extra edge threshold per m of depth"})
    edge_drop_prob: float = field(default=0.9,
                                  metadata={"help": "drop probability on a depth edge"})
    edge_band_px: int = field(default=2,
                              metadata={"help": "max radius of the dilated band around edges"})
    edge_band_drop_prob: float = field(default=0.3,
                                       metadata={"help": "drop probability in that band"})
    dark_threshold: float = field(default=20.0,
                                  metadata={"help": "RGB intensity (0-255) below which pixels "
                                                    "start to drop out"})
    dark_drop_prob: float = field(default=0.9,
                                  metadata={"help": "drop probability at intensity 0"})
    hole_fraction: float = field(default=0.003,
                                 metadata={"help": "fraction of the image in random holes"})
    hole_size_px: float = field(default=6.0, metadata={"help": "typical hole diameter, px"})

    def __post_init__(self):
        for name in ("edge_drop_prob", "edge_band_drop_prob", "dark_drop_prob", "hole_fraction"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise NoiseConfigError(f"DepthNoiseConfig.{name} must lie in [0, 1], got "
                                       f"{getattr(self, name)}")
        for name in ("axial_std_base", "axial_std_quad", "lateral_std_px", "edge_threshold",
                     "edge_threshold_rel", "edge_band_px", "dark_threshold", "hole_size_px"):
            if getattr(self, name) < 0:
                raise NoiseConfigError(f"DepthNoiseConfig.{name} must be >= 0, got "
                                       f"{getattr(self, name)}")


def axial_std(z: np.ndarray, cfg: DepthNoiseConfig) -> np.ndarray:
    """Standard deviation (same shape as z) of the axial noise at depth z (metres)."""
    return cfg.axial_std_base + cfg.axial_std_quad * np.square(z)


def depth_edges(depth: np.ndarray, threshold: float, threshold_rel: float = 0.0) -> np.ndarray:
    """(H, W) bool: pixels whose 4-neighbour depth differs by more than
    ``threshold + threshold_rel * depth`` (both sides of a discontinuity; jumps to or from
    0 count)."""
    d = depth.astype(np.float32, copy=False)
    # largest absolute difference to the 4 neighbours = max(dilate(d) - d, d - erode(d))
    cross = cv2.getStructuringElement(cv2.MORPH_CROSS, (3, 3))
    jump = np.maximum(cv2.dilate(d, cross) - d, d - cv2.erode(d, cross))
    return jump > threshold + threshold_rel * d


@lru_cache(maxsize=1)
def _normal_table() -> np.ndarray:
    """(65536,) float32 standard-normal quantiles: ``table[u16]`` is a cheap N(0, 1) draw."""
    return ndtri((np.arange(65536) + 0.5) / 65536).astype(np.float32)


def _lateral_jitter(depth: np.ndarray, gauss_x: np.ndarray, gauss_y: np.ndarray,
                    std_px: float) -> np.ndarray:
    """Each pixel reads its neighbour at the rounded offset ``std_px * (gauss_x, gauss_y)``."""
    if std_px <= 0:
        return depth
    h, w = depth.shape
    map_x = np.arange(w, dtype=np.float32)[None, :] + gauss_x * np.float32(std_px)
    map_y = np.arange(h, dtype=np.float32)[:, None] + gauss_y * np.float32(std_px)
    return cv2.remap(depth, map_x, map_y, cv2.INTER_NEAREST, borderMode=cv2.BORDER_REPLICATE)


def _hole_mask(shape: tuple[int, int], rng: np.random.Generator, fraction: float,
               size_px: float) -> np.ndarray:
    """(H, W) bool: random ellipses (diameters 0.5-1.5 x ``size_px``) covering about
    ``fraction`` of the image (a Poisson number of them)."""
    h, w = shape
    mask = np.zeros(shape, np.uint8)
    if fraction <= 0 or size_px <= 0:
        return mask.view(bool)
    mean_area = np.pi * (size_px / 2) ** 2 * (1 + 1 / 12)   # E[a*b] with a, b ~ U(0.5, 1.5)
    n = rng.poisson(fraction * h * w / mean_area)
    centres = rng.uniform((0, 0), (w, h), size=(n, 2))
    axes = rng.uniform(0.5, 1.5, size=(n, 2)) * size_px / 2
    angles = rng.uniform(0, 180, size=n)
    for (x, y), (a, b), ang in zip(centres, axes, angles):
        # fixed-point (shift=4) so that sub-pixel centres and radii below 1 px still count
        cv2.ellipse(mask, (int(x * 16), int(y * 16)), (int(a * 16), int(b * 16)), float(ang),
                    0, 360, 1, -1, cv2.LINE_8, 4)
    return mask.view(bool)


def apply_depth_noise(depth: np.ndarray, rng: np.random.Generator,
                      cfg: DepthNoiseConfig | None = None,
                      rgb: np.ndarray | None = None) -> np.ndarray:
    """Noisy copy (H, W) float32 of a clean depth map ``depth`` (H, W) in metres (0 = none).

    rgb: optional (H, W, 3) uint8 image of the same view; dark pixels then drop out.
    Pixels that are 0 in the input are 0 in the output.  Deterministic given ``rng``'s state.
    """
    cfg = cfg or DepthNoiseConfig()
    depth = np.asarray(depth, dtype=np.float32)
    if not cfg.enabled:
        return depth.copy()
    h, w = depth.shape
    valid = depth > 0
    # all per-pixel randomness from one draw of 16-bit integers: two Gaussians through an
    # inverse-CDF table (lateral x/y), one Gaussian (axial), one uniform (drop tests)
    bits = rng.integers(0, 65536, size=(4, h, w), dtype=np.uint16)
    table = _normal_table()

    out = _lateral_jitter(depth, table[bits[0]], table[bits[1]], cfg.lateral_std_px)
    out = out + table[bits[2]] * axial_std(out, cfg).astype(np.float32)

    u = bits[3]                                      # uniform in [0, 65536)
    edges = depth_edges(depth, cfg.edge_threshold, cfg.edge_threshold_rel)
    drop = edges & (u < cfg.edge_drop_prob * 65536)
    if cfg.edge_band_px > 0 and cfg.edge_band_drop_prob > 0 and edges.any():
        radius = int(rng.integers(1, cfg.edge_band_px + 1))
        kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1,) * 2)
        band = cv2.dilate(edges.view(np.uint8), kernel).view(bool)
        drop |= band & (u < cfg.edge_band_drop_prob * 65536)
    if rgb is not None and cfg.dark_threshold > 0 and cfg.dark_drop_prob > 0:
        gray = cv2.cvtColor(np.ascontiguousarray(rgb, dtype=np.uint8), cv2.COLOR_RGB2GRAY)
        darkness = np.clip(1.0 - gray.astype(np.float32) / cfg.dark_threshold, 0.0, 1.0)
        # the same uniform, reflected: the dark and edge tests then use disjoint ranges of u
        drop |= (65535 - u) < (cfg.dark_drop_prob * 65536) * darkness
    drop |= _hole_mask((h, w), rng, cfg.hole_fraction, cfg.hole_size_px)

    out[drop | ~valid | (out <= 0)] = 0.0
    return out
