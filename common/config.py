"""Configuration: dataclasses loaded from YAML, overridden from the command line, saved with
outputs.

A configuration is a (possibly nested) dataclass. Values come, in increasing priority, from the
dataclass defaults, a YAML file (``--config configs/NAME.yaml``) and ``--set key.sub=value``
overrides. Unknown keys and values of the wrong type are errors that name the key.

    cfg = load_config(PipelineConfig, "configs/fast.yaml", ["splat.train.iterations=500"])
    save_config(cfg, out / "config.yaml")
"""

from __future__ import annotations

import argparse
import dataclasses
import difflib
import types
import typing
from pathlib import Path
from typing import Any, TypeVar

import yaml

from common.atomic import atomic_write_text

T = TypeVar("T")


class ConfigError(ValueError):
    """A configuration file or override that cannot be applied."""


def _is_dataclass_type(tp: Any) -> bool:
    return isinstance(tp, type) and dataclasses.is_dataclass(tp)


class _OverrideText(str):
    """A ``--set`` value that YAML reads as something other than a string: string fields take the
    text as typed (``scene.sequence=0001`` stays "0001"), all others its YAML value."""

    parsed: Any = None


def _coerce(value: Any, tp: Any, key: str) -> Any:
    """Check/convert ``value`` to the annotated type ``tp``; raise ConfigError naming ``key``."""
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if isinstance(value, _OverrideText):
        takes_text = tp is str or (origin in (typing.Union, types.UnionType) and str in args)
        if takes_text and value.parsed is not None:
            return str(value)
        value = value.parsed
    if tp is Any:
        return value
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _coerce(value, arg, key)
            except ConfigError as e:
                errors.append(str(e))
        raise ConfigError(f"{key}: {value!r} matches none of {tp}")
    if origin is typing.Literal:
        if value not in args:
            raise ConfigError(f"{key}: {value!r} is not one of {list(args)}")
        return value
    if origin in (list, tuple):
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{key}: expected a list, got {value!r}")
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(args) != len(value):
                raise ConfigError(f"{key}: expected {len(args)} values, got {len(value)}")
            return tuple(_coerce(v, a, f"{key}[{i}]") for i, (v, a) in enumerate(zip(value, args)))
        item = args[0] if args else Any
        out = [_coerce(v, item, f"{key}[{i}]") for i, v in enumerate(value)]
        return tuple(out) if origin is tuple else out
    if origin is dict:
        if not isinstance(value, dict):
            raise ConfigError(f"{key}: expected a mapping, got {value!r}")
        return dict(value)
    if _is_dataclass_type(tp):
        if isinstance(value, tp):
            return value
        if not isinstance(value, dict):
            raise ConfigError(f"{key}: expected a mapping of {tp.__name__} fields, got {value!r}")
        return build_config(tp, value, key)
    if tp is bool:
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.lower() in ("true", "false", "yes", "no", "on", "off"):
            return value.lower() in ("true", "yes", "on")
        raise ConfigError(f"{key}: expected true/false, got {value!r}")
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{key}: expected an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, str):  # YAML 1.1 reads 4e-4 (no dot) as a string
            try:
                return float(value)
            except ValueError:
                pass
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{key}: expected a number, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{key}: expected a string, got {value!r}")
        return value
    return value


def build_config(cls: type[T], data: dict, prefix: str = "") -> T:
    """``cls`` from a plain mapping (as :func:`to_dict` gives), every value checked against its
    annotation; unknown keys and values of the wrong type raise :class:`ConfigError` naming the
    key (``prefix`` is prepended to the key names in the messages)."""
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        where = prefix or cls.__name__
        raise ConfigError(f"unknown key(s) {unknown} in {where}; valid keys: {sorted(names)}")
    kwargs = {}
    for name, value in data.items():
        key = f"{prefix}.{name}" if prefix else name
        kwargs[name] = _coerce(value, hints[name], key)
    return cls(**kwargs)


def to_dict(cfg: Any) -> Any:
    """A plain, YAML-serialisable view of a config dataclass."""
    if dataclasses.is_dataclass(cfg):
        return {f.name: to_dict(getattr(cfg, f.name)) for f in dataclasses.fields(cfg)}
    if isinstance(cfg, (list, tuple)):
        return [to_dict(v) for v in cfg]
    if isinstance(cfg, dict):
        return {k: to_dict(v) for k, v in cfg.items()}
    return cfg


def _merge(base: dict, update: dict) -> dict:
    out = dict(base)
    for k, v in update.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = _merge(out[k], v)
        else:
            out[k] = v
    return out


def parse_override(text: str) -> tuple[list[str], Any]:
    """``"a.b=3"`` -> (["a", "b"], 3). Values are parsed as YAML scalars/lists."""
    if "=" not in text:
        raise ConfigError(f"override {text!r} must look like key.sub=value")
    key, raw = text.split("=", 1)
    key = key.strip()
    if not key:
        raise ConfigError(f"override {text!r} has an empty key")
    try:
        value = yaml.safe_load(raw) if raw.strip() else ""
    except yaml.YAMLError as e:
        raise ConfigError(f"override {text!r}: cannot parse value: {e}") from e
    if not isinstance(value, (str, list, dict)):
        text_value = _OverrideText(raw.strip())
        text_value.parsed = value
        value = text_value
    return key.split("."), value


def load_config(
    cls: type[T],
    path: str | Path | None = None,
    overrides: list[str] | None = None,
    base: T | None = None,
) -> T:
    """Build ``cls`` from defaults (or ``base``), an optional YAML file and ``key=value``
    overrides."""
    data = to_dict(base) if base is not None else to_dict(cls())
    if path is not None:
        path = Path(path)
        if not path.is_file():
            raise ConfigError(f"config file {path} does not exist")
        try:
            loaded = yaml.safe_load(path.read_text()) or {}
        except yaml.YAMLError as e:
            raise ConfigError(f"config file {path} is not valid YAML: {e}") from e
        if not isinstance(loaded, dict):
            raise ConfigError(f"config file {path} must hold a mapping at the top level")
        build_config(cls, loaded)  # validate keys of the file itself, naming them
        data = _merge(data, loaded)
    for text in overrides or []:
        keys, value = parse_override(text)
        node = data
        for i, k in enumerate(keys[:-1]):
            if not isinstance(node.get(k), dict):
                where = ".".join(keys[: i + 1])
                sections = sorted(name for name, v in node.items() if isinstance(v, dict))
                close = difflib.get_close_matches(k, sections, n=1)
                hint = f"did you mean {'.'.join([*keys[:i], close[0]])}? " if close else ""
                raise ConfigError(
                    f"override {text!r}: {where} is not a section; {hint}sections here: "
                    f"{', '.join(sections) or 'none'}"
                )
            node = node[k]
        if keys[-1] not in node:
            valid = sorted(node)
            raise ConfigError(
                f"override {text!r}: unknown key {'.'.join(keys)}; valid here: {valid}"
            )
        node[keys[-1]] = value
    return build_config(cls, data)


def save_config(cfg: Any, path: str | Path) -> None:
    """Write the resolved config as YAML, atomically."""
    atomic_write_text(Path(path), yaml.safe_dump(to_dict(cfg), sort_keys=False))


def add_config_arguments(
    parser: argparse.ArgumentParser, default_config: str | None = None
) -> None:
    """Add ``--config PATH`` and repeatable ``--set KEY=VALUE`` to a parser."""
    parser.add_argument(
        "--config",
        default=default_config,
        help="YAML preset to start from (e.g. configs/fast.yaml)"
        + (f"; default {default_config}" if default_config else ""),
    )
    parser.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override one setting, e.g. --set splat.train.iterations=2000 (repeatable)",
    )
