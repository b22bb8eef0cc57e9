#!/usr/bin/env bash
# One step of call_session3.sh per device call, so that a machine taken back mid-call loses one step, not all.
# usage: FAVLA_COMMIT=<hash> bash <this> {model|sim|sim_all|sim_model|train|train_remat|graphs} [--no-roofline]
# (sim_model: the sim row, then bench.model at batch 1 without a profile, for a small remaining budget;
# call_short.sh runs it). Carry .wheels/sim for the sim steps (experiments/gpu/fetch_sim_wheels.sh).
step=${1:?step: model, sim, sim_all, sim_model, train, train_remat or graphs}
if [ "${2:-}" = "--no-roofline" ]; then export FAVLA_SKIP_ROOFLINE=1; fi
source "$(dirname "$0")/call_prelude.sh"
sim_row() {  # time limit, then tasks: MJX (jax impl) physics at 4096 worlds
  local limit=$1; shift
  PYTHONPATH=/tmp/site MUJOCO_GL=disable timeout "$limit" python -m sim_tasks.bench --tasks "$@" \
    --backends mjx_jax --mjx-worlds 4096 --max-seconds-per-task 60 --out "$OUT/sim_bench_gpu"
}
bench_model() {  # time limit, then extra favla.bench.model arguments
  local limit=$1; shift
  timeout "$limit" python -m favla.bench.model --config favla_full --dtype bfloat16 --runs 15 \
    --out "$OUT/bench_model_gpu.json" "$@"
}
bench_train() {  # time limit, then extra favla.bench.train arguments
  local limit=$1; shift
  timeout "$limit" python -m favla.bench.train --config gear_paper --steps 5 --warmup 2 \
    --out "$OUT/bench_train_gpu.json" "$@"
}
case "$step" in
  model) bench_model 170 --batch-sizes 1 8 --profile ;;
  sim) sim_row 150 usb gear ;;
  sim_all) sim_row 290 usb gear box wipe ;;
  sim_model) sim_row 150 usb gear; echo "sim exit $?"; date -u +%FT%TZ; bench_model 110 --batch-sizes 1 ;;
  train) bench_train 260 --batch-size 8 max --model-overrides remat=False ;;
  train_remat) bench_train 150 --batch-size 8 ;;
  graphs) bench_model 150 --batch-sizes 1 --compiler-options cuda_graphs ;;
  *) echo "unknown step $step" >&2; exit 2 ;;
esac
echo "$step exit $?"; date -u +%FT%TZ
ls -la "$OUT"
