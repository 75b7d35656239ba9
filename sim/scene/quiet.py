"""Silence C-level output of native libraries (PyBullet's banner, V-HACD's progress)."""
from __future__ import annotations

import contextlib
import os
import sys


@contextlib.contextmanager
def quiet_fds(*fds: int):
    """Redirect the given file descriptors (default: stdout and stderr) to /dev/null."""
    fds = fds or (1, 2)
    saved = []
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(Exception):
            stream.flush()
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        for fd in fds:
            try:
                saved.append((fd, os.dup(fd)))
            except OSError:  # that descriptor is closed: nothing to silence
                continue
            os.dup2(devnull, fd)
        yield
    finally:
        _flush_c_stdio()     # C stdio buffers a redirected stdout: flush it while it is /dev/null
        for fd, copy in saved:
            os.dup2(copy, fd)
            os.close(copy)
        os.close(devnull)


def _flush_c_stdio() -> None:
    """``fflush(NULL)``: write out what native code left in C's stdio buffers."""
    with contextlib.suppress(Exception):
        import ctypes
        ctypes.CDLL(None).fflush(None)


def import_pybullet():
    """``import pybullet`` without its "pybullet build time" banner on stderr."""
    if "pybullet" in sys.modules:
        return sys.modules["pybullet"]
    with quiet_fds(1, 2):
        import pybullet
    return pybullet
