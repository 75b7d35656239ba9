"""The one-way house: what each layer may import, checked in fresh interpreters."""
import json
import subprocess
import sys

import pytest

SIMULATORS = {"pybullet", "pybullet_data", "pybullet_utils", "pyrender", "gymnasium", "OpenGL"}
CORE_ALLOWED = {"numpy", "yaml", "isal", "rede", "cython_runtime"}  # isal: core/png's optional
# fast deflate; cython_runtime: loaded by the C extensions of numpy and yaml


def _top_modules(statement: str) -> set[str]:
    code = f"import json, sys\n{statement}\nprint(json.dumps(sorted({{m.split('.')[0] for m in sys.modules}})))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return set(json.loads(out.stdout.strip().splitlines()[-1]))


def test_import_rede_is_light():
    mods = _top_modules("import rede")
    assert not mods & (SIMULATORS | {"torch", "sim", "datagen"})


def test_rede_api_loads_no_simulator():
    """``from rede.api import PoseEstimator`` on a user's robot needs neither PyBullet nor
    pyrender nor Gymnasium, nor any of sim / datagen."""
    mods = _top_modules("from rede.api import PoseEstimator")
    assert not mods & (SIMULATORS | {"sim", "datagen"})
    assert "torch" in mods   # the check itself sees what was imported


@pytest.mark.parametrize("module", ["rede.core", "rede.core.bop", "rede.core.config", "rede.core.atomic",
                                    "rede.core.logs", "rede.core.ycb", "rede.core.transforms",
                                    "rede.core.coco", "rede.core.png", "rede.core.jsonio"])
def test_core_imports_only_stdlib_numpy_yaml(module):
    mods = _top_modules(f"import {module}")
    third_party = {m for m in mods if m not in sys.stdlib_module_names and not m.startswith("_")}
    assert third_party <= CORE_ALLOWED, third_party - CORE_ALLOWED


def test_import_sim_registers_the_env_without_pybullet():
    code = ("import sim\nfrom gymnasium.envs.registration import registry\n"
            "assert 'rede/PickClutter-v0' in registry")
    mods = _top_modules(code)
    assert "gymnasium" in mods and not mods & {"pybullet", "pyrender"}


def test_public_surfaces_resolve():
    """Every name a package's ``__all__`` lists imports (the lazy surfaces included)."""
    import importlib
    for pkg in ("sim.scene", "sim.grasp", "rede.core", "rede", "datagen"):
        mod = importlib.import_module(pkg)
        for name in mod.__all__:
            assert getattr(mod, name) is not None, (pkg, name)
