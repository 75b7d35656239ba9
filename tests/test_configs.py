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


def _build_script():
    """demos/build_ycb_model.py as a module (its ``RUN`` and ``FINETUNES``)."""
    import importlib.util
    path = CONFIGS.parent / "demos" / "build_ycb_model.py"
    spec = importlib.util.spec_from_file_location("build_ycb_model", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_rebuild_runs_the_recipe_with_the_confidence_and_pose_losses():
    from rede.train import TrainConfig
    script = _build_script()
    _, config, committed = script.RUN
    recipe = build_config(TrainConfig, None, CONFIGS / "ycb_sim" / config)
    assert recipe.loss.confidence_weight > 0 and recipe.loss.use_pose_loss
    assert 0 < recipe.pose_loss_start_epoch < recipe.epochs and recipe.init_from is None
    committed_cfg = CONFIGS.parent / "checkpoints" / "ycb_light" / committed / "config.yaml"
    assert committed_cfg.is_file(), "the committed run folder the rebuild resumes"
    for _, ft_name, splits in script.FINETUNES:
        ft = build_config(TrainConfig, None, CONFIGS / "ycb_sim" / ft_name)
        assert ft.network == recipe.network and ft.data.crop_size == recipe.data.crop_size
        assert ft.init_from is None            # --init-from the stage before, on the command line
        for split in splits:                   # a further training split, generated first
            assert (CONFIGS / "ycb_sim" / f"datagen_{split}.yaml").is_file(), split
            assert split not in ("train", "test")
    names = [name for name, _, _ in script.FINETUNES]
    assert len(script.ENSEMBLE) != 1 and set(script.ENSEMBLE) <= set(names)


def test_the_ycb_splits_are_generated_from_distinct_seeds():
    """Each configs/ycb_sim/datagen_SPLIT.yaml writes the split its name says, from a seed
    no other split uses: a further training split holds scenes of its own, and none of them
    is a test scene."""
    from datagen.generate import DatagenConfig
    paths = sorted((CONFIGS / "ycb_sim").glob("datagen_*.yaml"))
    assert len(paths) >= 3
    configs = {p.stem.removeprefix("datagen_"): build_config(DatagenConfig, None, p)
               for p in paths}
    assert all(cfg.split == split for split, cfg in configs.items())
    seeds = [cfg.seed for cfg in configs.values()]
    assert len(set(seeds)) == len(seeds), dict(zip(configs, seeds))
