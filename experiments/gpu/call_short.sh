#!/usr/bin/env bash
# A device call for a small remaining budget (< ~6 min): issue 3's missing row first (MJX jax impl physics at 4096
# worlds, usb then gear), then favla.bench.model at batch 1 for issue 6. Every step writes under $OUT as it goes.
# usage: FAVLA_COMMIT=<hash> bash <this>, carry .wheels/sim (experiments/gpu/fetch_sim_wheels.sh).
source "$(dirname "$0")/call_prelude.sh"
PYTHONPATH=/tmp/site MUJOCO_GL=disable timeout 150 python -m sim_tasks.bench --tasks usb gear \
  --backends mjx_jax --mjx-worlds 4096 --max-seconds-per-task 70 --out "$OUT/sim_bench_gpu"
echo "sim bench exit $?"; date -u +%FT%TZ
timeout 140 python -m favla.bench.model --config favla_full --dtype bfloat16 --batch-sizes 1 --runs 15 \
  --out "$OUT/bench_model_gpu.json"
echo "bench.model exit $?"; date -u +%FT%TZ
ls -la "$OUT"
