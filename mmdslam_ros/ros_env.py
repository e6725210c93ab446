"""Environment that keeps DDS on loopback for tests, CI and the demo (DESIGN §4).

No rclpy here: the variables must be set before rclpy (and Fast DDS) is first loaded,
and child processes inherit them.
"""
from __future__ import annotations

import os
import random
from pathlib import Path

PROFILE_NAME = 'fastdds_localhost.xml'


def find_config_file(name: str) -> Path:
    """Locate a shipped file of `config/` in a source tree, a pip or a colcon install."""
    here = Path(__file__).resolve().parent
    candidates = [here.parent / 'config' / name]
    for parent in [here, *here.parents]:
        candidates.append(parent / 'share' / 'mmdslam_ros' / 'config' / name)
    import sys
    candidates.append(Path(sys.prefix) / 'share' / 'mmdslam_ros' / 'config' / name)
    for path in candidates:
        if path.is_file():
            return path
    raise FileNotFoundError(f'cannot find config/{name} of mmdslam_ros (looked in '
                            f'{", ".join(str(c) for c in candidates[:3])}, ...)')


def loopback_env(domain_id: int | None = None) -> dict:
    """Return the variables that confine DDS to 127.0.0.1 and shared memory.

    Args:
        domain_id: ROS_DOMAIN_ID to use; a random one in [1, 101] when None, so that
            parallel runs on one machine do not see each other.
    """
    if domain_id is None:
        domain_id = random.randint(1, 101)
    return {
        'FASTDDS_DEFAULT_PROFILES_FILE': str(find_config_file(PROFILE_NAME)),
        'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST',
        'ROS_DOMAIN_ID': str(domain_id),
        'RMW_IMPLEMENTATION': 'rmw_fastrtps_cpp',
    }


def apply_loopback_env(domain_id: int | None = None, override: bool = False) -> dict:
    """Set the loopback variables in os.environ (kept if already set, unless `override`)."""
    env = loopback_env(domain_id)
    for key, value in env.items():
        if override or key not in os.environ:
            os.environ[key] = value
    return {k: os.environ[k] for k in env}
