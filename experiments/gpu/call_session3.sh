#!/usr/bin/env bash
# Session 3, one device call for issues 6 and 3 (the device came rarely: everything that matters in ~600 s),
# usage: FAVLA_COMMIT=<hash> bash <this>, carry .wheels/sim (made by experiments/gpu/fetch_sim_wheels.sh).
# In order of need; every step writes under $OUT as it goes and has its own time limit:
# 1. card ceilings; 2. MJX (jax impl) physics at 4096 worlds, usb and gear (issue 3's last number);
# 3. favla.bench.model favla_full bf16 batch 1 (default preset; adapter fold, fused layout) with a profile;
# 4. favla.bench.train gear_paper without remat at batch 8 and at the largest batch predicted to fit (frozen
# weights in bf16, the default); 5. batch 8 with remat; 6. bench.model with the cuda_graphs preset.
source "$(dirname "$0")/call_prelude.sh"
PYTHONPATH=/tmp/site MUJOCO_GL=disable timeout 100 python -m sim_tasks.bench --tasks usb gear \
  --backends mjx_jax --mjx-worlds 4096 --max-seconds-per-task 45 --out "$OUT/sim_bench_gpu"
echo "sim bench exit $?"; date -u +%FT%TZ
timeout 140 python -m favla.bench.model --config favla_full --dtype bfloat16 --batch-sizes 1 --runs 15 --profile \
  --out "$OUT/bench_model_gpu.json"
echo "bench.model exit $?"; date -u +%FT%TZ
timeout 220 python -m favla.bench.train --config gear_paper --steps 5 --warmup 2 --batch-size 8 max \
  --model-overrides remat=False --out "$OUT/bench_train_gpu.json"
echo "train no-remat b8 + largest batch exit $?"; date -u +%FT%TZ
timeout 120 python -m favla.bench.train --config gear_paper --steps 5 --warmup 2 --batch-size 8 \
  --out "$OUT/bench_train_gpu.json"
echo "train remat b8 exit $?"; date -u +%FT%TZ
timeout 110 python -m favla.bench.model --config favla_full --dtype bfloat16 --batch-sizes 1 --runs 15 \
  --compiler-options cuda_graphs --out "$OUT/bench_model_gpu.json"
echo "bench.model cuda_graphs exit $?"; date -u +%FT%TZ
ls -la "$OUT"
