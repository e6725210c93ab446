"""The node processes load only the core they run (DESIGN §4: tracker and mapper apart)."""
import os
import subprocess
import sys

import pytest

_LOADED = 'import sys, {module}; print(sorted(m for m in sys.modules if m.startswith({core!r})))'


@pytest.mark.parametrize('module, core', [
    ('mmdslam_ros.nodes.mapper_node', 'mmdslam_ros.tracking'),
    ('mmdslam_ros.nodes.tracker_node', 'mmdslam_ros.mapping'),
])
def test_node_module_does_not_load_the_other_core(module, core):
    code = _LOADED.format(module=module, core=core)
    done = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True,
                          env=dict(os.environ), timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == '[]', f'{module} loads {done.stdout.strip()}'



def test_parameter_files_are_written_without_rclpy_or_a_node(tmp_path):
    # The parameter dataclasses and the YAML writer stand apart from the nodes (no
    # circle nodes -> params -> nodes): launch files, tests and `python -m
    # mmdslam_ros.nodes.param_files` use them without rclpy, a node or the mapping core.
    code = ('import sys\n'
            'from mmdslam_ros.nodes.param_files import write_default_parameter_files\n'
            f'write_default_parameter_files({str(tmp_path)!r})\n'
            "bad = [m for m in sys.modules if m == 'rclpy' or m.endswith('_node') "
            "or m.startswith('mmdslam_ros.mapping.mapper')]\n"
            'assert not bad, bad')
    done = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True,
                          env=dict(os.environ), timeout=120)
    assert done.returncode == 0, done.stderr
    assert {p.name for p in tmp_path.iterdir()} == {'tracker.yaml', 'mapper.yaml'}


def test_shared_node_modules_never_import_a_node_module():
    # params, param_files, node_configs, messages, common are imported by the nodes.
    import ast
    from pathlib import Path
    nodes = Path(__file__).resolve().parents[1] / 'mmdslam_ros' / 'nodes'
    for name in ('params', 'param_files', 'node_configs', 'messages', 'common',
                 'keyframe_topics', 'sync'):
        tree = ast.parse((nodes / f'{name}.py').read_text())
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom):
                mods = [node.module or ''] + [f'{node.module}.{a.name}' for a in node.names]
            elif isinstance(node, ast.Import):
                mods = [a.name for a in node.names]
            else:
                continue
            assert not any(m.endswith(('tracker_node', 'mapper_node')) for m in mods), \
                f'nodes/{name}.py imports {mods}'
