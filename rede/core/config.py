"""Stage configuration: one dataclass per stage, loadable from YAML, overridable from the CLI.

Every stage (scene, render, datagen, train, ...) declares a ``@dataclass`` with defaults.
``add_config_arguments`` turns its fields into ``--field-name`` options (default ``None``, so
that only what the user typed overrides the YAML file), and ``build_config`` merges, in
increasing priority: the dataclass defaults, a YAML file (optionally one section of it), and
the command-line values.

Field types supported on the command line: ``int``, ``float``, ``str``, ``bool`` (``--flag`` /
``--no-flag``), ``Optional[...]`` of those, and tuples/lists of numbers (``--range 6 10``).
Fields of nested dataclasses (``loss``, ``network``, ...) have no flag of their own; ``--set
loss.beta=0.3`` (repeatable, the value read as YAML) overrides any field by its dotted path,
above the YAML file, and is type-checked like it.
"""
from __future__ import annotations

import argparse
import dataclasses
import types
import typing
from pathlib import Path
from typing import Any, TypeVar

import yaml

from rede.core.errors import UserError

T = TypeVar("T")


class ConfigError(UserError):
    """A configuration value or file is invalid; the message names it."""


def _resolve_types(cls) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _strip_optional(tp):
    origin = typing.get_origin(tp)
    if origin is typing.Union or origin is types.UnionType:
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(args) == 1:
            return args[0]
    return tp


def add_config_arguments(parser: argparse.ArgumentParser, cls, skip: tuple[str, ...] = ()) -> None:
    """Add one ``--field-name`` option per field of dataclass ``cls`` (nested dataclasses skipped)."""
    hints = _resolve_types(cls)
    for f in dataclasses.fields(cls):
        if f.name in skip or not f.init:
            continue
        tp = _strip_optional(hints[f.name])
        if dataclasses.is_dataclass(tp):
            continue
        flag = "--" + f.name.replace("_", "-")
        help_text = f.metadata.get("help", "")
        default = f.default if f.default is not dataclasses.MISSING else (
            f.default_factory() if f.default_factory is not dataclasses.MISSING else None)
        help_text = f"{help_text} (default: {default})".strip()
        origin = typing.get_origin(tp)
        if tp is bool:
            parser.add_argument(flag, dest=f.name, action=argparse.BooleanOptionalAction,
                                default=None, help=help_text)
        elif origin in (tuple, list):
            args = [a for a in typing.get_args(tp) if a is not Ellipsis]
            elem = args[0] if args else float
            nargs = "+" if origin is list or Ellipsis in typing.get_args(tp) else len(args)
            parser.add_argument(flag, dest=f.name, type=elem, nargs=nargs, default=None,
                                metavar=f.name.upper(), help=help_text)
        elif tp in (int, float, str):
            parser.add_argument(flag, dest=f.name, type=tp, default=None, help=help_text,
                                choices=f.metadata.get("choices"))
        elif tp is Path:
            parser.add_argument(flag, dest=f.name, type=Path, default=None, help=help_text)
        else:  # pragma: no cover - developer error
            raise TypeError(f"unsupported config field type {tp!r} for {cls.__name__}.{f.name}")
    parser.add_argument("--set", dest="config_set", action="append", default=None,
                        metavar="KEY=VALUE",
                        help="override any field by its dotted path, also in a nested "
                             "section (e.g. --set loss.beta=0.3 --set data.crop_size=128); "
                             "the value is read as YAML; repeatable")


def parse_set_overrides(items: list[str] | None) -> dict:
    """``["loss.beta=0.3", "epochs=2"]`` -> ``{"loss": {"beta": 0.3}, "epochs": 2}``: each
    value read as YAML (``0.3`` a float, ``true`` a bool, ``[8, 16]`` a list, ``null`` None).
    ConfigError naming the item when it has no ``=``, an empty key or an unreadable value."""
    out: dict = {}
    for item in items or ():
        key, sep, text = item.partition("=")
        parts = key.strip().split(".")
        if not sep or not all(parts):
            raise ConfigError(f"--set {item!r}: expected KEY=VALUE with a dotted KEY, "
                              "e.g. loss.beta=0.3")
        try:
            value = yaml.safe_load(text) if text.strip() else None
        except yaml.YAMLError:
            raise ConfigError(f"--set {item!r}: the value is not valid YAML") from None
        node = out
        for part in parts[:-1]:
            child = node.setdefault(part, {})
            if not isinstance(child, dict):
                raise ConfigError(f"--set {item!r}: {part} was set to a value before")
            node = child
        node[parts[-1]] = value
    return out


def merge_overrides(data: dict, overrides: dict) -> dict:
    """``overrides`` (as :func:`parse_set_overrides` gives them) on top of the mapping ``data``,
    nested mappings merged key by key; ``data`` itself is left unchanged."""
    out = dict(data)
    for key, value in overrides.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            value = merge_overrides(out[key], value)
        out[key] = value
    return out


def apply_command_line(data: dict, args: argparse.Namespace, cls) -> dict:
    """The mapping ``data`` with the command line on top: the ``--field`` flags of dataclass
    ``cls``'s fields that are not ``None``, then the ``--set`` dotted overrides
    (:func:`parse_set_overrides`); ``data`` itself is left unchanged."""
    names = {f.name for f in dataclasses.fields(cls)}
    out = dict(data)
    out.update({k: v for k, v in vars(args).items() if k in names and v is not None})
    return merge_overrides(out, parse_set_overrides(getattr(args, "config_set", None)))


def load_yaml(path: str | Path, section: str | None = None,
              section_optional: bool = False) -> dict:
    """Read a YAML mapping (or one top-level ``section`` of it; with ``section_optional``, the
    whole mapping when it has no such key); clear error naming the file."""
    path = Path(path)
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except FileNotFoundError:
        raise ConfigError(f"config file not found: {path}") from None
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        where = f" (line {mark.line + 1}, column {mark.column + 1})" if mark else ""
        problem = getattr(e, "problem", None) or type(e).__name__
        raise ConfigError(f"config file {path} is not valid YAML{where}: {problem}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"config file {path} must hold a mapping, got {type(data).__name__}")
    if section is not None and not (section_optional and section not in data):
        data = data.get(section, {}) or {}
        if not isinstance(data, dict):
            raise ConfigError(f"section '{section}' of {path} must be a mapping")
    return data


def _field_default(cls, name: str):
    """The default value of field ``name`` of dataclass ``cls`` (MISSING when it has none)."""
    f = next(f for f in dataclasses.fields(cls) if f.name == name)
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return f.default


def _overlay(base, data: dict) -> dict:
    """``data`` on top of the fields of dataclass instance ``base``, nested dataclasses merged
    the same way (so a partial section keeps the parent's own defaults for the rest)."""
    out = {f.name: getattr(base, f.name) for f in dataclasses.fields(base)}
    for key, value in data.items():
        if isinstance(value, dict) and dataclasses.is_dataclass(out.get(key)):
            value = _overlay(out[key], value)
        out[key] = value
    return out


def require(cfg, rule: str, *names: str, prefix: str = "") -> None:
    """ConfigError naming the first field of ``cfg`` in ``names`` that breaks ``rule``:
    "positive" (> 0), "non_negative" (>= 0), "count" (an integer >= 0), "count1" (an
    integer >= 1) or "fraction" (in (0, 1])."""
    checks = {"positive": (lambda v: v > 0, "> 0"), "non_negative": (lambda v: v >= 0, ">= 0"),
              "count": (lambda v: int(v) == v and v >= 0, "an integer >= 0"),
              "count1": (lambda v: int(v) == v and v >= 1, "an integer >= 1"),
              "fraction": (lambda v: 0 < v <= 1, "in (0, 1]")}
    ok, what = checks[rule]
    for name in names:
        value = getattr(cfg, name)
        if not ok(value):
            raise ConfigError(f"{prefix}{name} must be {what}, got {value!r}")


def _type_name(tp) -> str:
    if isinstance(tp, type):
        return tp.__name__
    return str(tp).replace("typing.", "")


def _matches(value, tp) -> bool:
    """Whether ``value`` (as YAML or the command line gives it) fits the annotation ``tp``."""
    import numbers
    if tp is typing.Any or isinstance(tp, typing.TypeVar):
        return True
    origin = typing.get_origin(tp)
    if origin is typing.Union or origin is types.UnionType:
        return any(_matches(value, a) for a in typing.get_args(tp))
    if tp is type(None):
        return value is None
    if tp is bool:
        return isinstance(value, (bool,)) or type(value).__name__ == "bool_"
    if tp is int:
        return isinstance(value, numbers.Integral) and not isinstance(value, bool)
    if tp is float:
        return isinstance(value, numbers.Real) and not isinstance(value, bool)
    if tp is str:
        return isinstance(value, str)
    if tp is Path:
        return isinstance(value, (str, Path))
    if dataclasses.is_dataclass(tp):
        return isinstance(value, (dict, tp))
    if origin in (tuple, list):
        if not isinstance(value, (list, tuple)):
            return False
        args = typing.get_args(tp)
        if not args:
            return True
        if origin is list or (len(args) == 2 and args[1] is Ellipsis):
            return all(_matches(v, args[0]) for v in value)
        return len(value) == len(args) and all(_matches(v, a) for v, a in zip(value, args))
    if origin is dict or tp is dict:
        return isinstance(value, dict)
    return True                                   # an annotation this check does not know


def check_value(value, tp, key: str, where: str) -> None:
    """ConfigError naming ``where`` (the file or stage), ``key`` and the expected type when
    ``value`` does not fit the field annotation ``tp`` (a string where an int belongs, ...)."""
    if not _matches(value, tp):
        raise ConfigError(f"{where}: {key} must be {_type_name(tp)}, got "
                          f"{type(value).__name__} {value!r}")


def from_dict(cls: type[T], data: dict, where: str = "config") -> T:
    """Build dataclass ``cls`` from a mapping, rejecting unknown keys and values of the wrong
    type (:func:`check_value`: the error names ``where``, the key and the expected type) and
    converting sequences.

    A nested dataclass given as a mapping starts from that field's default in ``cls`` (for
    example ``DatagenConfig.scene``'s own physics settings), not from its class defaults.
    """
    hints = _resolve_types(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = set(data) - names
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {sorted(unknown)} for {cls.__name__}; "
                          f"known: {sorted(names)}")
    kwargs = {}
    for key, value in data.items():
        check_value(value, hints[key], key, where)
        tp = _strip_optional(hints[key])
        if dataclasses.is_dataclass(tp) and isinstance(value, dict):
            base = _field_default(cls, key)
            if dataclasses.is_dataclass(base) and type(base) is tp:
                # unknown keys: left to the nested from_dict, which names them
                if set(value) <= {f.name for f in dataclasses.fields(tp)}:
                    value = _overlay(base, value)
            value = from_dict(tp, value, f"{where}.{key}")
        elif typing.get_origin(tp) is tuple and isinstance(value, (list, tuple)):
            value = tuple(value)
        elif tp is Path and value is not None:
            value = Path(value)
        kwargs[key] = value
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as e:
        raise ConfigError(f"{where}: {e}") from None


def build_config(cls: type[T], args: argparse.Namespace | None = None,
                 yaml_path: str | Path | None = None, section: str | None = None) -> T:
    """Defaults < YAML file (``section`` of it) < command-line values that are not ``None``
    (``--field`` flags, then ``--set`` dotted overrides)."""
    data: dict = load_yaml(yaml_path, section) if yaml_path else {}
    if args is not None:
        data = apply_command_line(data, args, cls)
    return from_dict(cls, data, str(yaml_path) if yaml_path else cls.__name__)


def override_config(cfg: T, args: argparse.Namespace, flat_cls=None, where: str = "config") -> T:
    """``cfg`` (a stored configuration, e.g. a checkpoint's on ``--resume``) with the
    command-line values on top: the ``--field`` flags of ``flat_cls``'s fields (default:
    ``cfg``'s own class) that are not ``None``, then the ``--set`` dotted overrides; the result
    is type-checked as a whole, errors naming ``where``."""
    data = apply_command_line(to_dict(cfg), args, flat_cls or type(cfg))
    return from_dict(type(cfg), data, where)


def to_dict(cfg) -> dict:
    """A YAML/JSON-friendly dict of a config dataclass (paths as strings, tuples as lists)."""
    def conv(v):
        if isinstance(v, Path):
            return str(v)
        if isinstance(v, tuple):
            return [conv(x) for x in v]
        if isinstance(v, dict):
            return {k: conv(x) for k, x in v.items()}
        return v
    return {k: conv(v) for k, v in dataclasses.asdict(cfg).items()}
