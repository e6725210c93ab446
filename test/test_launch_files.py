"""launch/*.launch.py and rviz/mmdslam.rviz against the node parameters and topics.

`launch` has no PyPI wheel, so the files are read with `ast`: every parameter a launch
file sets must be a field of the node's config dataclasses, every default must equal the
field's default, every argument used must be declared, the replayer's arguments must
parse with `mmdslam replay`'s own parser, and the RViz config may only show topics the
nodes publish. Where `launch` is importable (a ROS install) the files are also loaded.
"""
import argparse
import ast
import re
from pathlib import Path

import pytest

from mmdslam_ros.config import config_fields, config_to_dict
from mmdslam_ros.datasets.bag import TopicNames
from mmdslam_ros.mapping.config import MapperConfig
from mmdslam_ros.nodes.node_configs import MapperNodeConfig, TrackerNodeConfig
from mmdslam_ros.tracking.config import TrackerConfig

ROOT = Path(__file__).resolve().parents[1]
LAUNCH = ROOT / 'launch'
FILES = ('slam.launch.py', 'realsense.launch.py', 'bag.launch.py')
NODE_FIELDS = {
    'tracker': {f.name: f for c in (TrackerNodeConfig, TrackerConfig)
                for f in config_fields(c)},
    'mapper': {f.name: f for c in (MapperNodeConfig, MapperConfig)
               for f in config_fields(c)},
}
NODE_DEFAULTS = {'tracker': {**config_to_dict(TrackerNodeConfig()),
                             **config_to_dict(TrackerConfig())},
                 'mapper': {**config_to_dict(MapperNodeConfig()),
                            **config_to_dict(MapperConfig())}}


def _tree(name):
    return ast.parse((LAUNCH / name).read_text(), filename=name)


def _constants(name) -> dict:
    """Evaluate the module-level constant assignments (dicts, strings, f-strings)."""
    tree = _tree(name)
    body = [node for node in tree.body if isinstance(node, ast.Assign)]
    scope: dict = {}
    exec(compile(ast.Module(body=body, type_ignores=[]), name, 'exec'), {}, scope)  # noqa: S102
    return scope


def _calls(tree, func):
    return [n for n in ast.walk(tree) if isinstance(n, ast.Call)
            and getattr(n.func, 'id', getattr(n.func, 'attr', None)) == func]


def _kw(call, name):
    return next((k.value for k in call.keywords if k.arg == name), None)


def _first_str(call):
    return call.args[0].value if call.args and isinstance(call.args[0], ast.Constant) else None


def _declared(name) -> set:
    tree = _tree(name)
    names = {_first_str(c) for c in _calls(tree, 'DeclareLaunchArgument')} - {None}
    if 'ARGUMENTS' in _constants(name) and any(
            isinstance(n, ast.comprehension) and getattr(n.iter, 'func', None) is not None
            and getattr(n.iter.func.value, 'id', '') == 'ARGUMENTS' for n in ast.walk(tree)):
        names |= set(_constants(name)['ARGUMENTS'])
    return names


def _used(name) -> set:
    return {_first_str(c) for c in _calls(_tree(name), 'LaunchConfiguration')} - {None}


def _as_launch_text(value) -> str:
    return ('true' if value else 'false') if isinstance(value, bool) else str(value)


def _slam_nodes():
    """Return {node name: (executable, {parameter: launch argument})} of slam.launch.py."""
    nodes = {}
    for call in _calls(_tree('slam.launch.py'), 'Node'):
        name = _kw(call, 'name').value
        params = {}
        for item in getattr(_kw(call, 'parameters'), 'elts', []):
            if isinstance(item, ast.Dict):
                for k, v in zip(item.keys, item.values):
                    assert isinstance(v, ast.Call) and v.func.id == '_param', ast.dump(v)
                    params[k.value] = v.args[0].value
        nodes[name] = (_kw(call, 'executable').value, params)
    return nodes


def _console_scripts() -> set:
    text = (ROOT / 'setup.py').read_text()
    return set(re.findall(r"'(\w+) = mmdslam_ros\.", text))


def test_every_launch_argument_used_is_declared():
    for name in FILES:
        missing = _used(name) - _declared(name)
        assert not missing, f'{name} uses undeclared arguments {missing}'


def test_slam_launch_parameters_are_node_fields_with_their_defaults():
    args = _constants('slam.launch.py')['ARGUMENTS']
    bools = _constants('slam.launch.py')['BOOLS']
    nodes = _slam_nodes()
    assert {'tracker', 'mapper', 'rviz2'} <= set(nodes)
    assert {nodes['tracker'][0], nodes['mapper'][0]} <= _console_scripts()
    for node in ('tracker', 'mapper'):
        for param, arg in nodes[node][1].items():
            if param == 'use_sim_time':
                assert args[arg][0] == 'false'
                continue
            assert param in NODE_FIELDS[node], f'{node} has no parameter {param!r}'
            assert args[arg][0] == _as_launch_text(NODE_DEFAULTS[node][param]), \
                f'{arg} default {args[arg][0]!r} is not {node}.{param}'
            is_bool = NODE_FIELDS[node][param].type in (bool, 'bool')
            assert (arg in bools) == is_bool, f'{arg}: bool typing'
    # The parameter files it loads are the shipped ones.
    text = (LAUNCH / 'slam.launch.py').read_text()
    for path in ('tracker.yaml', 'mapper.yaml'):
        assert f"'{path}'" in text and (ROOT / 'config' / path).is_file()
    assert "'mmdslam.rviz'" in text and (ROOT / 'rviz' / 'mmdslam.rviz').is_file()


def test_node_names_match_the_nodes_and_the_mapper_process():
    import inspect
    pytest.importorskip('rclpy')
    from mmdslam_ros.nodes.mapper_node import MapperNode
    from mmdslam_ros.nodes.mapper_process import NODE_NAME
    from mmdslam_ros.nodes.tracker_node import TrackerNode
    default = {cls: inspect.signature(cls.__init__).parameters['node_name'].default
               for cls in (TrackerNode, MapperNode)}
    assert default == {TrackerNode: 'tracker', MapperNode: NODE_NAME}
    assert set(_slam_nodes()) >= set(default.values())


def test_realsense_launch_feeds_the_driver_topics_to_slam():
    c = _constants('realsense.launch.py')
    slam_args = _constants('slam.launch.py')['ARGUMENTS']
    assert set(c['SLAM_ARGUMENTS']) <= set(slam_args)
    cam = c['CAMERA_ARGUMENTS']
    assert cam['align_depth.enable'] == 'true'
    assert cam['rgb_camera.color_profile'].startswith('640x480')
    assert cam['depth_module.depth_profile'].startswith('640x480')
    # The driver's topics: its namespace/name prefix + the tracker defaults' tails.
    prefix = f'/{cam["camera_namespace"]}/{cam["camera_name"]}'
    for key in ('color_topic', 'depth_topic', 'camera_info_topic'):
        tail = getattr(TrackerNodeConfig(), key)[len('/camera'):]
        assert c['SLAM_ARGUMENTS'][key] == prefix + tail
    assert c['SLAM_ARGUMENTS']['camera_optical_frame'] == \
        f'{cam["camera_name"]}_color_optical_frame'
    assert c['SLAM_ARGUMENTS']['publish_camera_tf'] == 'false'   # the driver's TF instead
    passed = set(c['SLAM_ARGUMENTS']) | {'base_frame', 'rviz', 'use_sim_time'}
    assert passed <= set(slam_args)


def test_bag_launch_topics_and_replayer_arguments():
    from mmdslam_ros.nodes import replay_node
    c = _constants('bag.launch.py')
    slam_args = _constants('slam.launch.py')['ARGUMENTS']
    tn, names = TrackerNodeConfig(), TopicNames()
    assert c['CONVERTED_TOPICS'] == {'color_topic': names.color, 'depth_topic': names.depth,
                                     'camera_info_topic': names.camera_info}
    assert c['CONVERTED_TOPICS'] == {k: getattr(tn, k) for k in c['CONVERTED_TOPICS']}
    rs = _constants('realsense.launch.py')['SLAM_ARGUMENTS']
    assert c['REALSENSE_TOPICS'] == {k: rs[k] for k in c['REALSENSE_TOPICS']}
    assert set(c['CONVERTED_TOPICS']) | {'use_sim_time', 'sensor_qos', 'rviz'} <= \
        set(slam_args)
    (replay,) = [n for n in _calls(_tree('bag.launch.py'), 'Node')
                 if _kw(n, 'executable').value == 'replay']
    assert 'replay' in _console_scripts()
    argv = [a.value if isinstance(a, ast.Constant) else {'bag': '/data/rec', 'rate': '1.0'}[
        _first_str(a)] for a in _kw(replay, 'arguments').elts]
    parser = argparse.ArgumentParser()
    replay_node.add_arguments(parser)
    parsed = parser.parse_args(argv)
    assert parsed.clock and parsed.bag == '/data/rec' and parsed.rate == 1.0


def test_rviz_config_shows_published_topics_in_the_map_frame():
    import yaml
    cfg = yaml.safe_load((ROOT / 'rviz' / 'mmdslam.rviz').read_text())
    vm = cfg['Visualization Manager']
    assert vm['Global Options']['Fixed Frame'] == TrackerNodeConfig().map_frame
    topics = {d['Topic']['Value'] for d in vm['Displays'] if 'Topic' in d}
    published = set()
    for node in ('tracker', 'mapper'):
        src = (ROOT / 'mmdslam_ros' / 'nodes' / f'{node}_node.py').read_text()
        published |= {f'/{node}/{t}' for t in
                      re.findall(r"create_publisher\(\s*\w+,\s*'~/(\w+)'", src)}
    assert topics <= published, topics - published
    assert {'/tracker/path', '/tracker/pose', '/tracker/lines', '/tracker/map_points',
            '/mapper/render'} <= topics
    classes = {d['Class'] for d in vm['Displays']}
    assert 'rviz_default_plugins/TF' in classes


@pytest.mark.parametrize('name', FILES)
def test_launch_files_load_where_launch_is_installed(name):
    pytest.importorskip('launch', reason='launch comes with a ROS 2 install, not PyPI')
    pytest.importorskip('launch_ros')
    from launch.launch_description_sources import get_launch_description_from_python_launch_file
    if name == 'realsense.launch.py':
        pytest.importorskip('realsense2_camera')
    desc = get_launch_description_from_python_launch_file(str(LAUNCH / name))
    assert desc.entities
