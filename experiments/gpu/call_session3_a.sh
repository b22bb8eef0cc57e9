#!/usr/bin/env bash
# Session 3, device call A (issues 6 and 3), usage: FAVLA_COMMIT=<hash> bash <this> with carry .wheels/sim.
# 1. card ceilings; 2. favla.bench.model favla_full bf16 batch 1, XLA compiler presets default vs cuda_graphs
#    (command buffers, favla.xla_options) in one process, with kernel profiles; 3. MJX (jax impl) physics
#    throughput at 4096 worlds, the four tasks. Every step writes its JSON under $OUT as it goes.
set -uo pipefail
export PYTHONUNBUFFERED=1 XLA_PYTHON_CLIENT_MEM_FRACTION=.94 FAVLA_CACHE_DIR=/tmp/favla-cache WANDB_MODE=disabled
OUT=${OUT:-/tmp/out}; mkdir -p "$OUT"
date -u +%FT%TZ; nvidia-smi -L
python -m favla.bench.roofline --json "$OUT/roofline.json"
timeout 300 python -m favla.bench.model --config favla_full --dtype bfloat16 --batch-sizes 1 \
  --compiler-options default cuda_graphs --profile --out "$OUT/bench_model_gpu.json"
echo "bench.model exit $?"; date -u +%FT%TZ
python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --target /tmp/site .wheels/sim/*.whl
PYTHONPATH=/tmp/site MUJOCO_GL=disable timeout 200 python -m sim_tasks.bench --tasks usb gear box wipe \
  --backends mjx_jax --mjx-worlds 4096 --max-seconds-per-task 45 --out "$OUT/sim_bench_gpu"
echo "sim bench exit $?"; date -u +%FT%TZ
ls -la "$OUT"
