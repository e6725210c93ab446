"""Test-wide set-up: DDS stays on loopback with a fresh domain for this run (DESIGN §4)."""
import os
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from mmdslam_ros.ros_env import apply_loopback_env  # noqa: E402

# Set before any test imports rclpy; child processes inherit it. pytest -p xdist is not
# used, so one domain per run is enough; the PID keeps parallel runs apart.
apply_loopback_env(domain_id=1 + os.getpid() % 100, override=True)
os.environ.setdefault('OMP_NUM_THREADS', '2')
