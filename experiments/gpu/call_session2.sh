#!/usr/bin/env bash
# The one remaining device call of session 2 (issues 6 and 3), usage: FAVLA_COMMIT=<hash> bash <this>.
# 1. experiments/gpu/flags.py: XLA command buffers (CUDA graphs) for the launch-bound batch-1 prefill/denoise, fused
#    vs unfused prepared layout. 2. favla.bench.train on gear_paper at batch 8 (remat, the default). 3. sim_tasks.bench MJX (jax impl) physics throughput at 4096 worlds (wheels in .wheels/sim).
set -uo pipefail
export PYTHONUNBUFFERED=1 XLA_PYTHON_CLIENT_MEM_FRACTION=.94 FAVLA_CACHE_DIR=/tmp/favla-cache WANDB_MODE=disabled
OUT=${OUT:-/tmp/out}; mkdir -p "$OUT"
nvidia-smi -L
timeout 150 python experiments/gpu/flags.py --out "$OUT/flags.json" --budget-s 140 --variants default graphs_min1
J=$OUT/bench_train_gpu.json
B="python -m favla.bench.train --config gear_paper --steps 6 --warmup 2 --out $J"
timeout 100 $B --batch-size 8
python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --target /tmp/site .wheels/sim/*.whl
PYTHONPATH=/tmp/site MUJOCO_GL=egl timeout 110 python -m sim_tasks.bench --tasks usb gear --backends mjx_jax \
  --mjx-worlds 4096 --max-seconds-per-task 40 --out "$OUT/sim_bench_gpu"
ls -la "$OUT"
