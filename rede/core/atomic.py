"""Atomic file writes: the one place that writes to a temporary sibling and renames it.

A reader never sees a half-written file, and an interrupted or failed write leaves only the
previous version (or nothing). Used for data set files, caches, checkpoints, plots and reports.
"""
from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path


@contextlib.contextmanager
def atomic_path(path: str | Path, suffix: str | None = None):
    """Yield a temporary path beside ``path`` (same extension, so writers that infer the format
    from it work); rename it to ``path`` (mode 0644) when the block succeeds, delete it when not.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.stem}-",
                               suffix=suffix if suffix is not None else (path.suffix or ".tmp"))
    os.close(fd)
    tmp = Path(tmp)
    try:
        yield tmp
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically."""
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def atomic_write_text(path: str | Path, text: str) -> None:
    """Write ``text`` (UTF-8) to ``path`` atomically."""
    atomic_write_bytes(path, text.encode())


def save_figure(fig, path: str | Path, close: bool = False, **savefig_kw) -> Path:
    """Write the matplotlib figure ``fig`` to ``path`` atomically as PNG (``savefig_kw`` go to
    ``fig.savefig``); ``close``: ``pyplot.close(fig)`` afterwards, also when saving fails."""
    path = Path(path)
    try:
        with atomic_path(path, ".png") as tmp:
            fig.savefig(tmp, format="png", **savefig_kw)
    finally:
        if close:
            import matplotlib.pyplot as plt
            plt.close(fig)
    return path
