#!/usr/bin/env bash
# The CUDA path on one GPU (issue 23): gsplat-vs-torch parity, mapper it/s at 640x480 with
# 20k/100k/300k Gaussians, and `mmdslam run` / `bench mapping` at the paper preset, SH 3.
# Prints one table within 8 minutes; without CUDA it prints one line and exits 0.
# Options go to `python -m mmdslam_ros.evaluation.gpu_check` (--budget-s, --data-dir, --sizes).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-.venv/bin/python}
[ -x "$PY" ] || PY=python3
export PYTHONUNBUFFERED=1
exec "$PY" -m mmdslam_ros.evaluation.gpu_check "$@"
