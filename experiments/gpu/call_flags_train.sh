#!/usr/bin/env bash
# Device call for issue 6 (second): XLA options for the launch-bound batch-1 paths (experiments/gpu/flags.py), then
# favla.bench.train on gear_paper at batch 8 with and without remat. Usage: FAVLA_COMMIT=<hash> bash <this>.
set -uo pipefail
export PYTHONUNBUFFERED=1 XLA_PYTHON_CLIENT_MEM_FRACTION=.94 FAVLA_CACHE_DIR=/tmp/favla-cache WANDB_MODE=disabled
OUT=${OUT:-/tmp/out}; mkdir -p "$OUT"
nvidia-smi -L
timeout 330 python experiments/gpu/flags.py --out "$OUT/flags.json" --budget-s 280
python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --target /tmp/site .wheels/train/*.whl \
  && export PYTHONPATH=/tmp/site || exit 1
J=$OUT/bench_train_gpu.json
B="python -m favla.bench.train --config gear_paper --steps 6 --warmup 2 --out $J"
timeout 110 $B --batch-size 8
timeout 110 $B --batch-size 8 --model-overrides remat=False
ls -la "$OUT"
