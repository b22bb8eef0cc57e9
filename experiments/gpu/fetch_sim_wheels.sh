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
# --warp: warp-lang for the sim_warp step. Its wheel (~149 MB) is over one call's 64 MiB carry, so it is repacked
# without what a GPU run does not load (tests, examples, the CPU JIT warp-clang.so), xz-compressed and split in three
# parts (~26 MB each) under .wheels/warp, carried by consecutive calls to a warm machine (call_step.sh's warp_install).
if [ "${1:-}" = "--warp" ]; then
  ver=1.19.0 tmp=$(mktemp -d); trap 'rm -rf "$tmp"' EXIT
  python3 -m pip download -q --no-deps --only-binary=:all: --platform manylinux_2_28_x86_64 --platform any \
    --python-version 3.12 --implementation cp -d "$tmp" "warp-lang==$ver"
  python3 -m zipfile -e "$tmp"/warp_lang-*.whl "$tmp/site"
  rm -rf "$tmp/site/warp/tests" "$tmp/site/warp/examples" "$tmp/site/warp/bin/warp-clang.so"
  mkdir -p .wheels/warp && rm -f .wheels/warp/warp_pkg.tar.xz.part*
  tar -C "$tmp/site" -cf - warp warp_lang-$ver.dist-info | xz -9 -T2 > "$tmp/warp_pkg.tar.xz"
  split -n 3 -d "$tmp/warp_pkg.tar.xz" .wheels/warp/warp_pkg.tar.xz.part
  ls -la .wheels/warp
fi
