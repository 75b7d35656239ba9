"""The fast PNG encoder writes files that libpng (OpenCV) and Pillow (imageio) read back exactly."""
import zlib

import cv2
import imageio.v3 as iio
import numpy as np
import pytest

from rede.core import png


@pytest.fixture(params=["isal", "zlib"])
def deflate(request, monkeypatch):
    """Run each test with ISA-L's deflate and with the standard library's fallback."""
    if request.param == "zlib":
        monkeypatch.setattr(png, "_deflate", zlib)
    else:
        pytest.importorskip("isal")
    return request.param


def _images(rng):
    mask = np.zeros((37, 53), np.uint8)
    mask[5:20, 7:40] = 255
    depth = rng.integers(0, 65536, (37, 53), dtype=np.uint16)
    depth[:, :10] = 0
    depth[10] = 65535                       # the extremes survive the big-endian SUB filter
    smooth = (np.arange(37 * 53, dtype=np.uint16).reshape(37, 53) * 7)
    rgb = rng.integers(0, 256, (37, 53, 3), dtype=np.uint8)
    grey = rng.integers(0, 256, (37, 53), dtype=np.uint8)
    return {"mask": mask, "depth": depth, "smooth": smooth, "rgb": rgb, "grey": grey}


@pytest.mark.parametrize("filter", ["none", "sub"])
def test_round_trip_opencv_and_pillow(tmp_path, deflate, filter):
    rng = np.random.default_rng(0)
    for name, img in _images(rng).items():
        path = tmp_path / f"{name}_{filter}.png"
        png.write_png(path, img, filter)
        back = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if img.ndim == 3:
            back = cv2.cvtColor(back, cv2.COLOR_BGR2RGB)
        assert back.dtype == img.dtype and back.shape == img.shape, name
        np.testing.assert_array_equal(back, img, err_msg=name)
        np.testing.assert_array_equal(iio.imread(path), img, err_msg=name)


def test_scanlines_follow_the_png_filters():
    img = np.array([[1, 300], [65535, 2]], np.uint16)          # big-endian bytes: 00 01 01 2c
    sub = png.scanlines(img, "sub")
    assert sub[:, 0].tolist() == [1, 1]
    assert sub[0, 1:].tolist() == [0x00, 0x01, (0x01 - 0x00) % 256, (0x2C - 0x01) % 256]
    none = png.scanlines(img, "none")
    assert none[:, 0].tolist() == [0, 0] and none[1, 1:].tolist() == [0xFF, 0xFF, 0x00, 0x02]


def test_masks_compress(deflate):
    mask = np.zeros((480, 640), np.uint8)
    mask[100:200, 300:420] = 255
    assert len(png.encode_png(mask, "none")) < 5000    # vs 307 kB raw


@pytest.mark.parametrize("bad", [np.zeros((4, 4), np.float32), np.zeros((4, 4, 4), np.uint8),
                                 np.zeros((4, 4, 3), np.uint16), np.zeros(4, np.uint8)])
def test_unsupported_images_are_refused(bad):
    with pytest.raises(ValueError, match="cannot write"):
        png.encode_png(bad)


def test_unknown_filter_is_refused():
    with pytest.raises(ValueError, match="filter"):
        png.encode_png(np.zeros((2, 2), np.uint8), "paeth")
