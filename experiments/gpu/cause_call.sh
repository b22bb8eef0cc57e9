#!/usr/bin/env bash
# One device call of experiments/cause_ablation.py: collect, train and evaluate on the lent machine (16 CPU cores
# for the simulator, the GPU for the models), then return the summary, the logs and the trained checkpoints
# (parameters only once a run is finished) in <= 15 MiB parts. Carry .wheels/sim and .gl.
# usage: bash experiments/gpu/cause_call.sh DEADLINE_S HARD_DEADLINE_S [cause_ablation flags...]
set -uo pipefail
dl=$1 hdl=$2; shift 2
OUT=${OUT:-/tmp/out}; mkdir -p "$OUT"
date -u +%FT%TZ; nvidia-smi -L; nproc
for f in .gl/*.deb; do dpkg -x "$f" /; done; ldconfig
python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --target /tmp/site .wheels/sim/*.whl
egl=/usr/local/nvidia/share/glvnd/egl_vendor.d/10_nvidia.json
[ -f "$egl" ] && export __EGL_VENDOR_LIBRARY_FILENAMES=$egl
export PYTHONPATH=/tmp/site MUJOCO_GL=egl WANDB_MODE=disabled FAVLA_CACHE_DIR=/tmp/favla-cache \
  XLA_PYTHON_CLIENT_PREALLOCATE=false PYTHONUNBUFFERED=1
python3 -c "import mujoco, tyro, jax; print('mujoco', mujoco.__version__, 'jax', jax.__version__, jax.devices())"
python3 -m experiments.cause_ablation --root runs/cause --deadline "$dl" --hard-deadline "$hdl" "$@" \
  > "$OUT/driver.log" 2>&1
tail -n 5 "$OUT/driver.log"
cp runs/cause/status.json runs/cause/summary.json runs/cause/summary.md "$OUT/" 2>/dev/null
# Training speed and final losses from the logs, one line per run.
grep -h "done:\|steps/s\|it/s" runs/cause/logs/train_*.log 2>/dev/null | tail -n 40 > "$OUT/train_tail.txt"
tar -C runs/cause -cf - logs evals 2>/dev/null | xz -T8 > "$OUT/evals_logs.tar.xz"
ex=(); for d in runs/cause/ckpt/s*/*; do [ -f "$d/DONE" ] && ex+=(--exclude="${d#runs/cause/}/*/train_state"); done
tar -C runs/cause "${ex[@]}" -cf - ckpt 2>/dev/null | xz -T8 | split -b 15M -d - "$OUT/ckpt.tar.xz.part"
ls -la "$OUT"
