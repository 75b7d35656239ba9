"""Shared timing helper of the torch benchmarks (``from timing import timed``; the scripts run
as ``python bench/NAME.py``, which puts this folder on the import path)."""
from __future__ import annotations

import statistics
import time

import torch


def sync(device: torch.device) -> None:
    """Wait for queued CUDA work, so that wall-clock times are the device's."""
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def timed(fn, device: torch.device, repeats: int) -> tuple[float, object]:
    """Median milliseconds of ``repeats`` calls of ``fn`` after one warm-up, and its last output."""
    out = fn()
    times = []
    for _ in range(repeats):
        sync(device)
        t0 = time.perf_counter()
        out = fn()
        sync(device)
        times.append(time.perf_counter() - t0)
    return statistics.median(times) * 1e3, out
