#!/usr/bin/env bash
# One step of call_session3.sh per device call, so that a machine taken back mid-call loses one step, not all.
# usage: FAVLA_COMMIT=<hash> bash <this> {model|sim|sim_all|sim_model|train|train_remat|graphs} [--no-roofline]
# (sim_model: the sim row, then bench.model at batch 1 without a profile, for a small remaining budget)
# carry .wheels/sim for `sim` (experiments/gpu/fetch_sim_wheels.sh). Steps in order of need for issues 6 and 3.
step=${1:?step: model, sim, train, train_remat or graphs}
if [ "${2:-}" = "--no-roofline" ]; then export FAVLA_SKIP_ROOFLINE=1; fi
source "$(dirname "$0")/call_prelude.sh"
case "$step" in
  model) timeout 170 python -m favla.bench.model --config favla_full --dtype bfloat16 --batch-sizes 1 8 --runs 15 \
           --profile --out "$OUT/bench_model_gpu.json" ;;
  sim) PYTHONPATH=/tmp/site MUJOCO_GL=disable timeout 150 python -m sim_tasks.bench --tasks usb gear \
         --backends mjx_jax --mjx-worlds 4096 --max-seconds-per-task 60 --out "$OUT/sim_bench_gpu" ;;
  sim_all) PYTHONPATH=/tmp/site MUJOCO_GL=disable timeout 290 python -m sim_tasks.bench --tasks usb gear box wipe \
             --backends mjx_jax --mjx-worlds 4096 --max-seconds-per-task 65 --out "$OUT/sim_bench_gpu" ;;
  sim_model) PYTHONPATH=/tmp/site MUJOCO_GL=disable timeout 150 python -m sim_tasks.bench --tasks usb gear \
               --backends mjx_jax --mjx-worlds 4096 --max-seconds-per-task 60 --out "$OUT/sim_bench_gpu"
             echo "sim exit $?"; date -u +%FT%TZ
             timeout 110 python -m favla.bench.model --config favla_full --dtype bfloat16 --batch-sizes 1 --runs 15 \
               --out "$OUT/bench_model_gpu.json" ;;
  train) timeout 260 python -m favla.bench.train --config gear_paper --steps 5 --warmup 2 --batch-size 8 max \
           --model-overrides remat=False --out "$OUT/bench_train_gpu.json" ;;
  train_remat) timeout 150 python -m favla.bench.train --config gear_paper --steps 5 --warmup 2 --batch-size 8 \
                 --out "$OUT/bench_train_gpu.json" ;;
  graphs) timeout 150 python -m favla.bench.model --config favla_full --dtype bfloat16 --batch-sizes 1 --runs 15 \
            --compiler-options cuda_graphs --out "$OUT/bench_model_gpu.json" ;;
  *) echo "unknown step $step" >&2; exit 2 ;;
esac
echo "$step exit $?"; date -u +%FT%TZ
ls -la "$OUT"
