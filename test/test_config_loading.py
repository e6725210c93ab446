"""`config.load_core_config` and `config.parse_overrides`: the one loader of a core config
from a node's parameter file (`mmdslam run`, `bench mapping`) and the one `--set` parser."""
from pathlib import Path

import pytest

from mmdslam_ros.config import load_core_config, parse_overrides
from mmdslam_ros.mapping.config import MapperConfig
from mmdslam_ros.tracking.config import TrackerConfig

CONFIG = Path(__file__).resolve().parents[1] / 'config'


def test_a_node_parameter_file_gives_its_core_config_and_drops_the_node_fields(tmp_path):
    # The shipped files hold node parameters (topics, QoS) beside the core's fields.
    assert load_core_config(TrackerConfig, CONFIG / 'tracker.yaml', 'tracker') == TrackerConfig()
    assert load_core_config(MapperConfig, CONFIG / 'mapper.yaml', 'mapper') == MapperConfig()
    assert load_core_config(MapperConfig, None, 'mapper') == MapperConfig()
    f = tmp_path / 'mapper.yaml'
    f.write_text('mapper:\n  ros__parameters:\n    iterations_per_keyframe: 7\n'
                 '    render_rate_hz: 3.0\n    keyframe_budget_s: 0\n')
    cfg = load_core_config(MapperConfig, f, 'mapper')
    assert cfg.iterations_per_keyframe == 7 and cfg.keyframe_budget_s == 0.0
    f.write_text('mapper:\n  ros__parameters:\n    iterations_per_keyframe: many\n')
    with pytest.raises(ValueError, match='iterations_per_keyframe'):
        load_core_config(MapperConfig, f, 'mapper')
    with pytest.raises(ValueError, match='no "tracker: ros__parameters:" block'):
        load_core_config(TrackerConfig, f, 'tracker')


def test_set_overrides_are_parsed_once_for_every_bench():
    assert parse_overrides(['a=1', ' b = x y ', 'c=']) == {'a': '1', 'b': 'x y', 'c': ''}
    assert parse_overrides(None) == {}
    for bad in ('nonsense', '=1', ' =1'):
        with pytest.raises(ValueError, match='expected KEY=VALUE'):
            parse_overrides([bad])
