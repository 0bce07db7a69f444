#!/usr/bin/env bash
# Builds the HTML API reference from the docstrings (Google style) with pdoc: docs/api/index.html.
# Usage: bash scripts/build_docs.sh [output-dir]
set -euo pipefail
cd "$(dirname "$0")/.."
out=${1:-docs/api}
MUJOCO_GL=${MUJOCO_GL:-egl} .venv/bin/python -m pdoc --docformat google --no-show-source -o "$out" kf_torchrl kf_lab kf_robot
echo "API reference in $out/index.html"
