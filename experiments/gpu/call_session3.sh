#!/usr/bin/env bash
# Session 3, one device call for issues 6 and 3 (the device came rarely: everything that matters in ~450 s),
# usage: FAVLA_COMMIT=<hash> bash <this>, carry .wheels/sim (made by experiments/gpu/fetch_sim_wheels.sh).
# In order of need; every step writes under $OUT as it
# goes and has its own time limit:
# 1. card ceilings; 2. MJX (jax impl) physics at 4096 worlds, usb and gear (issue 3's last number);
# 3. favla.bench.model favla_full bf16 batch 1 (default preset; adapter fold, fused layout); 4. favla.bench.train gear_paper batch 8 without remat
# (frozen weights in bf16, the new default); 5. bench.model again with the cuda_graphs preset (same process
# kind, same card), then batch 8 training with remat and the largest batch predicted
# to fit (--batch-size 8 max) if time is left.
source "$(dirname "$0")/call_prelude.sh"
PYTHONPATH=/tmp/site MUJOCO_GL=disable timeout 100 python -m sim_tasks.bench --tasks usb gear \
  --backends mjx_jax --mjx-worlds 4096 --max-seconds-per-task 45 --out "$OUT/sim_bench_gpu"
echo "sim bench exit $?"; date -u +%FT%TZ
timeout 140 python -m favla.bench.model --config favla_full --dtype bfloat16 --batch-sizes 1 --runs 15 --profile \
  --out "$OUT/bench_model_gpu.json"
echo "bench.model exit $?"; date -u +%FT%TZ
timeout 120 python -m favla.bench.train --config gear_paper --steps 5 --warmup 2 --batch-size 8 \
  --model-overrides remat=False --out "$OUT/bench_train_gpu.json"
echo "train no-remat exit $?"; date -u +%FT%TZ
timeout 110 python -m favla.bench.model --config favla_full --dtype bfloat16 --batch-sizes 1 --runs 15 \
  --compiler-options cuda_graphs --out "$OUT/bench_model_gpu.json"
echo "bench.model cuda_graphs exit $?"; date -u +%FT%TZ
timeout 240 python -m favla.bench.train --config gear_paper --steps 5 --warmup 2 --batch-size 8 max \
  --out "$OUT/bench_train_gpu.json"
echo "train remat b8 + largest batch exit $?"; date -u +%FT%TZ
ls -la "$OUT"
