"""REDE-Sim simulation: object sets, PyBullet clutter scenes, cameras, rendering, robot and env."""
