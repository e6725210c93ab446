"""config/tracker.yaml and config/mapper.yaml mirror the config dataclasses exactly."""
from pathlib import Path

import pytest

from mmdslam_ros.config import config_fields, config_from_dict, config_to_dict, load_yaml_section

CONFIG = Path(__file__).resolve().parents[1] / 'config'


def _classes(node):
    if node == 'tracker':
        from mmdslam_ros.nodes.tracker_node import TrackerNodeConfig
        from mmdslam_ros.tracking.config import TrackerConfig
        return [TrackerNodeConfig, TrackerConfig]
    from mmdslam_ros.mapping.config import MapperConfig
    from mmdslam_ros.nodes.mapper_node import MapperNodeConfig
    return [MapperNodeConfig, MapperConfig]


@pytest.mark.parametrize('node', ['tracker', 'mapper'])
def test_yaml_equals_dataclass_defaults_both_ways(node):
    values = load_yaml_section(CONFIG / f'{node}.yaml', node)
    expected = {}
    for cls in _classes(node):
        for name, default in config_to_dict(cls()).items():
            assert name not in expected, f'{name} declared by two configs of the {node}'
            expected[name] = default
    assert set(values) - set(expected) == set(), 'keys in the YAML but in no dataclass'
    assert set(expected) - set(values) == set(), 'dataclass fields missing from the YAML'
    for name, default in expected.items():
        # Types too: a ROS double parameter rejects an integer in the YAML.
        assert type(values[name]) is type(default), name
        assert values[name] == default, name
    for cls in _classes(node):
        own = {k: v for k, v in values.items() if k in {f.name for f in config_fields(cls)}}
        assert config_from_dict(cls, own) == cls()
