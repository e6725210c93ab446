"""TrackerConfig grouped by component: the flat parameter names still reach every field.

The config was one flat dataclass of 68 fields; now each component has a section. Every
old flat name must keep working as a ROS parameter, a key of config/tracker.yaml and a
`--set NAME=VALUE` override, and each part of the tracker must get only its section.
"""
import dataclasses
from pathlib import Path

import pytest

from mmdslam_ros.camera import Camera
from mmdslam_ros.config import (
    config_fields,
    config_from_dict,
    config_to_dict,
    load_yaml_section,
)
from mmdslam_ros.evaluation.bench_tracking import tracker_config
from mmdslam_ros.tracking import config as tc
from mmdslam_ros.tracking.tracker import Tracker

# The flat TrackerConfig fields before the grouping, in their old order.
OLD_NAMES = (
    'use_lines n_features scale_factor n_levels fast_threshold grid_cell bf depth_sigma '
    'depth_min depth_max depth_edge_radius depth_edge_jump min_line_length max_lines '
    'line_samples line_min_valid line_fit_tol line_omega line_2d_sigma line_3d_sigma '
    'match_radius_coarse match_radius_fine match_max_hamming match_ratio line_max_hamming '
    'line_ratio line_max_angle_deg line_max_dist min_inliers min_features min_valid_depth '
    'kf_ratio kf_max_frames kf_min_frames kf_line_ratio local_window ba_iterations '
    'pose_iterations pose_rounds cull_min_ratio local_mapping_thread ba_child_process '
    'reloc_keyframes reloc_min_inliers color_registration color_scale color_shift_x '
    'color_shift_y use_loop_closing vocabulary_path loop_min_gap loop_min_score '
    'loop_candidates loop_consistency loop_min_matches loop_min_inliers loop_fuse_radius '
    'loop_global_ba global_ba_iterations pose_graph_backend pose_graph_iterations dense_gaps '
    'dense_sigma_m dense_sigma_deg dense_odometry_sigma_m dense_odometry_sigma_deg '
    'dense_max_step_m dense_max_step_deg').split()
# Fields added after the grouping.
NEW_NAMES = ('motion_prior_sigma_m', 'motion_prior_sigma_deg', 'ba_child_nice', 'kf_cull_ratio',
             'kf_cull_observers', 'kf_cull_max_depth', 'loop_min_seed_inliers',
             'loop_search_radius', 'line_edge_gate', 'line_descriptor', 'line_reliability',
             'global_ba_growth', 'global_ba_min_keyframes', 'dense_covis_min')
SECTIONS = {'features': tc.FeatureConfig, 'matching': tc.MatchingConfig,
            'tracking': tc.TrackingConfig, 'keyframes': tc.KeyframeConfig, 'ba': tc.BAConfig,
            'loop': tc.LoopConfig, 'dense': tc.DenseConfig}


def _other_value(value):
    """A valid value of the same type that differs from `value`."""
    if isinstance(value, bool):
        return not value
    if isinstance(value, (int, float)):
        return value + 1
    return {'off': 'auto', 'gtsam': 'lm', 'lbd': 'opencv'}.get(value, value + 'x')


def _section_of(name):
    owners = [s for s, cls in SECTIONS.items()
              if name in {f.name for f in dataclasses.fields(cls)}]
    assert len(owners) == 1, f'{name} is in {owners}'
    return owners[0]


def test_every_old_flat_name_is_one_field_of_one_section():
    names = [f.name for f in config_fields(tc.TrackerConfig)]
    assert len(names) == len(set(names)), 'a flat name in two sections'
    assert sorted(names) == sorted(OLD_NAMES + list(NEW_NAMES))
    assert {f.name: f.default_factory for f in dataclasses.fields(tc.TrackerConfig)} == SECTIONS
    defaults = config_to_dict(tc.TrackerConfig())
    for name in OLD_NAMES:
        value = _other_value(defaults[name])
        cfg = config_from_dict(tc.TrackerConfig, {name: value})
        section = _section_of(name)
        assert getattr(getattr(cfg, section), name) == value, name
        # Only that one field changed, and the flat view reads it back.
        assert config_to_dict(cfg) == {**defaults, name: value}
        assert tc.TrackerConfig().replace(**{name: value}) == cfg


def test_unknown_or_mistyped_flat_names_are_refused_by_name():
    with pytest.raises(ValueError, match='kf_ratioo'):
        tc.TrackerConfig().replace(kf_ratioo=0.5)
    with pytest.raises(ValueError, match='n_features'):
        config_from_dict(tc.TrackerConfig, {'n_features': 'many'})


def test_yaml_keys_and_set_overrides_reach_their_sections():
    yaml_values = load_yaml_section(Path(__file__).resolve().parents[1] / 'config'
                                    / 'tracker.yaml', 'tracker')
    assert set(OLD_NAMES) <= set(yaml_values)
    cfg = tracker_config(['loop_min_gap=7', 'dense_gaps=0', 'color_registration=auto',
                          'local_window=4'], use_lines=False, deterministic=True)
    assert (cfg.loop.loop_min_gap, cfg.dense.dense_gaps, cfg.tracking.color_registration,
            cfg.ba.local_window, cfg.features.use_lines) == (7, 0, 'auto', 4, False)
    assert cfg.ba.local_mapping_thread is False          # --deterministic


class _FakeNode:
    """The two rclpy Node methods `declare_config` / `read_config` use."""

    def __init__(self, overrides):
        self.values, self.overrides = {}, overrides

    def declare_parameter(self, name, value, descriptor):
        assert name not in self.values
        self.values[name] = self.overrides.get(name, value)
        self.descriptions = {**getattr(self, 'descriptions', {}), name: descriptor.description}

    def get_parameter(self, name):
        return type('P', (), {'value': self.values[name]})()


def test_ros_parameters_keep_the_flat_names():
    params = pytest.importorskip('mmdslam_ros.nodes.params')
    node = _FakeNode({'kf_max_frames': 4, 'dense_sigma_deg': 0.5, 'use_loop_closing': False})
    cfg = params.declare_config(node, tc.TrackerConfig)
    assert set(node.values) == set(OLD_NAMES) | set(NEW_NAMES)
    assert node.descriptions['loop_min_gap'].startswith('candidates are at least')
    assert (cfg.keyframes.kf_max_frames, cfg.dense.dense_sigma_deg,
            cfg.loop.use_loop_closing) == (4, 0.5, False)
    new, reason = params.validate_change(tc.TrackerConfig, cfg, {'line_omega': -1.0})
    assert new is None and 'line_omega' in reason
    new, _ = params.validate_change(tc.TrackerConfig, cfg, {'line_omega': 0.25})
    assert new.ba.line_omega == 0.25 and new.keyframes.kf_max_frames == 4


def test_each_part_of_the_tracker_receives_only_its_section():
    cfg = tc.TrackerConfig().replace(local_mapping_thread=False)
    tracker = Tracker(Camera(256.0, 256.0, 159.5, 119.5, 320, 240), cfg)
    try:
        backend = tracker.backend
        assert tracker.extractor.cfg is cfg.features
        assert backend.local_mapper.cfg is cfg.ba
        assert backend.loop_closer.cfg is cfg.loop and backend.loop_closer.ba is cfg.ba
        assert backend.loop_closer.matching is cfg.matching
        assert backend.dense_cfg is cfg.dense
    finally:
        tracker.close()
