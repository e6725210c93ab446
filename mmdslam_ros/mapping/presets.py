"""Named mapper presets: MapperConfig overrides kept as parameter files in config/presets/.

`paper` holds the mapping rules as MMD-SLAM states them (§III-B2 conversion every 1000
iterations, promotion at TSS = n, eq. 18 on every line and surface Gaussian, one
initialisation for every ablation row) where the package defaults differ. A preset file
is a ROS 2 parameter file (`mapper: ros__parameters:`) that sets only the fields it
changes, so it also works as `--mapper-params` of `mmdslam run` and of the mapper node.
"""
from __future__ import annotations

import sys
from pathlib import Path

from mmdslam_ros.config import config_from_dict, load_yaml_section
from mmdslam_ros.mapping.config import MapperConfig

DEFAULT = 'default'      # the package defaults (MapperConfig(), config/mapper.yaml)


def preset_dirs() -> list[Path]:
    """Return the folders searched for presets: source tree first, then installs."""
    here = Path(__file__).resolve().parent
    dirs = [here.parents[1] / 'config' / 'presets']
    for parent in here.parents:
        dirs.append(parent / 'share' / 'mmdslam_ros' / 'config' / 'presets')
    dirs.append(Path(sys.prefix) / 'share' / 'mmdslam_ros' / 'config' / 'presets')
    return dirs


def available_presets() -> list[str]:
    """Return the names of the presets that can be loaded ('default' first)."""
    names = {p.stem for d in preset_dirs() if d.is_dir() for p in d.glob('*.yaml')}
    return [DEFAULT] + sorted(names)


def preset_path(name: str) -> Path:
    """Return the file of a named preset, or `name` itself when it is a YAML path.

    Raises:
        ValueError: naming the preset and the known ones when it is not found.
    """
    if name.endswith(('.yaml', '.yml')):
        path = Path(name)
        if not path.is_file():
            raise ValueError(f'preset file {name} does not exist')
        return path
    for d in preset_dirs():
        path = d / f'{name}.yaml'
        if path.is_file():
            return path
    raise ValueError(f'unknown mapper preset {name!r}; known: {available_presets()} or a '
                     '.yaml parameter file')


def preset_values(name: str) -> dict:
    """Return the MapperConfig fields a preset sets ({} for 'default')."""
    if name == DEFAULT:
        return {}
    return dict(load_yaml_section(preset_path(name), 'mapper'))


def load_preset(name: str, **overrides) -> MapperConfig:
    """Return MapperConfig with a preset's fields, then `overrides`, on the defaults.

    Raises:
        ValueError: on an unknown preset, an unreadable file or an unknown / ill-typed field.
    """
    values = preset_values(name)
    values.update(overrides)
    return config_from_dict(MapperConfig, values)
