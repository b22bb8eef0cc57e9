#!/usr/bin/env bash
# One device call of experiments/cause_ablation.py: collect, train and evaluate on the lent machine (16 CPU cores
# for the simulator, the GPU for the models), then return the summary, the logs and the trained checkpoints
# (parameters only once a run is finished) in <= 15 MiB parts. Carry .wheels/sim and .gl.
# A later call on the still-warm machine finds runs/cause as this one left it (don't carry it then).
# usage: bash experiments/gpu/cause_call.sh DEADLINE_S HARD_DEADLINE_S [cause_ablation flags...] [:: flags...]...
# Flag groups separated by "::" are separate drivers over the same root: the first runs to the end (e.g. the
# collect stage), then the others run side by side (grids that the driver's tasks x methods x recipes x seeds
# product cannot express as one); their deadlines count from the call's start.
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
groups=(); g=""; for a in "$@"; do
  if [ "$a" = "::" ]; then groups+=("$g"); g=""; else g+=" $(printf %q "$a")"; fi
done; groups+=("$g")
t0=$(date +%s); mkdir -p runs/cause
drive() {  # drive INDEX FLAGS: one driver with the call's deadlines minus the time already spent
  local left=$(( dl - ($(date +%s) - t0) )) hleft=$(( hdl - ($(date +%s) - t0) ))
  eval "python3 -m experiments.cause_ablation --root runs/cause --deadline $left --hard-deadline $hleft $2" \
    > "runs/cause/driver_$1.log" 2>&1
}
drive 0 "${groups[0]}"
for i in "${!groups[@]}"; do [ "$i" -gt 0 ] && drive "$i" "${groups[$i]}" & done
wait
tail -n 3 runs/cause/driver_*.log
cp runs/cause/status.json runs/cause/summary.json runs/cause/summary.md "$OUT/" 2>/dev/null
# Training speed and final losses from the logs, one line per run.
grep -h "done:\|steps/s\|it/s" runs/cause/logs/train_*.log 2>/dev/null | tail -n 40 > "$OUT/train_tail.txt"
tar -C runs/cause -cf - logs evals driver_*.log 2>/dev/null | xz -T8 > "$OUT/evals_logs.tar.xz"
# RETURN_CKPT=0 keeps them on the device (the small model's parameters do not fit what a call returns).
if [ "${RETURN_CKPT:-1}" != 0 ]; then
  ex=(); for d in runs/cause/ckpt/s*/*; do [ -f "$d/DONE" ] && ex+=(--exclude="${d#runs/cause/}/*/train_state"); done
  tar -C runs/cause "${ex[@]}" -cf - ckpt 2>/dev/null | xz -T8 | split -b 15M -d - "$OUT/ckpt.tar.xz.part"
fi
ls -la "$OUT"
