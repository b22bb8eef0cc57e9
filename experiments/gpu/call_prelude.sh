# Sourced by the device call scripts: environment, $OUT, the card's ceilings, and the sim wheels (carried in
# .wheels/sim, when carried) installed to /tmp/site for the sim steps (PYTHONPATH=/tmp/site).
set -uo pipefail
export PYTHONUNBUFFERED=1 XLA_PYTHON_CLIENT_MEM_FRACTION=.94 FAVLA_CACHE_DIR=/tmp/favla-cache WANDB_MODE=disabled
OUT=${OUT:-/tmp/out}; mkdir -p "$OUT"
date -u +%FT%TZ; nvidia-smi -L
if [ -z "${FAVLA_SKIP_ROOFLINE:-}" ]; then timeout 30 python -m favla.bench.roofline --json "$OUT/roofline.json"; fi
if [ -d .wheels/sim ]; then
  python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --target /tmp/site .wheels/sim/*.whl
fi
