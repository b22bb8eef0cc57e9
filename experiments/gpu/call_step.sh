#!/usr/bin/env bash
# The device calls, one step per call, so that a machine taken back mid-call loses one step, not all.
# usage: FAVLA_COMMIT=<hash> bash <this> STEP [--no-roofline]
#   ab_sim      prefill command-buffer A/B at b1, then MJX-JAX usb/gear (the smallest budget)
#   model       bench.model b1 under the default / no_graphs / prefill_no_graphs presets
#   model_b8    bench.model b1 + b8 with kernel profiles
#   sim         MJX-JAX usb/gear at 4096 worlds with a kernel profile of one control step
#   sim_all     MJX-JAX, all four tasks;  sim_warp  MJX-Warp, all four tasks (needs the .wheels/warp parts)
#   sim_model   the usb/gear sim row, then the model step
#   train       bench.train b8 + the largest batch, no remat;  train_remat  b8 with remat
#   graphs      bench.model b1 under cuda_graphs
#   model_train prefill command-buffer A/B at b1 (default, then prefill_no_graphs with denoise's variants xla /
#               pallas / pallas:4+adapter, profiled), then bench.train b8 + the largest batch (three targets)
#   lean        model_train in one bench.model process (presets x suffix attentions share compiles through the
#               persistent cache), no profile: for a budget of ~8 minutes
#   mini        lean cut to ~5 minutes: presets default / prefill_no_graphs x denoise xla / pallas:4+adapter, then
#               bench.train batch 8 only
#   kernels     one bench.model process, profiled: default/xla (this card's baseline), then prefill_no_graphs with
#               both denoise kernels, alone, with programmatic dependent launch (+pdl) and with XLA's experimental
#               Triton fusions (+triton_fusions, last and on its own: the likeliest to fail), bench.train b8 + max
#               between them
#   sweep       favla.bench.kernels (the two denoise kernels' configs alone, ~1 min), then bench.model b1
#               default/xla, triton_fusions/xla and, where a kernel config beat XLA's ops, the same with the
#               sweep's winners (profiled); then bench.train at batch 20 (b16 peaked at 62 GB in call 5).
#               SWEEP_KERNELS=0 leaves out the kernel sweep (~2.5 minutes less)
#   fusions     bench.model b1, profiled: default/xla with the cached keys unpadded (sessions 1-9), padded to a
#               multiple of 8 (the default since session 10), then XLA's Triton fusions with graphs (~4 minutes)
#   one_call    fusions on an H100, else the MJX-JAX usb/gear row (a budget's last short call)
#   train20     bench.train at batch 20 without remat, profiled, then the same under XLA's dynamic-slice fusion
#               (cuBLAS reads each layer's weights in place from the stacked scan operand instead of a copy per
#               layer, forward and backward); ~5 minutes
#   ls_cap      MJX-JAX usb/gear at 4096 worlds under line-search caps 4 (robot.MJX_JAX_LS_ITERATIONS) and 10 (the
#               MJCF's, every MJX-JAX row before session 14), 40 frames through usb's first contact; ~5 minutes
#   ls4         usb alone at 4096 worlds under line-search cap 4 only, 40 frames: the shortest call that can
#               decide issue 3's GPU target (~1.5 minutes; a budget just above the 4-minute floor)
#   first       the usb line-search A/B (ls_cap's, usb alone), then on an H100 fusions: ~6 minutes, the first call
#   profiles    bench.model b1, profiled (kernel classes and model lines of prefill / denoise): default/xla, then
#               the SigLIP attention and then also the prefix attention as cuDNN flash attention; bench.train at
#               batch 16 without remat, profiled, then with both cuDNN attentions (~9 minutes)
#   s27_model   bench.model at the session-27 defaults (SigLIP attention in cuDNN on a GPU): b1 under default,
#               prefill_cublas (prefill's GEMMs in cuBLAS) and prefill_cublas+cublaslt, profiled; then b8 (~6 minutes)
#   s27_train   bench.train at the session-27 defaults (training attention in cuDNN), batch 8, 16 and the largest
#               predicted from both (~4 minutes)
#   s27_sweep   favla.bench.kernels (the Pallas kernels' configs alone, ~1 min), then bench.model b1, profiled:
#               prefill_cublas/xla, the same with the cached keys padded to a multiple of 16 (600 -> 608 keys: two pad
#               kernels per layer-step remain at 8), and the sweep's best kernel variant where one beat XLA (~6 min)
#   s27_h100    bench.model b1, profiled (kernels now traced to model lines inside command buffers):
#               prefill_cublas with XLA's attention and with the Pallas attention at s27_sweep's winner (~4 min)
#   s27_hlo     bench.model b1 prefill_cublas/xla with the compiled prefill / denoise HLO written (gzipped) to
#               $OUT/hlo: which ops each of denoise's ~21 kernels per layer-step fuses, for study off the device
#   s27_keys    bench.model b1, profiled: the later Euler steps' keys padded to 640 (suffix_key_multiple=128, the
#               default since session 27) against 600 (8, as before): two pad kernels per layer-step less (~3 min)
#   s27_rep     bench.model b1 + b8 under prefill_cublas and default (session 27's call 5, on a warm machine whose
#               compile cache holds them: ~1 minute), then bench.train at batch 20 (~1 minute)
#   s28_layer   favla.bench.kernels' expert-layer sweep (the four weight products as expert_kernels at each tile,
#               against XLA's, ~3 min), then bench.model b1, profiled: prefill_cublas/xla, with expert_matmul=pallas
#               at the default tiles, and at the sweep's best with XLA's and with the Pallas attention (~5 min)
#   s28_products favla.bench.kernels' product sweep (each expert product alone at each tile, against XLA's, ~2
#               min), then bench.model b1, profiled: prefill_cublas/xla and the expert kernels at the sweep's best
#   s28_check   the products sweep at a few tiles, profiled (GPU busy per product), each kernel's output also
#               compared with the same kernel in Pallas' interpreter on the device (~1.5 min)
#   s28_tune    experiments/gpu/qkv_check.py (where the Triton qkv kernel departs from its interpreter), then the
#               products sweep, profiled, at deeper pipelines and more programs (~3 min)
#   s28_pure    qkv_check, the products sweep (kernels without the RMSNorm inside), profiled and checked against
#               the interpreter, then bench.model b1, profiled: prefill_cublas/xla and the expert kernels at the
#               sweep's best (~5 min)
#   s28_fix     qkv_check, the products sweep at the s28_pure winners' neighbours, then bench.model b1, profiled:
#               prefill_cublas/xla, the expert kernels at the sweep's best (a product that lost stays XLA's), and
#               the same with the Pallas attention (pallas:9) (~6 min)
#   s28_final   qkv_check, then bench.model b1, profiled: prefill_cublas/xla, the prefix unpadded
#               (prefill_token_multiple=1, untimed since session 27) and the expert kernels for qkv / out / down
#               (~5 min)
#   s28_pad     bench.model b1: prefill_cublas/xla at the defaults and with the prefix unpadded
#               (prefill_token_multiple=1), the padding's A/B on an H100 (~3.5 min)
#   s29_persist favla.bench.kernels' persistent chain (the expert's four products over every layer as one kernel
#               with grid-wide barriers, favla.bench.persistent) against XLA's chain, profiled (~1.5 min), then
#               s28_pad (~3.5 min)
#   s30_step    favla.bench.kernels: the persistent chain (full / no_barrier / barriers: streaming against the
#               barriers' cost) and the whole later Euler step as favla.models.expert_step's persistent kernel
#               against XLA's layers, counters checked, profiled (~3 min); then bench.model b1 prefill_cublas/xla
#               with and without expert_step=pallas at the fastest step config whose barrier counters were right
#               (~4 min; skipped when none was). STEP_ONLY=1 skips the model; STEP_SKIP="attn+merge adapter ..."
#               also times each config with those phases left out (barriers kept); STEP_CONFIGS, PERSIST_CONFIGS,
#               STEP_MODEL_KERNEL (the model's expert_step_kernel), STEP_BATCHES ("1 8") override the defaults
#   s32_first   bench.model b1, profiled: prefill_cublas/xla, then with expert_step=pallas at the default blocks
#               (session 32's best): the kernels of the first Euler step (favla_expert_step_r64, context tokens
#               too) and the later ones (_r32) by name against XLA's, which the step sweep does not time (~3 min)
#   carry       the prelude only (the card's ceilings): the shortest first call that brings warp parts 00 + 01
#   warp_modes  MJX-Warp (XLA-captured graphs) on all four tasks, then usb under Warp's staged graphs (needs the
#               three .wheels/warp parts and .wheels/sim: two calls, as sim_both)
#   sim_both    MJX-Warp (when the three .wheels/warp parts are there), then MJX-JAX, usb/gear at 4096 worlds.
#               Two calls to one warm machine (idle release 30 s): first any model step carrying parts 00 + 01
#               (53 MB), then sim_both carrying .wheels/sim + part 02 (55 MB); on a fresh machine it runs MJX-JAX only
# Carry .wheels/sim for the sim steps (experiments/gpu/fetch_sim_wheels.sh). sim_warp needs the three .wheels/warp
# parts on the machine: carry part00 with an earlier call's .wheels/sim, part01 + part02 with this one (same warm
# machine: ignored files stay there between calls).
step=${1:?step: see the usage line}
if [ "${2:-}" = "--no-roofline" ]; then export FAVLA_SKIP_ROOFLINE=1; fi
source "$(dirname "$0")/call_prelude.sh"
sim_row() {  # time limit, MJX impl (mjx_jax / mjx_warp), then tasks: physics at 4096 worlds; env.step timed over
  # SIM_FRAMES control steps from reset (40: through usb's first contact at ~30; call 7 timed 10, the approach only)
  local limit=$1 backend=$2; shift 2
  PYTHONPATH=/tmp/site MUJOCO_GL=disable timeout "$limit" python -m sim_tasks.bench --tasks "$@" \
    --backends "$backend" --mjx-worlds 4096 --max-seconds-per-task "${SIM_TASK_S:-60}" --mjx-frames "${SIM_FRAMES:-40}" \
    --out "$OUT/sim_bench_gpu_${backend#mjx_}${SIM_TAG:-}" ${SIM_PROFILE:+--profile} ${SIM_EXTRA:-}
}
warp_install() {  # warp-lang is over one call's carry: .wheels/warp holds it split (fetch_sim_wheels.sh --warp),
  # carried over consecutive calls to a warm machine; its parts stay there as ignored files
  ls -la .wheels/warp 2>/dev/null
  python3 - <<'PY'
import glob, io, lzma, tarfile
parts = sorted(glob.glob(".wheels/warp/warp_pkg.tar.xz.part*"))
if len(parts) < 3:
    raise SystemExit(f"warp parts missing: {parts}")
data = b"".join(open(p, "rb").read() for p in parts)
tarfile.open(fileobj=io.BytesIO(lzma.decompress(data))).extractall("/tmp/site")
print("warp installed from", parts)
PY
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
fusions_row() {  # time limit: bench.model b1, profiled, cached keys unpadded / padded to 8 / XLA's Triton fusions
  bench_model "$1" --batch-sizes 1 --runs "${FUSIONS_RUNS:-15}" --profile \
    --variants default/xla@suffix_key_multiple=1 default/xla triton_fusions/xla
}
ls_row() {  # time limit, per-task budget, then tasks: MJX-JAX under line-search caps 4 (robot.MJX_JAX_LS_ITERATIONS)
  # and 10 (the MJCF's) in one process
  local limit=$1 task_s=$2; shift 2
  SIM_EXTRA="--mjx-ls-iterations 4 10" SIM_TASK_S=$task_s sim_row "$limit" mjx_jax "$@"
}
kernel_sweep() { timeout 150 python -m favla.bench.kernels --config favla_full --dtype bfloat16 \
    --out "$OUT/bench_kernels_gpu.json"; echo "kernels exit $?"; date -u +%FT%TZ; }
best() {  # "variant" or "overrides": the kernel sweep's best denoise variant / its ModelConfig overrides
  python3 -c "import json, sys; b = json.load(open('$OUT/bench_kernels_gpu.json'))['best']
print(b['denoise_variant'] if sys.argv[1] == 'variant' else ' '.join(o for k in ('attention', 'adapter') if b.get(k)
      for o in b[k]['model_overrides']))" "$1" 2>/dev/null; }
on_h100() { nvidia-smi -L | grep -q H100; }  # issue 6's targets are the H100's
train_b20() { local limit=$1; shift; bench_train "$limit" --batch-size 20 --model-overrides remat=False "$@"; }
model_presets() { bench_model 240 --batch-sizes 1 --compiler-options default no_graphs prefill_no_graphs; }
case "$step" in
  model) model_presets ;;
  model_b8) bench_model 170 --batch-sizes 1 8 --profile ;;
  sim) SIM_PROFILE=1 sim_row 180 mjx_jax usb gear ;;
  sim_all) sim_row 290 mjx_jax usb gear box wipe ;;
  sim_warp) warp_install && SIM_TASK_S=150 sim_row 420 mjx_warp usb gear box wipe ;;
  ab_sim) bench_model 200 --batch-sizes 1 --compiler-options default prefill_no_graphs; echo "model exit $?"
    date -u +%FT%TZ; sim_row 150 mjx_jax usb gear ;;
  sim_model) sim_row 150 mjx_jax usb gear; echo "sim exit $?"; date -u +%FT%TZ; model_presets ;;
  train) bench_train 260 --batch-size 8 max --model-overrides remat=False ;;
  train_remat) bench_train 150 --batch-size 8 ;;
  model_train) bench_model 90 --batch-sizes 1 --compiler-options default; echo "model exit $?"
    bench_model 240 --batch-sizes 1 --compiler-options prefill_no_graphs --suffix-attention xla pallas \
      pallas:4+adapter --profile; echo "model exit $?"; date -u +%FT%TZ
    bench_train 190 --batch-size 8 max --model-overrides remat=False ;;
  lean) bench_model 250 --batch-sizes 1 --compiler-options default prefill_no_graphs \
      --suffix-attention xla pallas:4 pallas:4+adapter; echo "model exit $?"; date -u +%FT%TZ
    bench_train 200 --batch-size 8 max --model-overrides remat=False ;;
  mini) bench_model 150 --runs 10 --batch-sizes 1 --compiler-options default prefill_no_graphs \
      --suffix-attention xla pallas:4+adapter; echo "model exit $?"; date -u +%FT%TZ
    bench_train 130 --batch-size 8 --model-overrides remat=False ;;
  sim_both) if warp_install; then SIM_TASK_S=150 sim_row 330 mjx_warp usb gear; echo "sim warp exit $?"; fi
    date -u +%FT%TZ; SIM_PROFILE=1 sim_row 170 mjx_jax usb gear ;;
  kernels) bench_model 250 --batch-sizes 1 --profile --variants default/xla prefill_no_graphs/pallas:4+adapter \
      prefill_no_graphs+pdl/pallas:4+adapter; echo "model exit $?"; date -u +%FT%TZ
    bench_train 190 --batch-size 8 max --model-overrides remat=False; echo "train exit $?"; date -u +%FT%TZ
    timeout 120 python -m favla.bench.model --config favla_full --dtype bfloat16 --runs 15 --batch-sizes 1 \
      --out "$OUT/bench_model_gpu_triton_fusions.json" --variants default/xla \
      prefill_no_graphs+triton_fusions/pallas:4+adapter ;;  # default/xla again: the actions reference (cached compile)
  warp_modes) # MJX-Warp under XLA's graphs (the default now) on all four tasks, then the usb row under Warp's
    # staged graphs (A/B); call 6 ran Warp's per-address captures (MJX's GPU default). A fresh machine without the
    # warp parts runs the MJX-JAX row of all four tasks instead.
    warp_install || { echo "no warp: MJX-JAX instead"; sim_row 290 mjx_jax usb gear box wipe; exit; }
    tasks=${WARP_TASKS-usb gear box wipe}; n=$(wc -w <<< "$tasks")  # WARP_TASKS: fewer tasks ("": none)
    if [ "$n" -gt 0 ]; then
      SIM_TASK_S=110 sim_row $((60 + 100 * n)) mjx_warp $tasks; echo "sim warp exit $?"; date -u +%FT%TZ
    fi
    [ "${WARP_STAGED:-1}" = 1 ] || exit  # WARP_STAGED=0: no staged-graph A/B row (~2 minutes less)
    SIM_TAG=_staged SIM_EXTRA="--warp-graph-mode warp_staged" SIM_TASK_S=100 sim_row 110 mjx_warp usb ;;
  sweep) if [ "${SWEEP_KERNELS:-1}" = 1 ]; then kernel_sweep; fi
    var=$(best variant); var=${var:-xla}; ovr=$(best overrides); echo "sweep's best: $var $ovr"
    vs="default/xla@suffix_key_multiple=1 default/xla triton_fusions/xla"; [ "$var" != xla ] && vs="$vs triton_fusions/$var default/$var"
    bench_model 270 --batch-sizes 1 --profile --model-overrides $ovr --variants $vs; echo "model exit $?"
    date -u +%FT%TZ; train_b20 140 --profile ;;
  fusions) fusions_row "${FUSIONS_S:-200}" ;;
  train20) train_b20 170 --profile; echo "train exit $?"; date -u +%FT%TZ
    XLA_FLAGS="${XLA_FLAGS:-} --xla_gpu_enable_dynamic_slice_fusion=true" train_b20 130 \
      --out "$OUT/bench_train_gpu_dsf.json" ;;
  one_call) # the budget's last call: issue 6's fusions A/B on an H100 (its targets are the H100's); on another card
    # the MJX-JAX usb/gear row over 40 control steps (issue 3's target is any one GPU)
    if on_h100; then fusions_row "${FUSIONS_S:-170}"; else ls_row 170 85 usb gear; fi ;;
  first) # a session's first call, most value per second of a machine that may be taken back: issue 3's usb A/B
    # (caps 4 / 10, ~2.5 minutes), then on an H100 issue 6's fusions row (~3 minutes)
    ls_row 150 120 usb; echo "sim exit $?"; date -u +%FT%TZ
    if on_h100; then fusions_row "${FUSIONS_S:-170}"; fi ;;
  ls4) SIM_EXTRA="--mjx-ls-iterations 4" SIM_TASK_S=60 sim_row 110 mjx_jax usb ;;
  ls_cap) # LS_TASKS="usb" for a short budget (~2.5 minutes)
    ls_row "${LS_LIMIT:-350}" 170 ${LS_TASKS:-usb gear} ;;
  carry) # the card's ceilings (prelude), the carried warp parts (for warp_modes next) and the image's versions
    ls -la .wheels/warp; python3 -m pip list 2>/dev/null | grep -i -E "^(warp|mujoco|jax)" ;;
  profiles) bench_model "${PROFILES_MODEL_S:-250}" --batch-sizes 1 --profile --variants default/xla \
      default/xla@vision_attention=cudnn default/xla@vision_attention=cudnn,prefix_attention=cudnn
    echo "model exit $?"; date -u +%FT%TZ
    bench_train 120 --batch-size 16 --model-overrides remat=False --profile; echo "train exit $?"; date -u +%FT%TZ
    bench_train 110 --batch-size 16 --model-overrides remat=False vision_attention=cudnn prefix_attention=cudnn \
      --out "$OUT/bench_train_gpu_cudnn.json" ;;
  s27_model) bench_model 230 --batch-sizes 1 --profile --variants default/xla prefill_cublas/xla \
      prefill_cublas+cublaslt/xla; echo "model exit $?"; date -u +%FT%TZ
    bench_model 110 --batch-sizes 8 --compiler-options default --out "$OUT/bench_model_gpu_b8.json" ;;
  s27_train) bench_train 270 --batch-size 8 16 max --model-overrides remat=False ;;
  s27_sweep) kernel_sweep; var=$(best variant); var=${var:-xla}; ovr=$(best overrides); echo "sweep's best: $var $ovr"
    vs="prefill_cublas/xla prefill_cublas/xla@suffix_key_multiple=16"; [ "$var" != xla ] && vs="$vs prefill_cublas/$var"
    bench_model 240 --batch-sizes 1 --profile --model-overrides $ovr --variants $vs ;;
  s27_h100) bench_model 220 --batch-sizes 1 --profile --model-overrides suffix_attention_block_k=64 \
      suffix_attention_splits=9 suffix_attention_warps=4 --variants prefill_cublas/xla prefill_cublas/pallas:9 ;;
  s27_hlo) bench_model 150 --batch-sizes 1 --runs 10 --variants prefill_cublas/xla --dump-hlo "$OUT/hlo" \
      --out "$OUT/bench_model_gpu_hlo.json"; ls -la "$OUT/hlo" ;;
  s27_keys) bench_model 200 --batch-sizes 1 --runs 10 --profile --variants prefill_cublas/xla \
      prefill_cublas/xla@suffix_key_multiple=8 ;;
  s27_rep) bench_model 150 --batch-sizes 1 8 --compiler-options prefill_cublas default \
      --out "$OUT/bench_model_gpu_rep.json"; echo "model exit $?"
    bench_train 120 --batch-size 20 --model-overrides remat=False --out "$OUT/bench_train_gpu_b20.json" ;;
  s28_layer) timeout "${LAYER_SWEEP_S:-220}" python -m favla.bench.kernels --config favla_full --dtype bfloat16 \
      --kernels layer --runs 10 --out "$OUT/bench_kernels_gpu.json"; echo "kernels exit $?"; date -u +%FT%TZ
    lay=$(python3 -c "import json; b = json.load(open('$OUT/bench_kernels_gpu.json'))['best'].get('layer')
print(','.join(b['model_overrides']) if b else '')" 2>/dev/null); echo "layer sweep's best: ${lay:-none}"
    vs="prefill_cublas/xla prefill_cublas/xla@expert_matmul=pallas"
    [ -n "$lay" ] && vs="$vs prefill_cublas/xla@$lay prefill_cublas/pallas:9@$lay"
    bench_model "${LAYER_MODEL_S:-330}" --batch-sizes 1 --profile --variants $vs ;;
  s28_products) timeout "${PRODUCTS_SWEEP_S:-200}" python -m favla.bench.kernels --config favla_full --dtype bfloat16 \
      --kernels products --runs 10 --out "$OUT/bench_kernels_gpu.json"; echo "kernels exit $?"; date -u +%FT%TZ
    ovr=$(python3 -c "import json; b = json.load(open('$OUT/bench_kernels_gpu.json'))['best']
print(','.join(b.get('products_model_overrides', [])))" 2>/dev/null); echo "products sweep's best: ${ovr:-none}"
    [ -n "$ovr" ] && bench_model "${PRODUCTS_MODEL_S:-200}" --batch-sizes 1 --profile --variants prefill_cublas/xla \
      "prefill_cublas/xla@$ovr" ;;
  s28_check) timeout 200 python -m favla.bench.kernels --config favla_full --dtype bfloat16 --kernels products \
      --runs 5 --profile --check-interpreter --products qkv=32:32:128:1:4:3 qkv=32:32:128:1:4:3+exact \
      qkv=32:16:64:1:4:4 out=32:16:64:4:4:4 out=32:32:128:2:4:3 gate=32:32:128:1:4:3 gate=32:32:64:1:4:6 \
      down=32:32:64:8:4:4 down=32:32:128:4:4:3 --out "$OUT/bench_kernels_gpu.json" ;;
  s28_tune) PYTHONPATH=. timeout 100 python experiments/gpu/qkv_check.py; echo "qkv_check exit $?"; date -u +%FT%TZ
    timeout 250 python -m favla.bench.kernels --config favla_full --dtype bfloat16 --kernels products --runs 5 \
      --profile --products qkv=32:32:128:1:4:5 qkv=32:32:128:1:4:6 qkv=32:16:128:1:4:6 qkv=32:32:256:1:8:4 \
      qkv=32:16:64:1:4:8 qkv=32:64:128:1:8:4 gate=32:16:128:1:4:5 gate=32:32:128:1:4:5 gate=32:16:64:1:4:8 \
      gate=32:64:128:1:8:4 gate=32:32:256:1:8:3 gate=32:16:256:1:4:4 out=32:16:64:4:4:6 out=32:16:128:4:4:4 \
      out=32:16:64:8:4:4 out=32:32:64:8:4:4 down=32:32:64:8:4:6 down=32:16:64:8:4:4 down=32:32:128:8:4:4 \
      down=32:16:128:8:4:4 down=32:32:64:16:4:4 --out "$OUT/bench_kernels_gpu.json" ;;
  s28_pure) PYTHONPATH=. timeout 60 python experiments/gpu/qkv_check.py; echo "qkv_check exit $?"; date -u +%FT%TZ
    timeout 150 python -m favla.bench.kernels --config favla_full --dtype bfloat16 --kernels products --runs 5 \
      --profile --check-interpreter --out "$OUT/bench_kernels_gpu.json"; echo "kernels exit $?"; date -u +%FT%TZ
    ovr=$(python3 -c "import json; b = json.load(open('$OUT/bench_kernels_gpu.json'))['best']
print(','.join(b.get('products_model_overrides', [])))" 2>/dev/null); echo "products sweep's best: ${ovr:-none}"
    [ -n "$ovr" ] && bench_model "${PRODUCTS_MODEL_S:-220}" --batch-sizes 1 --profile --variants prefill_cublas/xla \
      "prefill_cublas/xla@$ovr" ;;
  s28_fix) PYTHONPATH=. timeout 60 python experiments/gpu/qkv_check.py; echo "qkv_check exit $?"; date -u +%FT%TZ
    timeout 120 python -m favla.bench.kernels --config favla_full --dtype bfloat16 --kernels products --runs 5 \
      --profile --check-interpreter --products qkv=32:16:128:1:4:4 qkv=32:16:64:1:4:4 qkv=32:32:128:1:4:3 \
      out=32:32:64:8:4:4 out=32:16:64:4:4:6 gate=32:32:64:1:4:6 gate=32:32:64:1:4:8 gate=32:64:64:1:4:6 \
      gate=32:32:128:1:4:6 down=32:32:128:8:4:4 down=32:32:64:8:4:6 down=32:16:128:16:4:4 \
      --out "$OUT/bench_kernels_gpu.json"; echo "kernels exit $?"; date -u +%FT%TZ
    ovr=$(python3 -c "import json; b = json.load(open('$OUT/bench_kernels_gpu.json'))['best']
print(','.join(b.get('products_model_overrides', [])))" 2>/dev/null); echo "products sweep's best: ${ovr:-none}"
    [ -n "$ovr" ] && bench_model "${FIX_MODEL_S:-280}" --batch-sizes 1 --profile --model-overrides \
      suffix_attention_splits=9 --variants prefill_cublas/xla "prefill_cublas/xla@$ovr" "prefill_cublas/pallas:9@$ovr" ;;
  s28_final) PYTHONPATH=. timeout 40 python experiments/gpu/qkv_check.py; echo "qkv_check exit $?"; date -u +%FT%TZ
    bench_model "${FINAL_MODEL_S:-300}" --batch-sizes 1 --profile --variants prefill_cublas/xla \
      prefill_cublas/xla@prefill_token_multiple=1 "prefill_cublas/xla@expert_matmul=pallas,expert_qkv_tile=32:16:128:1:4:4,expert_out_tile=32:32:64:8:4:4,expert_gate_tile=xla,expert_down_tile=32:32:64:8:4:6" ;;
  s28_pad) bench_model "${PAD_MODEL_S:-230}" --batch-sizes 1 --runs 15 --variants prefill_cublas/xla \
      prefill_cublas/xla@prefill_token_multiple=1 ;;
  s29_persist) timeout "${PERSIST_S:-150}" python -m favla.bench.kernels --config favla_full --dtype bfloat16 \
      --kernels persistent --profile --runs 10 ${PERSIST_CONFIGS:+--persistent $PERSIST_CONFIGS} \
      --out "$OUT/bench_kernels_gpu.json"; echo "kernels exit $?"; date -u +%FT%TZ
    [ -z "${PERSIST_ONLY:-}" ] && bench_model "${PAD_MODEL_S:-230}" --batch-sizes 1 --runs 15 \
      --variants prefill_cublas/xla prefill_cublas/xla@prefill_token_multiple=1 ;;
  s30_step) timeout "${STEP_S:-240}" python -m favla.bench.kernels --config favla_full --dtype bfloat16 \
      --kernels persistent step --profile --runs 10 \
      --persistent ${PERSIST_CONFIGS:-16:128:4:3:0 16:128:4:3:0:no_barrier 16:128:4:3:0:barriers} \
      --step ${STEP_CONFIGS:-16:128:32:16:4:3:0 16:128:32:16:4:3:0:1:0 16:128:32:16:4:3:0:4 16:128:32:16:4:3:66} \
      ${STEP_SKIP:+--step-skip $STEP_SKIP} \
      --out "$OUT/bench_kernels_gpu.json"; echo "kernels exit $?"; date -u +%FT%TZ
    # the model with the fastest step config whose barriers all opened (a broken barrier would spin to its cap at
    # every wait of every denoise call); none healthy: the model part is skipped
    kern=${STEP_MODEL_KERNEL:-$(python3 -c "import json,sys; rs=[r for r in json.load(open(sys.argv[1]))['records']
if r['kernel']=='step' and r['variant']!='xla' and not r.get('skip') and 'us_per_call' in r and not r['counters']['timeouts']
and r['counters']['arrivals']==r['counters']['expected_arrivals']]
print(min(rs, key=lambda r: r.get('busy_us_per_call', r['us_per_call']))['step'] if rs else '')" \
      "$OUT/bench_kernels_gpu.json" 2>/dev/null)}
    echo "step kernel for the model: ${kern:-none healthy}"
    [ -z "${STEP_ONLY:-}" ] && [ -n "$kern" ] && bench_model "${STEP_MODEL_S:-280}" --batch-sizes ${STEP_BATCHES:-1} \
      --runs 15 --variants prefill_cublas/xla "prefill_cublas/xla@expert_step=pallas,expert_step_kernel=$kern" ;;
  s32_first) bench_model 240 --batch-sizes 1 --runs 10 --profile --variants prefill_cublas/xla \
      prefill_cublas/xla@expert_step=pallas ;;
  graphs) bench_model 150 --batch-sizes 1 --compiler-options cuda_graphs ;;
  *) echo "unknown step $step" >&2; exit 2 ;;
esac
echo "$step exit $?"; date -u +%FT%TZ
ls -la "$OUT"
