#!/usr/bin/env bash
# Set up .venv, lint, and run the whole test suite (CPU only; GPU tests skip).
set -euo pipefail
cd "$(dirname "$0")/.."
bash .ci/setup.sh
.venv/bin/ruff check --config .ci/ruff.toml mmdslam_ros test setup.py
.venv/bin/python -m pytest -q test "$@"
