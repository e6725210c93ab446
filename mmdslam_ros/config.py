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


def config_to_dict(cfg) -> dict:
    """Return the fields of a config dataclass as a plain dict."""
    return dataclasses.asdict(cfg)


def config_from_dict(cls: Type[C], values: dict, strict: bool = True) -> C:
    """Build `cls` from a dict, converting values to the fields' default types.

    Raises:
        ValueError: on an unknown key (when `strict`) or a value of the wrong kind.
    """
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = set(values) - set(fields)
    if unknown and strict:
        raise ValueError(f'{cls.__name__}: unknown parameter(s) {sorted(unknown)}; '
                         f'known: {sorted(fields)}')
    kwargs = {}
    for name, value in values.items():
        if name not in fields:
            continue
        default = getattr(cls(), name)
        kwargs[name] = _coerce(cls.__name__, name, value, default)
    return cls(**kwargs)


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


def load_config(cls: Type[C], path: str | Path | None, section: str, **overrides) -> C:
    """Build `cls` from a parameter file section (or defaults) plus keyword overrides."""
    values = load_yaml_section(path, section) if path else {}
    values.update(overrides)
    return config_from_dict(cls, values)


def write_yaml_section(cfg, section: str) -> str:
    """Render a config as a ROS 2 parameter file text."""
    return yaml.safe_dump({section: {'ros__parameters': config_to_dict(cfg)}}, sort_keys=False)
