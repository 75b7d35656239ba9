"""Synthetic data sets on disk in the BOP format: generation (scenes from :mod:`sim.scene`,
written with :mod:`rede.core.bop`), the BOP models, and inspection contact sheets.

The names here are the public surface; the modules behind them may move. Each loads on
first use.
"""
from __future__ import annotations

import importlib

_WHERE = {"DatagenConfig": "generate", "run_datagen": "runner", "DatagenError": "runner",
          "write_models": "models"}
__all__ = sorted(_WHERE)


def __getattr__(name: str):
    """Import the module behind a public name on first use."""
    if name not in _WHERE:
        raise AttributeError(f"module 'datagen' has no attribute {name!r}")
    return getattr(importlib.import_module(f"datagen.{_WHERE[name]}"), name)
