"""Issue 6 experiment: does host-side kernel launching bound the batch-1 action expert, and do CUDA graphs fix it?

The first profile of the fused layout (experiments/results/gpu_inference_2026-12-14/) showed ``GpuExecutable::
ExecuteThunks`` taking ~18 ms of host time per ``denoise`` call (4710 kernels) while the GPU was busy 13.9 ms: the
launches, not the kernels, set the pace. This script compiles prefill / denoise of favla_full (bf16, batch 1, fused
prepared params) under several XLA compiler options in ONE process (params built once, on the device), and times
each, plus the unfused prepared layout as the A/B of ``prepare_inference_params(fuse=...)``.

    python experiments/gpu/flags.py --out $OUT/flags.json
"""

from __future__ import annotations

import argparse
import concurrent.futures
import json
import os
import time
import traceback

import jax
import jax.numpy as jnp
import numpy as np

from favla.bench.model import time_fn
from favla.models import config as mcfg
from favla.models import model
from favla.models.testing import make_obs
from favla.xla_options import compiler_options

VARIANTS = {
    "default": compiler_options("default", "denoise"),
    "graphs_min1": compiler_options("cuda_graphs", "denoise"),
    "graphs_min1_cublas": {**compiler_options("cuda_graphs", "denoise"), "xla_gpu_enable_triton_gemm": False},
}


def timeit(fn, runs=30, warmup=5):
    return time_fn(fn, runs, warmup)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", required=True)
    ap.add_argument("--variants", nargs="*", default=list(VARIANTS))
    ap.add_argument("--budget-s", type=float, default=330)
    a = ap.parse_args()
    t_start = time.perf_counter()
    res = {"device": jax.devices()[0].device_kind, "jax": jax.__version__, "commit": os.environ.get("FAVLA_COMMIT"),
           "runs": {}}

    def save():
        with open(a.out, "w") as f:
            json.dump(res, f, indent=1)

    cfg = mcfg.get_model_config("favla_full", dtype="bfloat16", param_dtype="bfloat16")
    raw = jax.jit(lambda k: model.init_params(cfg, k))(jax.random.key(0))
    fused = jax.jit(lambda p: model.prepare_inference_params(p, cfg))(raw)
    unfused = jax.jit(lambda p: model.prepare_inference_params(p, cfg, fuse=False))(raw)
    del raw
    obs = jax.device_put(make_obs(cfg, 1))
    noise = jax.random.normal(jax.random.key(1), (1, cfg.action_horizon, cfg.action_dim), jnp.float32)
    pre = jax.jit(model.prefill, static_argnums=1)
    den = jax.jit(model.denoise, static_argnums=1)
    cache = pre(fused, cfg, obs)
    ref = np.asarray(den(fused, cfg, cache, obs, noise))
    print(f"[{time.perf_counter() - t_start:6.1f}s] params ready", flush=True)
    jobs = [(v, "fused", VARIANTS[v]) for v in a.variants] + [("default", "unfused", {})]
    trees = {"fused": fused, "unfused": unfused}
    # Lower in turn, compile in parallel (XLA compiles release the GIL; the device host has 16 cores).
    lowered = {}
    for name, layout, opts in jobs:
        p = trees[layout]
        lowered[(name, layout)] = (pre.lower(p, cfg, obs), den.lower(p, cfg, cache, obs, noise), opts)
    t0 = time.perf_counter()

    def comp(key):
        lp, ld, opts = lowered[key]
        return lp.compile(compiler_options=opts or None), ld.compile(compiler_options=opts or None)

    with concurrent.futures.ThreadPoolExecutor(len(jobs)) as pool:
        futs = {k: pool.submit(comp, k) for k in lowered}
    print(f"[{time.perf_counter() - t_start:6.1f}s] compiled {len(jobs)} variants in {time.perf_counter() - t0:.1f}s",
          flush=True)
    for (name, layout), fut in futs.items():
        key = f"{name}/{layout}"
        if time.perf_counter() - t_start > a.budget_s:
            res["runs"][key] = {"skipped": "budget"}
            continue
        p = trees[layout]
        try:
            cp, cd = fut.result()
            r = {"options": {k: str(v) for k, v in lowered[(name, layout)][2].items()},
                 "prefill": timeit(lambda: cp(p, obs)), "denoise": timeit(lambda: cd(p, cache, obs, noise))}
            out = np.asarray(cd(p, cache, obs, noise))
            r["denoise_rel_err_vs_default"] = float(np.linalg.norm(out - ref) / np.linalg.norm(ref))
            cache2 = cp(p, obs)
            r["four_denoise_host_sync"] = timeit(lambda: [np.asarray(cd(p, cache2, obs, noise)) for _ in range(4)],
                                                 runs=10)
            res["runs"][key] = r
            print(f"[{time.perf_counter() - t_start:6.1f}s] {key:>28s} prefill {r['prefill']['median_ms']:7.2f} ms  "
                  f"denoise {r['denoise']['median_ms']:7.2f} ms  4 x denoise (host sync) "
                  f"{r['four_denoise_host_sync']['median_ms']:7.2f} ms  err {r['denoise_rel_err_vs_default']:.1e}",
                  flush=True)
        except Exception:  # noqa: BLE001 - record and go on to the next variant
            res["runs"][key] = {"error": traceback.format_exc()[-3000:]}
            print(key, "failed:", traceback.format_exc()[-600:], flush=True)
        save()
    save()


if __name__ == "__main__":
    main()
