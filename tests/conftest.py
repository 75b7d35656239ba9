import os
from pathlib import Path

import pytest

# pyrender must render headless through EGL; set before anything imports it.
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

from tests import REPO


def _ycb_dir() -> Path | None:
    env = os.environ.get("REDE_YCB_DIR")
    for cand in ([Path(env)] if env else []) + [REPO.parent / "shared" / "ycb"]:
        if (cand / "objects.json").is_file():
            return cand
    return None


@pytest.fixture(scope="session")
def ycb_dir() -> Path:
    """The YCB-Video models folder (REDE_YCB_DIR, else ../shared/ycb beside the repo)."""
    d = _ycb_dir()
    if d is None:
        pytest.skip("no YCB models folder: set REDE_YCB_DIR or place them at ../shared/ycb")
    return d


@pytest.fixture(scope="session", autouse=True)
def cache_dir(tmp_path_factory) -> Path:
    """One fresh cache folder (procedural meshes, hulls, grasp sets) for the whole test session,
    so that the tests never lean on what an earlier run left in ~/.cache (CI starts empty)."""
    d = tmp_path_factory.mktemp("rede_cache")
    os.environ["REDE_CACHE_DIR"] = str(d)
    return d


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    """One torch thread per test module: CI has two cores and the data loaders use them too."""
    import torch
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    """The tiny ray-cast BOP data set of tests/fixtures/rede.py, built once per test module."""
    from tests.fixtures import rede as fixtures_rede
    return fixtures_rede.build(tmp_path_factory.mktemp("bop"))
