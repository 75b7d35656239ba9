"""REDE-Sim simulation, in two parts: :mod:`sim.scene` (object sets, PyBullet clutter piles,
cameras, rendering, sensor noise) and, on top of it, :mod:`sim.grasp` (the grasp benchmark).

Importing ``sim`` registers the ``rede/PickClutter-v0`` Gymnasium environment by name (the
entry point is a string, so neither PyBullet nor the env module loads until ``gymnasium.make``).
"""


def _register_envs() -> None:
    """``rede/PickClutter-v0`` (:mod:`sim.grasp.env`), registered once per process."""
    from gymnasium.envs.registration import register, registry
    if "rede/PickClutter-v0" not in registry:
        register(id="rede/PickClutter-v0", entry_point="sim.grasp.env:PickClutterEnv")


_register_envs()
