#!/usr/bin/env bash
# Create .venv and install mmdslam_ros with everything its demo and tests need.
# torch is pinned (requirements.txt): an unpinned torch pulls a multi-GB CUDA build.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
[ -x .venv/bin/python ] || "$PY" -m venv .venv
.venv/bin/python -m pip install -q --upgrade pip setuptools wheel 2>&1 | grep -v WARNING || true
.venv/bin/python -m pip install -q -r requirements-test.txt 2>&1 | grep -v '^WARNING: Location' || true
.venv/bin/python -m pip install -q --no-build-isolation --no-deps -e . 2>&1 \
  | grep -v '^WARNING: Location' || true
.venv/bin/python -c "import torch, cv2, rclpy, rosbags, mmdslam_ros; \
assert hasattr(cv2, 'ximgproc') and hasattr(cv2, 'line_descriptor'), 'need opencv-contrib'; \
print('mmdslam_ros environment ready: torch', torch.__version__, '| OpenCV', cv2.__version__)"
