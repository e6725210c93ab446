"""The shipped parameter files config/tracker.yaml and config/mapper.yaml (STYLE §2).

Written from the config dataclasses' defaults, each field with its trailing comment, so
the YAML mirrors the dataclasses field by field (test/test_config_yaml.py checks).
No rclpy here: `python -m mmdslam_ros.nodes.param_files` (or `... nodes.params`)
regenerates the files.
"""
from __future__ import annotations

import dataclasses
import inspect
import io
import tokenize
from pathlib import Path

from mmdslam_ros.config import config_sections, config_to_dict
from mmdslam_ros.nodes.node_configs import MapperNodeConfig, TrackerNodeConfig


def field_comments(cls: type) -> dict[str, str]:
    """Return field name -> trailing `# comment` of a config's source (or ''), sections too."""
    return {name: comment for c in config_sections(cls) for name, comment in
            _own_comments(c).items()}


def _own_comments(cls: type) -> dict[str, str]:
    comments = {f.name: '' for f in dataclasses.fields(cls)}
    try:
        source = inspect.getsource(cls)
    except (OSError, TypeError):
        return comments
    lines = source.splitlines()
    try:
        tokens = list(tokenize.generate_tokens(io.StringIO(source).readline))
    except (tokenize.TokenError, SyntaxError):
        return comments
    for tok in tokens:
        if tok.type != tokenize.COMMENT:
            continue
        row = tok.start[0] - 1
        code = lines[row][:tok.start[1]].strip()
        name = code.split(':', 1)[0].strip() if ':' in code else ''
        if name in comments and not comments[name]:
            comments[name] = tok.string.lstrip('#').strip()
    return comments


def _yaml_scalar(value) -> str:
    if isinstance(value, bool):
        return 'true' if value else 'false'
    if isinstance(value, (int, float)):
        return repr(value)
    return "'" + str(value).replace("'", "''") + "'"


def parameter_file_text(section: str, blocks: list[tuple[type, str]], title: str) -> str:
    """Return a `<section>: ros__parameters:` YAML of dataclass defaults with comments.

    Args:
        section: the node name.
        blocks: (config dataclass, heading) in order.
        title: first comment line.
    """
    lines = [f'# {title}',
             '# Mirrors the config dataclasses field by field (test/test_config_yaml.py '
             'checks);',
             '# regenerate with: python -m mmdslam_ros.nodes.params',
             f'{section}:', '  ros__parameters:']
    for cls, heading in blocks:
        values = config_to_dict(cls())
        for part in config_sections(cls):    # a grouped config: one heading per section
            own = [f.name for f in dataclasses.fields(part) if f.name in values]
            if not own:
                continue
            title = heading if part is cls else f'{heading}: {part.__name__}'
            lines.append(f'    # --- {title} ---')
            comments = _own_comments(part)
            for name in own:
                line = f'    {name}: {_yaml_scalar(values[name])}'
                if comments.get(name):
                    line = line.ljust(40) + '  # ' + comments[name]
                lines.append(line)
    return '\n'.join(lines) + '\n'


def write_default_parameter_files(config_dir) -> list:
    """Write config/tracker.yaml and config/mapper.yaml from the dataclasses' defaults."""
    from mmdslam_ros.mapping.config import MapperConfig
    from mmdslam_ros.tracking.config import TrackerConfig
    out = Path(config_dir)
    files = {
        'tracker': ([(TrackerNodeConfig, 'node (TrackerNodeConfig)'),
                     (TrackerConfig, 'tracker core (TrackerConfig)')],
                    'Tracker node: ros2 run mmdslam_ros tracker --ros-args --params-file '
                    'config/tracker.yaml'),
        'mapper': ([(MapperNodeConfig, 'node (MapperNodeConfig)'),
                    (MapperConfig, 'mapper core (MapperConfig)')],
                   'Mapper node: ros2 run mmdslam_ros mapper --ros-args --params-file '
                   'config/mapper.yaml'),
    }
    written = []
    for section, (blocks, title) in files.items():
        path = out / f'{section}.yaml'
        path.write_text(parameter_file_text(section, blocks, title))
        written.append(path)
    return written


def main() -> None:
    """Regenerate the shipped config/tracker.yaml and config/mapper.yaml."""
    from mmdslam_ros.ros_env import find_config_file
    for p in write_default_parameter_files(find_config_file('fastdds_localhost.xml').parent):
        print(f'wrote {p}')


if __name__ == '__main__':
    main()
