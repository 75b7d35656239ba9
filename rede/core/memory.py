"""How the process's C allocator treats freed memory: kept for reuse, or given back.

A CPU training step of PyTorch frees and allocates the same large tensors again every step
(activations, gradients, each a few MB). glibc's ``malloc`` serves blocks above its mmap
threshold (dynamic, 128 KB at first) with a fresh ``mmap`` and returns them to the kernel on
``free``. It also trims the heap's free top above its trim threshold. Each step then touches
newly mapped pages, and the kernel faults them in and zeroes them one 4 KB page at a time.
On the recipe's bf16 step that was about 2000 minor page faults a step, about 5 ms of kernel
CPU (docs/learning.md, "Freed memory kept for reuse").

:func:`keep_freed_memory` raises both thresholds with ``mallopt``. Blocks up to
``mmap_threshold`` then come from the heap, and freed memory stays mapped in the process,
so later steps reuse their pages. The peak resident memory is the same; what changes is
that the process keeps it after the peak instead of returning it. Nothing computed changes.

This is process-wide state, like ``torch.set_num_threads``: the training entry point sets it
(``TrainConfig.keep_freed_memory``), and forked data-loader workers inherit it. Other C
libraries (musl, macOS) have no ``mallopt`` with these parameters: there it does nothing and
says so.
"""
from __future__ import annotations

import ctypes
import logging

log = logging.getLogger(__name__)

# mallopt parameter numbers, <malloc.h>
M_TRIM_THRESHOLD = -1
M_MMAP_THRESHOLD = -3

#: glibc's largest accepted mmap threshold on 64-bit systems (DEFAULT_MMAP_THRESHOLD_MAX)
MAX_MMAP_THRESHOLD = 32 << 20


def _libc():
    """The process's C library through ctypes, or None where it has no ``mallopt``.

    ``CDLL(None)`` is the running process's own symbols, the C library's among them: the
    allocator this process actually uses, found without ``find_library``'s subprocess."""
    try:
        libc = ctypes.CDLL(None)
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return None
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    mallopt.restype = ctypes.c_int
    return libc


def keep_freed_memory(mmap_threshold: int = MAX_MMAP_THRESHOLD,
                      trim_threshold: int = 1 << 30) -> bool:
    """Make glibc ``malloc`` keep freed memory for reuse (see the module docstring).

    ``mmap_threshold``: blocks up to this size (bytes, at most :data:`MAX_MMAP_THRESHOLD`)
    come from the heap instead of their own mapping. ``trim_threshold``: the heap's free top
    goes back to the kernel only beyond this size. Returns True when both were set, False
    where the C library has no such ``mallopt`` (nothing changed then; logged at debug).
    Raises ValueError for a threshold outside ``(0, MAX_MMAP_THRESHOLD]`` or ``(0, 2**31)``.
    """
    if not 0 < mmap_threshold <= MAX_MMAP_THRESHOLD:
        raise ValueError(f"keep_freed_memory: mmap_threshold must be in (0, "
                         f"{MAX_MMAP_THRESHOLD}] bytes, got {mmap_threshold}")
    if not 0 < trim_threshold < 2 ** 31:
        raise ValueError(f"keep_freed_memory: trim_threshold must be in (0, 2**31) bytes, "
                         f"got {trim_threshold}")
    libc = _libc()
    if libc is None:
        log.debug("keep_freed_memory: this C library has no mallopt; allocator unchanged")
        return False
    ok = bool(libc.mallopt(M_MMAP_THRESHOLD, int(mmap_threshold))) and \
        bool(libc.mallopt(M_TRIM_THRESHOLD, int(trim_threshold)))
    if not ok:
        log.debug("keep_freed_memory: mallopt refused a threshold (the C library's own "
                  "limits); not both set")
    return ok
