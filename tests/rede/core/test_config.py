"""``--set KEY=VALUE``: command-line overrides of nested config fields, type-checked."""
import argparse
import dataclasses

import pytest

from rede.core.config import (
    ConfigError,
    add_config_arguments,
    build_config,
    merge_overrides,
    override_config,
    parse_set_overrides,
)


@dataclasses.dataclass
class Inner:
    beta: float = 0.1
    widths: tuple[int, ...] = (8, 16)
    flip: bool = True


@dataclasses.dataclass
class Outer:
    epochs: int = 3
    name: str = "a"
    inner: Inner = dataclasses.field(default_factory=Inner)


def _parse(*argv):
    p = argparse.ArgumentParser()
    add_config_arguments(p, Outer)
    return p.parse_args(list(argv))


def test_values_are_read_as_yaml_into_nested_mappings():
    got = parse_set_overrides(["inner.beta=0.3", "inner.widths=[4, 8]", "inner.flip=false",
                               "epochs=5", "name="])
    assert got == {"inner": {"beta": 0.3, "widths": [4, 8], "flip": False}, "epochs": 5,
                   "name": None}


def test_merge_keeps_the_other_keys_of_a_section_and_leaves_its_input_alone():
    data = {"inner": {"beta": 0.1, "flip": True}, "epochs": 3}
    merged = merge_overrides(data, {"inner": {"beta": 0.5}})
    assert merged == {"inner": {"beta": 0.5, "flip": True}, "epochs": 3}
    assert data["inner"]["beta"] == 0.1


def test_set_overrides_the_yaml_file_and_the_flags(tmp_path):
    yaml_file = tmp_path / "c.yaml"
    yaml_file.write_text("epochs: 7\ninner:\n  beta: 0.2\n  flip: false\n")
    cfg = build_config(Outer, _parse("--epochs", "9", "--set", "inner.beta=0.4",
                                     "--set", "inner.widths=[2, 4, 6]"), yaml_file)
    assert cfg.epochs == 9 and cfg.inner.beta == 0.4 and cfg.inner.widths == (2, 4, 6)
    assert cfg.inner.flip is False                     # the YAML's, untouched by --set
    assert build_config(Outer, _parse(), yaml_file).inner.beta == 0.2


@pytest.mark.parametrize("item, match", [
    ("inner.beta", "KEY=VALUE"),
    ("inner..beta=1", "KEY=VALUE"),
    ("inner.beta=[1, 2", "not valid YAML"),
    ("inner.beta=abc", "beta must be float"),
    ("inner.gamma=1", "unknown key"),
    ("epochs=1.5", "epochs must be int"),
])
def test_bad_items_name_what_is_wrong(item, match):
    with pytest.raises(ConfigError, match=match):
        build_config(Outer, _parse("--set", item))


def test_a_key_set_as_a_value_and_as_a_section_is_refused():
    with pytest.raises(ConfigError, match="inner"):
        parse_set_overrides(["inner=1", "inner.beta=0.2"])


def test_override_config_applies_flags_and_sets_to_a_stored_config():
    stored = Outer(epochs=4, inner=Inner(beta=0.2, flip=False))
    cfg = override_config(stored, _parse("--epochs", "6", "--set", "inner.beta=0.7"),
                          where="run/last.pt")
    assert cfg == Outer(epochs=6, inner=Inner(beta=0.7, flip=False))
    assert override_config(stored, _parse()) == stored
    with pytest.raises(ConfigError, match="run/last.pt"):
        override_config(stored, _parse("--set", "inner.beta=x"), where="run/last.pt")
