"""Procedural textures for domain randomisation of the support, the floor and the background.

Each generator is a pure function of a ``numpy.random.Generator`` and an image size and
returns an (H, W, 3) uint8 RGB image; :func:`random_texture` picks one of them.
"""
from __future__ import annotations

import cv2
import numpy as np

KINDS = ("solid", "checkers", "stripes", "noise", "wood")


def random_colour(rng: np.random.Generator, n: int | None = None) -> np.ndarray:
    """Random RGB colour(s) in [0, 1], (3,) or (n, 3): uniform hue, mixed saturation/value."""
    shape = () if n is None else (n,)
    hsv = np.stack([rng.uniform(0, 180, shape), rng.uniform(0, 255, shape),
                    rng.uniform(40, 255, shape)], -1).astype(np.uint8)
    rgb = cv2.cvtColor(hsv.reshape(-1, 1, 3), cv2.COLOR_HSV2RGB).reshape(hsv.shape)
    return rgb.astype(np.float64) / 255.0


def _two_colours(rng) -> tuple[np.ndarray, np.ndarray]:
    a, b = random_colour(rng, 2) * 255.0
    return a, b


def _blend(t: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(H, W) weights in [0, 1] -> (H, W, 3) uint8 mix of colours a (t=0) and b (t=1)."""
    t = t[..., None].astype(np.float32)
    return np.clip(a * (1.0 - t) + b * t, 0, 255).astype(np.uint8)


def solid(rng: np.random.Generator, size: tuple[int, int] = (256, 256)) -> np.ndarray:
    """One random colour, (H, W, 3) uint8."""
    return np.broadcast_to((random_colour(rng) * 255).astype(np.uint8), (*size, 3)).copy()


def checkers(rng: np.random.Generator, size: tuple[int, int] = (256, 256)) -> np.ndarray:
    """A checkerboard of two random colours with 2-16 squares across, (H, W, 3) uint8."""
    h, w = size
    n = rng.integers(2, 17)
    yy, xx = np.mgrid[0:h, 0:w]
    t = ((xx * n // w) + (yy * n // h)) % 2
    return _blend(t, *_two_colours(rng))


def stripes(rng: np.random.Generator, size: tuple[int, int] = (256, 256)) -> np.ndarray:
    """Stripes at a random angle and period, hard or soft edged, (H, W, 3) uint8."""
    h, w = size
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    ang = rng.uniform(0, np.pi)
    period = rng.uniform(8, max(h, w) / 2)
    phase = (np.cos(ang) * xx + np.sin(ang) * yy) * (2 * np.pi / period)
    t = 0.5 + 0.5 * np.sin(phase)
    if rng.random() < 0.5:
        t = (t > 0.5).astype(np.float32)
    return _blend(t, *_two_colours(rng))


def value_noise(rng: np.random.Generator, size: tuple[int, int] = (256, 256),
                octaves: int = 4) -> np.ndarray:
    """Fractal value noise in [0, 1], (H, W) float32 (sum of upsampled random grids)."""
    h, w = size
    out = np.zeros((h, w), np.float32)
    total = 0.0
    for o in range(octaves):
        cells = 2 ** (o + 2)
        grid = rng.random((cells + 1, cells + 1)).astype(np.float32)
        out += cv2.resize(grid, (w, h), interpolation=cv2.INTER_CUBIC) / 2 ** o
        total += 1.0 / 2 ** o
    out /= total
    lo, hi = out.min(), out.max()
    return (out - lo) / max(hi - lo, 1e-6)


def noise(rng: np.random.Generator, size: tuple[int, int] = (256, 256)) -> np.ndarray:
    """Fractal noise between two random colours, (H, W, 3) uint8."""
    return _blend(value_noise(rng, size), *_two_colours(rng))


def wood(rng: np.random.Generator, size: tuple[int, int] = (256, 256)) -> np.ndarray:
    """Wood-like grain: noisy concentric rings in brown tones, (H, W, 3) uint8."""
    h, w = size
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    cx, cy = rng.uniform(-w, 2 * w), rng.uniform(-h, 2 * h)
    stretch = rng.uniform(3, 10)
    r = np.hypot((xx - cx) / stretch, yy - cy) if rng.random() < 0.5 else \
        np.hypot(xx - cx, (yy - cy) / stretch)
    rings = rng.uniform(10, 30)
    t = np.sin(2 * np.pi * (r / rings + 2.0 * value_noise(rng, size, 3))) * 0.5 + 0.5
    t = t ** rng.uniform(0.5, 2.0)
    base = np.array([rng.uniform(90, 200), rng.uniform(50, 120), rng.uniform(20, 70)])
    dark = base * rng.uniform(0.4, 0.7)
    return _blend(t, base, dark)


_GENERATORS = {"solid": solid, "checkers": checkers, "stripes": stripes, "noise": noise,
               "wood": wood}


def random_texture(rng: np.random.Generator, size: tuple[int, int] = (256, 256),
                   kinds: tuple[str, ...] = KINDS) -> np.ndarray:
    """A texture of a kind drawn uniformly from ``kinds``, (H, W, 3) uint8."""
    unknown = set(kinds) - set(_GENERATORS)
    if unknown or not kinds:
        raise ValueError(f"texture kinds must be a non-empty subset of {KINDS}, got {kinds}")
    return _GENERATORS[kinds[rng.integers(len(kinds))]](rng, size)
