"""One source of truth for configuration (STYLE §2).

Each component owns a frozen dataclass of scalar fields; nodes declare ROS parameters
from its fields and `config/<node>.yaml` mirrors them in a `<node>: ros__parameters:`
block. These helpers convert between the three.
"""
from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any, Type, TypeVar

import yaml

C = TypeVar('C')


def config_sections(cls: type) -> list[type]:
    """Return `cls` and the section dataclasses it groups its fields in, recursively.

    A config may group its fields by component (a field whose default is itself a config
    dataclass, as `TrackerConfig.features`). Parameter names stay flat: a section's
    fields keep their own names, unique over the whole config, so a ROS parameter, a
    YAML key or a `--set NAME=VALUE` reaches its section by name alone.
    """
    out = [cls]
    for f in dataclasses.fields(cls):
        section = _section_type(cls, f)
        if section is not None:
            out += config_sections(section)
    return out


def _section_type(cls: type, f: dataclasses.Field) -> type | None:
    if f.default_factory is not dataclasses.MISSING:
        default = f.default_factory()
        return type(default) if dataclasses.is_dataclass(default) else None
    return None


def config_fields(cls: type) -> list[dataclasses.Field]:
    """Return the scalar fields of a config dataclass, those of its sections inline."""
    return [f for c in config_sections(cls) for f in dataclasses.fields(c)
            if _section_type(c, f) is None]


def config_to_dict(cfg) -> dict:
    """Return the scalar fields of a config dataclass as a flat dict (sections inline)."""
    out = {}
    for f in dataclasses.fields(cfg):
        value = getattr(cfg, f.name)
        if _section_type(type(cfg), f) is not None:
            out.update(config_to_dict(value))
        else:
            out[f.name] = value
    return out


def config_from_dict(cls: Type[C], values: dict, strict: bool = True) -> C:
    """Build `cls` from a flat dict, converting values to the fields' default types.

    Raises:
        ValueError: on an unknown key (when `strict`) or a value of the wrong kind.
    """
    defaults = config_to_dict(cls())
    unknown = set(values) - set(defaults)
    if unknown and strict:
        raise ValueError(f'{cls.__name__}: unknown parameter(s) {sorted(unknown)}; '
                         f'known: {sorted(defaults)}')
    flat = {name: _coerce(cls.__name__, name, value, defaults[name])
            for name, value in values.items() if name in defaults}
    return _build(cls, flat)


def _build(cls: Type[C], flat: dict) -> C:
    kwargs = {}
    for f in dataclasses.fields(cls):
        section = _section_type(cls, f)
        if section is not None:
            kwargs[f.name] = _build(section, flat)
        elif f.name in flat:
            kwargs[f.name] = flat[f.name]
    return cls(**kwargs)


def config_replace(cfg: C, **values) -> C:
    """Return `cfg` with the fields named (flat, as in `config_to_dict`) changed.

    Raises:
        ValueError: an unknown name or a value of the wrong kind (the message names it).
    """
    return config_from_dict(type(cfg), {**config_to_dict(cfg), **values})


def _coerce(owner: str, name: str, value: Any, default: Any) -> Any:
    try:
        if isinstance(default, bool):
            if isinstance(value, str):
                if value.lower() in ('true', '1', 'yes', 'on'):
                    return True
                if value.lower() in ('false', '0', 'no', 'off'):
                    return False
                raise ValueError(value)
            return bool(value)
        if isinstance(default, int):
            if isinstance(value, float) and not value.is_integer():
                raise ValueError(value)
            return int(value)
        if isinstance(default, float):
            return float(value)
        if isinstance(default, str):
            return str(value)
        if isinstance(default, (list, tuple)):
            return type(default)(value)
    except (TypeError, ValueError):
        raise ValueError(f'{owner}.{name}: cannot use {value!r} '
                         f'(expected {type(default).__name__})') from None
    return value


def load_yaml_section(path: str | Path, section: str) -> dict:
    """Read the `<section>: ros__parameters:` block of a ROS 2 parameter file."""
    path = Path(path)
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except (OSError, yaml.YAMLError) as exc:
        raise ValueError(f'{path}: cannot read parameters: {exc}') from None
    block = data.get(section, {})
    if not isinstance(block, dict) or 'ros__parameters' not in block:
        raise ValueError(f'{path}: no "{section}: ros__parameters:" block')
    return block['ros__parameters'] or {}


def load_core_config(cls: Type[C], path: str | Path | None, section: str) -> C:
    """Build a core config from the `<section>` block of a node's parameter file.

    A node's file holds its node parameters too (topics, QoS, ...): only the core's own
    fields are read. Without a file, the defaults. The one loader of `mmdslam run
    --tracker-params/--mapper-params` and `bench mapping --tracker-params`.

    Raises:
        ValueError: an unreadable file, no such block, or a value of the wrong kind.
    """
    if not path:
        return cls()
    names = set(config_to_dict(cls()))
    values = load_yaml_section(path, section)
    return config_from_dict(cls, {k: v for k, v in values.items() if k in names})


def parse_overrides(items) -> dict:
    """Return {key: value text} of `KEY=VALUE` items (a bench's repeatable `--set`).

    Values stay text; `config_from_dict` converts them to the fields' types.

    Raises:
        ValueError: an item without `=` or without a key (the message names it).
    """
    values = {}
    for item in items or []:
        key, sep, value = item.partition('=')
        if not sep or not key.strip():
            raise ValueError(f'--set {item!r}: expected KEY=VALUE')
        values[key.strip()] = value.strip()
    return values
