#!/usr/bin/env bash
# MJX physics throughput of the four sim tasks on one GPU (issue 3): the MJX rows of sim_tasks.bench only, no
# rendering, no MuJoCo C-backend rows. For a GPU host with Python 3.12 and jax[cuda] preinstalled but no mujoco:
# the MuJoCo/MJX wheels come from .wheels/sim/ (downloaded beforehand, git-ignored). Run from the repo root:
#     OUT=/some/dir bash experiments/gpu/sim_call.sh
# Everything that should come back is written flat into $OUT: sim_call.log, sim_bench_gpu.md,
# sim_bench_gpu_<task>.json. Time: < 7 min on one H100 (each task stops starting rows once it has used
# --max-seconds-per-task; the hard timeout below bounds the rest; results are written after every row).
set -uo pipefail
cd "$(dirname "$0")/../.."
OUT=${OUT:-/tmp/out}
mkdir -p "$OUT"
exec > >(tee "$OUT/sim_call.log") 2>&1
export PYTHONUNBUFFERED=1 MUJOCO_GL=disable FAVLA_CACHE_DIR=/tmp/favla-cache-sim  # fresh cache: cold compiles
date -u +%FT%TZ
nvidia-smi -L
ls .wheels/sim
python3 -m pip install -q --no-index --no-deps --target /tmp/site .wheels/sim/*.whl
export PYTHONPATH=/tmp/site:${PYTHONPATH:-}
python3 -c "import sys, jax, mujoco; from mujoco import mjx; print('python', sys.version.split()[0], '| jax', \
jax.__version__, jax.devices(), '| mujoco', mujoco.__version__)"
timeout 390 python3 -m sim_tasks.bench --tasks usb gear box wipe --backends mjx_jax --mjx-worlds 1024 4096 \
  --max-seconds-per-task 75 --out experiments/results/sim_bench_gpu
echo "bench exit code $?"
cp experiments/results/sim_bench_gpu* "$OUT"/ 2>/dev/null
ls -la "$OUT"
date -u +%FT%TZ
