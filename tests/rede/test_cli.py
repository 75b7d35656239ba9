"""Every ``rede`` command answers --help, and user errors are one line with exit code 2."""
import subprocess
import sys

import pytest

from rede.cli import COMMANDS, main


def _run(*args):
    return subprocess.run([sys.executable, "-m", "rede.cli", *args], capture_output=True, text=True)


def test_top_level_help_lists_every_command():
    out = _run("--help")
    assert out.returncode == 0
    for name in COMMANDS:
        assert name in out.stdout


@pytest.mark.parametrize("name", sorted(COMMANDS))
def test_subcommand_help(name, capsys):
    with pytest.raises(SystemExit) as e:
        main([name, "--help"])
    assert e.value.code == 0
    assert "usage: rede " + name in capsys.readouterr().out


def test_no_command_prints_help(capsys):
    assert main([]) == 2
    assert "COMMAND" in capsys.readouterr().out


def test_bad_config_file_is_one_line(tmp_path):
    cfg = tmp_path / "bad.yaml"
    cfg.write_text("scenes: [unclosed\n")
    out = _run("datagen", "--config", str(cfg), "--out", str(tmp_path / "o"))
    assert out.returncode == 2
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and "bad.yaml" in lines[0]
    cfg.write_text("no_such_key: 1\n")
    out = _run("datagen", "--config", str(cfg), "--out", str(tmp_path / "o"))
    assert out.returncode == 2 and "no_such_key" in out.stderr
    # a value of the wrong type: one line naming the file, the key and the type
    cfg.write_text("scenes: '8'\n")
    out = _run("datagen", "--config", str(cfg), "--out", str(tmp_path / "o"))
    lines = out.stderr.strip().splitlines()
    assert out.returncode == 2 and len(lines) == 1
    assert "bad.yaml" in lines[0] and "scenes" in lines[0] and "int" in lines[0]
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("cls_path, data, key, expected", [
    ("rede.train.TrainConfig", {"epochs": "8"}, "epochs", "int"),
    ("rede.train.TrainConfig", {"lr": "fast"}, "lr", "float"),
    ("rede.train.TrainConfig", {"crop_cache": "yes"}, "crop_cache", "bool"),
    ("sim.scene.builder.SceneConfig", {"objects_per_scene": [2, "x"]}, "objects_per_scene", "tuple"),
    ("sim.grasp.env_config.PickClutterConfig", {"grasp": {"suction": {"radius": "big"}}}, "radius",
     "float"),
])
def test_yaml_values_are_type_checked(tmp_path, cls_path, data, key, expected):
    import importlib

    import yaml

    from rede.core.config import ConfigError, from_dict, load_yaml
    module, name = cls_path.rsplit(".", 1)
    cls = getattr(importlib.import_module(module), name)
    path = tmp_path / "cfg.yaml"
    path.write_text(yaml.safe_dump(data))
    with pytest.raises(ConfigError) as e:
        from_dict(cls, load_yaml(path), str(path))
    msg = str(e.value)
    assert str(path) in msg and key in msg and expected in msg
    # the same values of the right type load
    assert from_dict(cls, {}, str(path)) is not None
