"""Fast lossless PNG encoding of the images a BOP scene holds: 8-bit masks, 16-bit depth, RGB.

A data generation worker writes 2 masks per object and a depth map for every frame; with OpenCV's
encoder (libpng + zlib, already at its fastest settings) that was ~30 ms of a ~300 ms frame.
Here the scanlines are filtered with numpy in one go and the stream is deflated by ISA-L
(``isal``, Intel's optimised deflate) when it is installed, which is ~5x faster than zlib at
level 1 and gives smaller files; otherwise by the standard library's zlib.  The output is a
plain PNG (one IHDR, one IDAT, IEND; no interlacing) that libpng, OpenCV, Pillow and imageio
read back bit for bit.  (imagecodecs' libpng and libspng encoders at level 1 took 9 and 17 ms per
640x480 depth map, against 1.7 ms here.)

Filters (PNG spec, section 9): ``"none"`` suits 0/255 masks (long runs, nothing to predict);
``"sub"`` (each byte minus the byte one pixel to its left) suits depth and colour.
"""
from __future__ import annotations

import struct
import zlib
from pathlib import Path

import numpy as np

try:  # ISA-L's deflate: same zlib stream format, several times faster
    from isal import isal_zlib as _deflate
except ImportError:  # pragma: no cover - isal is a dependency; keep working without it
    _deflate = zlib

LEVEL = 1          # fastest real compression in both ISA-L (0-3) and zlib (0-9)
FILTERS = {"none": 0, "sub": 1}
_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(data, zlib.crc32(kind)))


def scanlines(image: np.ndarray, filter: str = "sub") -> np.ndarray:
    """The filtered PNG scanlines of ``image``: (H, 1 + W * bytes per pixel) uint8, each row led
    by its filter-type byte.

    image: (H, W) uint8 or uint16 (grey), or (H, W, 3) uint8 (RGB).  16-bit samples are stored
    big-endian, as PNG wants them.
    """
    if filter not in FILTERS:
        raise ValueError(f"PNG filter must be one of {sorted(FILTERS)}, got {filter!r}")
    img = np.asarray(image)
    if img.dtype == np.uint16 and img.ndim == 2:
        raw, bpp = img.astype(">u2", copy=False).view(np.uint8).reshape(img.shape[0], -1), 2
    elif img.dtype == np.uint8 and img.ndim == 2:
        raw, bpp = img, 1
    elif img.dtype == np.uint8 and img.ndim == 3 and img.shape[2] == 3:
        raw, bpp = img.reshape(img.shape[0], -1), 3
    else:
        raise ValueError(f"cannot write a {img.dtype} image of shape {img.shape} as PNG: "
                         f"want (H, W) uint8/uint16 or (H, W, 3) uint8")
    h, row = raw.shape
    out = np.empty((h, row + 1), np.uint8)
    out[:, 0] = FILTERS[filter]
    if filter == "none":
        out[:, 1:] = raw
    else:  # sub: byte minus the same byte of the pixel to the left (mod 256)
        out[:, 1:1 + bpp] = raw[:, :bpp]
        np.subtract(raw[:, bpp:], raw[:, :-bpp], out=out[:, 1 + bpp:])
    return out


def encode_png(image: np.ndarray, filter: str = "sub") -> bytes:
    """PNG file bytes of ``image`` ((H, W) uint8/uint16 or (H, W, 3) uint8), losslessly."""
    img = np.asarray(image)
    lines = scanlines(img, filter)
    h, w = img.shape[:2]
    depth_bits = 16 if img.dtype == np.uint16 else 8
    colour = 2 if img.ndim == 3 else 0
    header = struct.pack(">IIBBBBB", w, h, depth_bits, colour, 0, 0, 0)
    return (_SIGNATURE + _chunk(b"IHDR", header)
            + _chunk(b"IDAT", _deflate.compress(lines.tobytes(), LEVEL)) + _chunk(b"IEND", b""))


def write_png(path: Path | str, image: np.ndarray, filter: str = "sub") -> None:
    """Write ``image`` to ``path`` as PNG (see :func:`encode_png`)."""
    Path(path).write_bytes(encode_png(image, filter))
