#!/usr/bin/env bash
# Sets up a fresh machine for kf_torchrl: the Debian packages MuJoCo needs to render offscreen (EGL, software
# rendering through llvmpipe), a virtual environment in .venv with the local CPU torch wheel installed FIRST (any
# other torch requirement would download a multi-GB CUDA build), then the project and its test tools at the versions
# in scripts/constraints.txt.
# Safe to re-run: it skips what is already there.
set -euo pipefail
cd "$(dirname "$0")/.."

packages=(libegl1 libegl-mesa0 libopengl0 libgl1-mesa-dri)
missing=()
for package in "${packages[@]}"; do
  dpkg -s "$package" >/dev/null 2>&1 || missing+=("$package")
done
if [ ${#missing[@]} -gt 0 ]; then
  sudo=""; [ "$(id -u)" -ne 0 ] && sudo="sudo"
  echo "setup: installing ${missing[*]}"
  $sudo apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -qq "${missing[@]}" >/dev/null
fi

python=${PYTHON:-python3}
[ -x .venv/bin/python ] || "$python" -m venv .venv
log=.venv/setup.log
if ! .venv/bin/python -c "import torch" 2>/dev/null; then
  echo "setup: installing torch 2.13.0 (CPU)"
  .venv/bin/pip install -q --upgrade pip >>"$log" 2>&1
  .venv/bin/pip install -q torch==2.13.0 >>"$log" 2>&1 || { tail -20 "$log"; exit 1; }
fi
echo "setup: installing kf_torchrl and its dependencies"
.venv/bin/pip install -q -e ".[dev]" -c scripts/constraints.txt >>"$log" 2>&1 || { tail -20 "$log"; exit 1; }
.venv/bin/python -c "import torch, torchrl, mujoco, kf_lab, kf_torchrl; print(f'setup: torch {torch.__version__}, torchrl {torchrl.__version__}, mujoco {mujoco.__version__}')"
