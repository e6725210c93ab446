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
