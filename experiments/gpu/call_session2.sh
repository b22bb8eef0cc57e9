#!/usr/bin/env bash
# The one remaining device call of session 2 (issues 3 and 6), usage: FAVLA_COMMIT=<hash> bash <this>.
# In order of need (the call may be cut by the device time left; every step writes its JSON under $OUT as it goes):
# 1. sim_tasks.bench MJX (jax impl) physics throughput at 4096 worlds (wheels in .wheels/sim), usb and gear.
# 2. experiments/gpu/flags.py: XLA command buffers (CUDA graphs) for the launch-bound batch-1 prefill/denoise, fused
#    vs unfused prepared layout. 3. favla.bench.train on gear_paper at batch 8 (remat, the default).
set -uo pipefail
export PYTHONUNBUFFERED=1 XLA_PYTHON_CLIENT_MEM_FRACTION=.94 FAVLA_CACHE_DIR=/tmp/favla-cache WANDB_MODE=disabled
OUT=${OUT:-/tmp/out}; mkdir -p "$OUT"
nvidia-smi -L
python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --target /tmp/site .wheels/sim/*.whl
PYTHONPATH=/tmp/site MUJOCO_GL=egl timeout 110 python -m sim_tasks.bench --tasks usb gear --backends mjx_jax \
  --mjx-worlds 4096 --max-seconds-per-task 40 --out "$OUT/sim_bench_gpu"
timeout 150 python experiments/gpu/flags.py --out "$OUT/flags.json" --budget-s 140 --variants default graphs_min1
timeout 100 python -m favla.bench.train --config gear_paper --steps 6 --warmup 2 --out "$OUT/bench_train_gpu.json" \
  --batch-size 8
ls -la "$OUT"
