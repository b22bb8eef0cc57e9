#!/usr/bin/env bash
# Download the MuJoCo / MJX wheels the device's image lacks (Python 3.12, x86_64) into .wheels/sim (git-ignored),
# to be carried by a device call (`carry: [".wheels/sim"]`, ~27 MB) and installed there with
#     python3 -m pip install --no-index --no-deps --target /tmp/site .wheels/sim/*.whl
set -euo pipefail
cd "$(dirname "$0")/../.."
mkdir -p .wheels/sim
python3 -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
  --platform manylinux_2_28_x86_64 --platform manylinux_2_27_x86_64 --platform any -d .wheels/sim \
  "mujoco==4.0.1" "mujoco-core==4.0.1" "mujoco-studio==4.0.1" "mujoco-mjx==3.17.0" glfw absl-py etils trimesh pyopengl
ls .wheels/sim
