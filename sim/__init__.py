"""REDE-Sim simulation: object sets, PyBullet clutter scenes, cameras, rendering, robot and env."""

from sim.quiet import import_pybullet as _import_pybullet

_import_pybullet()  # once, quietly: later ``import pybullet`` statements find it loaded
