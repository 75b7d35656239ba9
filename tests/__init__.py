"""REDE-Sim's tests, one folder per package (rede, rede/core, sim/scene, sim/grasp, datagen,
demos); cross-package checks (golden files, import layers) at the top. Shared pytest fixtures
live in conftest.py; the data-set builders they use are the package :mod:`tests.fixtures`."""
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
