#!/usr/bin/env bash
# Device call for issue #6, inference half: ceilings, then favla_full bf16 prefill / denoise / cycles n=1,4,8 at batch
# 1 and 8 on the fused prepared layout (the default), with a kernel profile; then the same at batch 1 on the unfused
# prepared layout (A/B of prepare_inference_params(fuse=...)) and with cuBLAS instead of Triton GEMMs.
# Run from the repo root on the GPU machine; results land in $OUT.
set -uo pipefail
export PYTHONUNBUFFERED=1 XLA_PYTHON_CLIENT_MEM_FRACTION=.92 FAVLA_CACHE_DIR=/tmp/favla-cache
OUT=${OUT:-/tmp/out}; mkdir -p "$OUT"
nvidia-smi -L; python -c "import jax; print(jax.__version__, jax.devices())"
J=$OUT/bench_model_gpu.json
timeout 45 python -m favla.bench.roofline --json "$OUT/roofline.json"
timeout 270 python -m favla.bench.model --config favla_full --dtype bfloat16 --batch-sizes 1 8 --profile --out "$J"
timeout 110 python -m favla.bench.model --config favla_full --dtype bfloat16 --batch-sizes 1 --no-fuse --cycle-n --out "$J"
XLA_FLAGS=--xla_gpu_enable_triton_gemm=false timeout 140 \
  python -m favla.bench.model --config favla_full --dtype bfloat16 --batch-sizes 1 8 --cycle-n 4 --out "$J"
ls -la "$OUT"
