"""Device call 1: ceilings, baseline and candidate variants of prefill / denoise / cycle at favla_full bf16, a
profile of the baseline and the best variant, and (time permitting) LoRA training throughput at batch 8.

    PYTHONUNBUFFERED=1 python experiments/gpu/call1.py   (writes under $OUT)

Compiles are done ahead of time in a thread pool (XLA compiles in parallel; the autotuner shares the GPU, so its
choices can be noisier than in a lone compile). Every phase writes its results at once, so a timeout keeps them.
"""

from __future__ import annotations

import concurrent.futures as cf
import glob
import gzip
import json
import os
import statistics
import sys
import time
import traceback

sys.path.insert(0, os.getcwd())

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from experiments.gpu import variants as V  # noqa: E402
from favla.bench import flops, roofline  # noqa: E402
from favla.models import config as mcfg  # noqa: E402
from favla.models import model, testing  # noqa: E402

OUT = os.environ.get("OUT", "/tmp/out")
os.makedirs(OUT, exist_ok=True)
T0 = time.time()
BUDGET = float(os.environ.get("BUDGET_S", "540"))
RES: dict = {"phases": {}}


def elapsed() -> float:
    return time.time() - T0


def save() -> None:
    with open(f"{OUT}/call1.json", "w") as f:
        json.dump(RES, f, indent=1, default=str)


def log(*a) -> None:
    print(f"[{elapsed():6.1f}s]", *a, flush=True)


def peak() -> float:
    try:
        return jax.devices()[0].memory_stats()["peak_bytes_in_use"] / 2**30
    except Exception:  # noqa: BLE001
        return float("nan")


def timeit(fn, runs=20, warmup=3):
    for _ in range(warmup):
        jax.block_until_ready(fn())
    ts = []
    for _ in range(runs):
        t = time.perf_counter()
        jax.block_until_ready(fn())
        ts.append((time.perf_counter() - t) * 1e3)
    ts.sort()
    return {"median_ms": statistics.median(ts), "min_ms": ts[0], "max_ms": ts[-1], "p90_ms": ts[int(0.9 * len(ts))]}


# ------------------------------------------------------------------------------------------------ profile parsing
def summarize_trace(log_dir: str, top: int = 40) -> dict:
    files = glob.glob(f"{log_dir}/**/perfetto_trace.json.gz", recursive=True)
    if not files:
        return {"error": "no perfetto trace"}
    d = json.load(gzip.open(files[0]))
    ev = d["traceEvents"] if isinstance(d, dict) else d
    pname = {e["pid"]: e["args"]["name"] for e in ev if e.get("ph") == "M" and e.get("name") == "process_name"}
    gpu_pids = set(pname)  # every process: the GPU streams and the host threads (launch gaps)
    out = {"processes": pname}
    for pid in gpu_pids:
        xs = [e for e in ev if e.get("ph") == "X" and e["pid"] == pid]
        if not xs:
            continue
        agg: dict[str, list] = {}
        for e in xs:
            a = agg.setdefault(e["name"], [0, 0.0])
            a[0] += 1
            a[1] += float(e.get("dur", 0))
        tids = {}
        for e in xs:
            tids.setdefault(e["tid"], []).append(e)
        per_tid = {}
        for tid, es in tids.items():
            es.sort(key=lambda e: e["ts"])
            span = es[-1]["ts"] + es[-1].get("dur", 0) - es[0]["ts"]
            busy = sum(e.get("dur", 0) for e in es)
            per_tid[str(tid)] = {"n": len(es), "span_us": span, "busy_us": busy}
        tot = sum(a[1] for a in agg.values())
        rows = sorted(agg.items(), key=lambda kv: -kv[1][1])[:top]
        out[pname[pid]] = {
            "total_us": tot,
            "n_events": len(xs),
            "per_thread": per_tid,
            "top": [{"name": k[:160], "count": c, "us": u, "frac": u / tot if tot else 0} for k, (c, u) in rows],
        }
    return out


def profile(fn, name: str, n: int = 2) -> dict:
    d = f"/tmp/trace_{name}"
    jax.block_until_ready(fn())
    with jax.profiler.trace(d, create_perfetto_trace=True):
        for _ in range(n):
            jax.block_until_ready(fn())
    s = summarize_trace(d)
    s["calls"] = n
    return s


# -------------------------------------------------------------------------------------------------------- phases
def phase_roofline():
    r = roofline.measure((int(os.environ.get("ROOF_SIZE", "8192")),), float(os.environ.get("ROOF_GIB", "2")))
    RES["roofline"] = r
    log(f"roofline: {r['device']} matmul {r['matmul']['tflops']:.1f} TFLOP/s, copy {r['copy']['tb_s']:.3f} TB/s")
    save()
    return r


def main():
    log("devices", jax.devices(), "jax", jax.__version__)
    RES["device"] = str(jax.devices()[0].device_kind)
    r = phase_roofline()
    tf, bw = r["matmul"]["tflops"], r["copy"]["tb_s"]

    CONFIG = os.environ.get("CONFIG", "favla_full")
    cfg = mcfg.get_model_config(CONFIG, dtype="bfloat16", param_dtype="bfloat16", lora=True)
    RES["floors"] = flops.report(cfg, [1, 8], tf, bw)
    save()
    t = time.time()
    params = jax.jit(model.init_params, static_argnums=0)(cfg, jax.random.key(0))
    jax.block_until_ready(params)
    log(f"init params {time.time() - t:.1f}s, peak {peak():.1f} GiB")

    obs = {b: testing.make_obs(cfg, b, seed=b) for b in (1, 8)}
    noise = {b: jax.random.normal(jax.random.key(b), (b, cfg.action_horizon, cfg.action_dim)) for b in (1, 8)}
    pre_base = jax.jit(model.prefill, static_argnums=1)
    cache = {b: pre_base(params, cfg, obs[b]) for b in (1, 8)}
    jax.block_until_ready(cache)
    log("base caches ready")

    vs = {v.name: v for v in [
        V.Variant("base"),
        V.Variant("unstack_merge", unroll=False, unstack=True, merge_lora=True),  # layers python-unrolled,
        # Euler steps still a fori_loop
        V.Variant("full_unroll_nomerge", unroll=True, unstack=True),
        V.Variant("unroll_stacked", unroll=True),  # scan(unroll=True) over the stacked params, Euler unrolled
        V.Variant("full_unroll", unroll=True, unstack=True, merge_lora=True),
        V.Variant("full_unroll_cudnn", unroll=True, unstack=True, merge_lora=True, attn="cudnn"),
    ]}
    # which (variant, path, batch) to build
    jobs = [("base", "prefill", 1), ("base", "denoise", 1), ("base", "prefill", 8), ("base", "denoise", 8),
            ("unstack_merge", "prefill", 1), ("unstack_merge", "denoise", 1),
            ("full_unroll_nomerge", "denoise", 1), ("unroll_stacked", "denoise", 1), ("unroll_stacked", "prefill", 1),
            ("full_unroll", "denoise", 1),
            ("full_unroll_cudnn", "prefill", 1), ("full_unroll_cudnn", "denoise", 1),
            ("full_unroll", "denoise", 8),
            ("full_unroll_cudnn", "prefill", 8), ("full_unroll_cudnn", "denoise", 8)]
    if os.environ.get("JOBSET") == "short":  # one short call: the decisive comparisons only
        jobs = [("base", "prefill", 1), ("base", "denoise", 1), ("base", "prefill", 8), ("base", "denoise", 8),
                ("unroll_stacked", "denoise", 1), ("unroll_stacked", "prefill", 1),
                ("full_unroll", "denoise", 1), ("full_unroll_nomerge", "denoise", 1),
                ("full_unroll_cudnn", "prefill", 1), ("full_unroll_cudnn", "denoise", 1),
                ("full_unroll", "denoise", 8)]
        vs.pop("unstack_merge")
    vparams = {}
    prepared = {}  # variants with the same (unstack, merge_lora) share one parameter copy
    for name, v in vs.items():
        key = (v.unstack, v.merge_lora)
        if key not in prepared:
            prepared[key] = params if key == (False, False) else V.prepare_params(params, cfg, v)
        vparams[name] = prepared[key]
    # float32-stored params with bf16 compute (what a policy gets if it keeps a training checkpoint's f32 params)
    cfg32 = mcfg.get_model_config(CONFIG, dtype="bfloat16", param_dtype="float32", lora=True)
    vs["base_f32params"] = V.Variant("base_f32params")
    vparams["base_f32params"] = jax.tree.map(lambda a: a.astype(jnp.float32), params)
    jobs += [("base_f32params", "denoise", 1)] + ([("base_f32params", "prefill", 1)] if os.environ.get("JOBSET") != "short" else [])
    cfgs = {n: (cfg32 if n == "base_f32params" else cfg) for n in vs}
    jax.block_until_ready(vparams)
    log(f"variant params ready, peak {peak():.1f} GiB")

    lowered = {}
    for name, path, b in jobs:
        v = vs[name]
        try:
            with V.patched(v):
                if path == "prefill":
                    lowered[(name, path, b)] = jax.jit(model.prefill, static_argnums=1).lower(
                        vparams[name], cfgs[name], obs[b])
                else:
                    lowered[(name, path, b)] = jax.jit(model.denoise, static_argnums=1).lower(
                        vparams[name], cfgs[name], cache[b], obs[b], noise[b])
        except Exception as e:  # noqa: BLE001
            RES.setdefault("errors", {})[f"{name}/{path}/{b}"] = f"lower: {type(e).__name__}: {e}"[:2000]
            log("lower failed", name, path, b, type(e).__name__, str(e)[:300])
    log(f"lowered {len(lowered)} jobs")

    def comp(key):
        t = time.time()
        c = lowered[key].compile()
        return key, c, time.time() - t

    compiled, ctime = {}, {}
    if os.environ.get("SMOKE"):
        lowered = {k: v for k, v in lowered.items() if k[0] in ("base", "full_unroll_cudnn", "base_f32params") and k[2] == 1}
    with cf.ThreadPoolExecutor(max_workers=int(os.environ.get("COMPILE_WORKERS", "8"))) as ex:
        futs = [ex.submit(comp, k) for k in lowered]
        for f in cf.as_completed(futs):
            try:
                key, c, dt = f.result()
                compiled[key], ctime[key] = c, dt
                log("compiled", key, f"{dt:.1f}s")
            except Exception as e:  # noqa: BLE001
                log("compile failed", type(e).__name__, str(e)[:300])
                RES.setdefault("errors", {})[f"compile{len(RES.get('errors', {}))}"] = str(e)[:2000]
    RES["compile_s"] = {"/".join(map(str, k)): v for k, v in ctime.items()}
    save()

    # ---- timing + correctness against base
    ref = {}
    timings = {}
    for key in jobs:
        if key not in compiled:
            continue
        name, path, b = key
        c = compiled[key]
        p = vparams[name]
        try:
            if path == "prefill":
                fn = lambda c=c, p=p, b=b: c(p, obs[b])  # noqa: E731
                out = fn()
                val = out.k.astype(jnp.float32)
            else:
                fn = lambda c=c, p=p, b=b: c(p, cache[b], obs[b], noise[b])  # noqa: E731
                out = fn()
                val = out
            rk = (path, b)
            if name == "base":
                ref[rk] = val
                err = 0.0
            else:
                err = float(jnp.linalg.norm(val - ref[rk]) / jnp.linalg.norm(ref[rk])) if rk in ref else None
            tm = timeit(fn)
            tm["rel_err_vs_base"] = err
            tm["memory"] = {k: getattr(c.memory_analysis(), k, None) for k in
                            ("temp_size_in_bytes", "argument_size_in_bytes", "output_size_in_bytes")}
            timings["/".join(map(str, key))] = tm
            log(f"{name:>22s} {path:>8s} b={b}: {tm['median_ms']:8.3f} ms (min {tm['min_ms']:.3f}) err {err}")
        except Exception as e:  # noqa: BLE001
            log("run failed", key, type(e).__name__, str(e)[:300])
            RES.setdefault("errors", {})["/".join(map(str, key))] = f"run: {type(e).__name__}: {e}"[:2000]
    RES["timings"] = timings
    RES["peak_gib_after_inference"] = peak()
    save()

    # ---- pick best prefill / denoise variants at b=1
    def best(path):
        cands = [(timings[f"{n}/{path}/1"]["median_ms"], n) for n in vs if f"{n}/{path}/1" in timings
                 and (timings[f"{n}/{path}/1"]["rel_err_vs_base"] or 0) < 5e-2]
        return min(cands)[1] if cands else "base"

    bp, bd = best("prefill"), best("denoise")
    RES["best"] = {"prefill": bp, "denoise": bd}
    log("best", RES["best"])

    # ---- cycles (prefill + n denoise), base and best, b=1 and 8
    cyc = {}
    for label, (pn, dn) in {"base": ("base", "base"), "best": (bp, bd)}.items():
        for b in (1, 8):
            if elapsed() > BUDGET - 60:
                log("skipping cycles: out of time")
                break
            kp, kd = (pn, "prefill", b), (dn, "denoise", b)
            if kp not in compiled or kd not in compiled:
                continue
            cp, cd, pp, pd = compiled[kp], compiled[kd], vparams[pn], vparams[dn]
            for n in (1, 4, 8):
                def run_async(cp=cp, cd=cd, pp=pp, pd=pd, n=n, b=b):
                    c = cp(pp, obs[b])
                    a = None
                    for _ in range(n):
                        a = cd(pd, c, obs[b], noise[b])
                    return a

                def run_sync(cp=cp, cd=cd, pp=pp, pd=pd, n=n, b=b):
                    # the control loop: every re-plan's actions come back to the host before the next one
                    c = cp(pp, obs[b])
                    a = None
                    for _ in range(n):
                        a = np.asarray(cd(pd, c, obs[b], noise[b]))
                    return a

                cyc[f"{label}/{b}/n{n}/async"] = timeit(run_async, runs=10, warmup=2)
                cyc[f"{label}/{b}/n{n}/sync"] = timeit(run_sync, runs=10, warmup=2)
                log(f"cycle {label} b={b} n={n}: async {cyc[f'{label}/{b}/n{n}/async']['median_ms']:.2f} "
                    f"sync {cyc[f'{label}/{b}/n{n}/sync']['median_ms']:.2f} ms")
    RES["cycles"] = cyc
    save()

    # ---- profiles
    prof = {}
    for key in [("base", "prefill", 1), ("base", "denoise", 1), (bp, "prefill", 1), (bd, "denoise", 1)]:
        tag = "/".join(map(str, key))
        if key not in compiled or tag in prof or elapsed() > BUDGET - 20:
            continue
        name, path, b = key
        c, p = compiled[key], vparams[name]
        fn = (lambda c=c, p=p: c(p, obs[1])) if path == "prefill" else (lambda c=c, p=p: c(p, cache[1], obs[1], noise[1]))
        try:
            prof[tag] = profile(fn, tag.replace("/", "_"))
            log("profiled", tag)
        except Exception as e:  # noqa: BLE001
            prof[tag] = {"error": f"{type(e).__name__}: {e}"[:1000]}
    with open(f"{OUT}/profiles.json", "w") as f:
        json.dump(prof, f, indent=1)
    # HLO of the base denoise (op mix) for reading offline
    try:
        with gzip.open(f"{OUT}/hlo_base_denoise_b1.txt.gz", "wt") as f:
            f.write(compiled[("base", "denoise", 1)].as_text())
        with gzip.open(f"{OUT}/hlo_best_denoise_b1.txt.gz", "wt") as f:
            f.write(compiled[(bd, "denoise", 1)].as_text())
    except Exception as e:  # noqa: BLE001
        log("hlo dump failed", e)
    save()

    RES["elapsed_s"] = elapsed()
    save()
    log("done")


if __name__ == "__main__":
    try:
        main()
    except Exception:  # noqa: BLE001
        RES.setdefault("errors", {})["main"] = traceback.format_exc()[-5000:]
        save()
        raise
