#!/usr/bin/env bash
# Device call for issue #6, training half: `favla.bench.train` on gear_paper (favla_full, LoRA, bf16 compute) at
# batch 8 with and without rematerialization, then larger batches. Needs the wheels in .wheels/train (pyarrow,
# pillow, tqdm for cp312; git-ignored, carried). Results land in $OUT.
set -uo pipefail
export PYTHONUNBUFFERED=1 XLA_PYTHON_CLIENT_MEM_FRACTION=.94 FAVLA_CACHE_DIR=/tmp/favla-cache WANDB_MODE=disabled
OUT=${OUT:-/tmp/out}; mkdir -p "$OUT"
python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --target /tmp/site .wheels/train/*.whl \
  && export PYTHONPATH=/tmp/site || exit 1
nvidia-smi -L
J=$OUT/bench_train_gpu.json
B="python -m favla.bench.train --config gear_paper --steps 8 --warmup 2 --out $J"
timeout 150 $B --batch-size 8
timeout 200 $B --batch-size 8 16 --model-overrides remat=False
timeout 200 $B --batch-size 32 64
ls -la "$OUT"
