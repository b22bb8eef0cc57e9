#!/usr/bin/env bash
# Session 3, device call B (issue 6): LoRA training throughput of the full-size model (gear_paper) with
# favla.bench.train: batch 8 and 32 with remat (the default), then batch 8 and 16 without. Records are merged into
# $OUT/bench_train_gpu.json after every batch size; a batch that does not fit is reported and skipped.
set -uo pipefail
export PYTHONUNBUFFERED=1 XLA_PYTHON_CLIENT_MEM_FRACTION=.94 FAVLA_CACHE_DIR=/tmp/favla-cache WANDB_MODE=disabled
OUT=${OUT:-/tmp/out}; mkdir -p "$OUT"
date -u +%FT%TZ; nvidia-smi -L
python -m favla.bench.roofline --json "$OUT/roofline.json"
timeout 300 python -m favla.bench.train --config gear_paper --steps 6 --warmup 2 --batch-size 8 32 \
  --out "$OUT/bench_train_gpu.json"
echo "remat exit $?"; date -u +%FT%TZ
timeout 240 python -m favla.bench.train --config gear_paper --steps 6 --warmup 2 --batch-size 8 16 \
  --model-overrides remat=False --out "$OUT/bench_train_gpu.json"
echo "no-remat exit $?"; date -u +%FT%TZ
ls -la "$OUT"
