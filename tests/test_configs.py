"""Every shipped YAML config loads, type-checked, into its stage's dataclass: a recipe that a
rename or a typo broke fails here, not hours into a rebuild (demos/build_ycb_model.py)."""
from pathlib import Path

import pytest

from rede.core.config import build_config

CONFIGS = Path(__file__).resolve().parents[1] / "configs"


def _stage(path: Path):
    from datagen.generate import DatagenConfig
    from rede.train import TrainConfig
    from rede.train_refiner import RefinerTrainConfig
    name = path.stem
    if name.startswith("datagen"):
        return DatagenConfig
    if name.startswith("refiner"):
        return RefinerTrainConfig
    return TrainConfig


@pytest.mark.parametrize("path", sorted(CONFIGS.rglob("*.yaml")), ids=lambda p: p.name)
def test_shipped_config_loads(path):
    cfg = build_config(_stage(path), None, path)
    assert cfg is not None


def _build_script_finetunes():
    """``FINETUNES`` of demos/build_ycb_model.py, the fine-tunes the rebuild runs."""
    import importlib.util
    path = CONFIGS.parent / "demos" / "build_ycb_model.py"
    spec = importlib.util.spec_from_file_location("build_ycb_model", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.FINETUNES


def test_the_fine_tunes_are_the_recipe_with_the_confidence_loss():
    from rede.train import TrainConfig
    recipe = build_config(TrainConfig, None, CONFIGS / "ycb_sim" / "train.yaml")
    finetunes = _build_script_finetunes()
    assert finetunes
    for _, name in finetunes:
        ft = build_config(TrainConfig, None, CONFIGS / "ycb_sim" / name)
        assert ft.loss.confidence_weight > 0 and recipe.loss.confidence_weight == 0
        assert ft.network == recipe.network and ft.data.crop_size == recipe.data.crop_size
        assert ft.pose_loss_start_epoch == 0 and ft.init_from is None
