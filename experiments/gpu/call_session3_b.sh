#!/usr/bin/env bash
# Session 3, device call B (issue 6), right after call_session3.sh on the same warm card: the A/B of
# TrainConfig.frozen_in_compute_dtype (batch 8, remat, frozen weights in float32 as before) and the largest batch.
source "$(dirname "$0")/call_prelude.sh"
timeout 150 python -m favla.bench.train --config gear_paper --steps 5 --warmup 2 --batch-size 8 \
  --frozen-in-compute-dtype off --out "$OUT/bench_train_gpu.json"
echo "train frozen f32 exit $?"; date -u +%FT%TZ
timeout 200 python -m favla.bench.train --config gear_paper --steps 4 --warmup 1 --batch-size 32 \
  --out "$OUT/bench_train_gpu.json"
echo "train b32 exit $?"; date -u +%FT%TZ
timeout 180 python -m favla.bench.train --config gear_paper --steps 4 --warmup 1 --batch-size 24 \
  --model-overrides remat=False --out "$OUT/bench_train_gpu.json"
echo "train b24 no-remat exit $?"; date -u +%FT%TZ
ls -la "$OUT"
