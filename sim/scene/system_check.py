"""Checks for the system libraries that headless rendering needs, with a message that says what
to install. pyrender renders offscreen through EGL (Mesa's llvmpipe on a machine without a GPU).

Debian/Ubuntu: ``apt-get install libegl1 libegl-mesa0 libgl1-mesa-dri libgles2``.
"""
from __future__ import annotations

import ctypes
import ctypes.util
import os

from rede.core.errors import UserError

APT_PACKAGES = "libegl1 libegl-mesa0 libgl1-mesa-dri libgles2"


class RendererUnavailable(UserError):
    """EGL / Mesa are missing or cannot create a context."""


def check_egl() -> None:
    """Raise :class:`RendererUnavailable` naming the packages to install when EGL is missing.

    Also sets ``PYOPENGL_PLATFORM=egl`` when unset (it must be set before OpenGL is imported).
    """
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    if os.environ["PYOPENGL_PLATFORM"] != "egl":
        return  # the user chose another platform (osmesa, a display): trust them
    for lib in ("EGL", "GL"):
        name = ctypes.util.find_library(lib)
        try:
            if name is None:
                raise OSError(f"lib{lib} not found")
            ctypes.CDLL(name)
        except OSError as e:
            raise RendererUnavailable(
                f"headless rendering needs lib{lib} ({e}); on Debian/Ubuntu install it with: "
                f"sudo apt-get install {APT_PACKAGES}") from None
