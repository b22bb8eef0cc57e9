"""Model speed benchmark (not a test): prefill, one ``denoise`` call (K Euler steps) and fast–slow cycles.

    python -m favla.bench.model --config favla_small
    python -m favla.bench.model --config favla_full --dtype bfloat16 --batch-sizes 1 8 --out experiments/results/bench_model_h100.json

For every batch size: jit-compile (compile time recorded), warm up, then time ``--runs`` calls of each path with
``block_until_ready`` and report the median (and p10/p90) in milliseconds. Memory: parameter bytes, KV-cache bytes,
XLA's compiled temp/argument/output sizes for each path, and on accelerators the device's peak bytes in use.
Random parameters from ``init_params`` (speed does not depend on the values). ``--dtype bfloat16`` sets both the
compute dtype and the parameter storage dtype (what inference on an accelerator uses).

Results are printed as a table and merged into ``--out`` (JSON list of records; a record with the same
config/dtype/batch/device is replaced) and a Markdown table next to it (``.md``). Each record carries device, jax
version, git commit and date. When ``favla.bench.flops`` is available, the analytical FLOPs of each path and the
achieved GFLOP/s are added.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import gzip
import itertools
import os
import pathlib
import platform
import re
import statistics
import time
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from favla.bench import REPO, device_memory_stat, git_commit, merge_records, quantile, xla_flags
from favla.io import write_bytes_atomic
from favla.models import config as mcfg
from favla.models import model, packing
from favla.models.impl import KERNEL_IMPLS, ImplConfig
from favla.models.testing import make_obs
from favla.xla_options import DEFAULT_PRESET, PRESETS, preset_arg
from favla.xla_options import compiler_options as xla_compiler_options


def time_fn(fn: Callable[[], Any], runs: int, warmup: int) -> dict[str, float]:
    """Median / p10 / p90 wall time (ms) of ``fn()`` + ``block_until_ready`` over ``runs`` calls after ``warmup``."""
    for _ in range(warmup):
        jax.block_until_ready(fn())
    samples = []
    for _ in range(runs):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        samples.append((time.perf_counter() - t0) * 1e3)
    return {"median_ms": statistics.median(samples), "p10_ms": quantile(samples, 0.1),
            "p90_ms": quantile(samples, 0.9), "runs": runs}


def _nbytes(tree) -> int:
    return int(sum(x.size * x.dtype.itemsize for x in jax.tree.leaves(tree)))


def _memory_analysis(compiled) -> dict[str, int] | None:
    try:
        m = compiled.memory_analysis()
    except Exception:  # noqa: BLE001 - not every backend implements it
        return None
    if m is None:
        return None
    keys = ("temp_size_in_bytes", "argument_size_in_bytes", "output_size_in_bytes", "generated_code_size_in_bytes")
    return {k.replace("_size_in_bytes", "_bytes"): int(getattr(m, k, 0)) for k in keys}


def _flops(cfg, b: int) -> dict[str, float] | None:
    try:
        from favla.bench import flops as fl
    except Exception:  # noqa: BLE001 - optional: written by another workstream
        return None
    try:
        return {
            "prefill": fl.prefill_cost(cfg, b).flops,
            "denoise": fl.denoise_cost(cfg, b).flops,
            "cycle": fl.prefill_cost(cfg, b).flops + fl.denoise_cost(cfg, b).flops,
        }
    except Exception:  # noqa: BLE001
        return None


def _time_cycles(prefill, denoise, params, obs, noise, ns, runs, warmup) -> dict[str, dict[str, float]]:
    """One fast–slow cycle as the runtime executes it: a prefill, then ``n`` action-expert calls on the cache, each
    call's actions copied to the host before the next (a control loop acts on them)."""
    import numpy as np

    out = {}
    for n in ns:
        def cycle(n=n):
            cache = prefill(params[0], obs)
            for _ in range(n):
                a = np.asarray(denoise(params[1], cache, obs, noise))
            return a

        out[str(n)] = time_fn(cycle, runs, warmup)
    return out


def bench_one(cfg: mcfg.ModelConfig, b: int, runs: int, warmup: int, params=None, cycle_ns=(1, 4, 8),
              profile: bool = False, compiler_options: str = DEFAULT_PRESET, entry_params: bool = True,
              hlo_prefix: pathlib.Path | None = None, impl: ImplConfig = ImplConfig()) -> dict[str, Any]:
    """Benchmark prefill / denoise / cycle (prefill + n denoise calls) for one config, implementation and batch size.

    ``compiler_options`` names a ``favla.xla_options`` preset applied to both compiles. ``entry_params``: each call
    gets only its part of the tree, norms packed (``model.entry_params``, what the policy runtime passes); False
    passes the whole tree to both. ``hlo_prefix``: also write both compiled programs' optimized HLO text to
    ``<prefix>_prefill.hlo.txt.gz`` / ``_denoise`` (which ops each fused kernel holds, for study off the device).
    """
    if params is None:
        params = model.init_params(cfg, jax.random.key(0))
    whole = params
    if entry_params:
        pp, dp = (model.entry_params(whole, e) for e in model.ENTRIES)
    else:
        pp = dp = whole
    obs = jax.device_put(make_obs(cfg, b))
    noise = jax.random.normal(jax.random.key(1), (b, cfg.action_horizon, cfg.action_dim), jnp.float32)

    prefill_j = jax.jit(model.prefill, static_argnums=1, static_argnames="impl")
    denoise_j = jax.jit(model.denoise, static_argnums=1, static_argnames="impl")

    rec: dict[str, Any] = {"batch_size": b, "compiler_options": compiler_options}
    t0 = time.perf_counter()
    c_prefill = prefill_j.lower(pp, cfg, obs, impl=impl).compile(xla_compiler_options(compiler_options, "prefill"))
    rec["compile_prefill_s"] = time.perf_counter() - t0
    cache = c_prefill(pp, obs)
    t0 = time.perf_counter()
    c_denoise = denoise_j.lower(dp, cfg, cache, obs, noise, impl=impl).compile(xla_compiler_options(compiler_options, "denoise"))
    rec["compile_denoise_s"] = time.perf_counter() - t0
    rec["argument_buffers"] = {"prefill": packing.num_buffers(pp), "denoise": packing.num_buffers(dp)}
    # the optimized HLO text (~12 MB for favla_full's denoise), read once for the profile and the dump
    hlo = ({"prefill": c_prefill.as_text(), "denoise": c_denoise.as_text()}
           if profile or hlo_prefix is not None else {})
    if hlo_prefix is not None:
        rec["hlo_files"] = []
        for entry, text in hlo.items():
            path = hlo_prefix.with_name(f"{hlo_prefix.name}_{entry}.hlo.txt.gz")
            write_bytes_atomic(path, gzip.compress(text.encode()))
            rec["hlo_files"].append(path.name)

    rec["_actions"] = np.asarray(c_denoise(dp, cache, obs, noise))  # for the cross-variant check; not written
    rec["prefill"] = time_fn(lambda: c_prefill(pp, obs), runs, warmup)
    rec["denoise"] = time_fn(lambda: c_denoise(dp, cache, obs, noise), runs, warmup)
    rec["cycles"] = _time_cycles(c_prefill, c_denoise, (pp, dp), obs, noise, sorted({1, *cycle_ns}), runs, warmup)
    rec["cycle"] = rec["cycles"]["1"]
    if profile:
        from favla.bench.profile import profile_calls

        rec["profile"] = {
            "prefill": profile_calls(lambda: c_prefill(pp, obs), "prefill", hlo_text=hlo["prefill"]),
            "denoise": profile_calls(lambda: c_denoise(dp, cache, obs, noise), "denoise", hlo_text=hlo["denoise"]),
        }
    rec["memory"] = {
        "params_bytes": _nbytes(whole),
        "kv_cache_bytes": _nbytes((cache.k, cache.v)),
        "prefill_compiled": _memory_analysis(c_prefill),
        "denoise_compiled": _memory_analysis(c_denoise),
        "device_peak_bytes": device_memory_stat("peak_bytes_in_use"),
    }
    fl = _flops(cfg, b)
    if fl:
        rec["flops"] = fl
        rec["achieved_gflops_s"] = {k: fl[k] / (rec[k]["median_ms"] * 1e-3) / 1e9 for k in fl}
    return rec


def _record_key(r: dict[str, Any]) -> tuple:
    return (r["config"], r["dtype"], r["batch_size"], r["device"], r.get("params_layout"), r.get("xla_flags"),
            r.get("compiler_options", "default"), r.get("suffix_attention", "xla"))


def write_results(records: list[dict[str, Any]], out: pathlib.Path) -> None:
    """Merge ``records`` into the JSON list at ``out`` and rewrite the Markdown table next to it (atomic)."""
    merge_records(out, records, _record_key, markdown_table)


def markdown_table(records: list[dict[str, Any]]) -> str:
    lines = [
        "# Model latency (`python -m favla.bench.model`)",
        "",
        "Median over timed runs after warm-up, `block_until_ready`; denoise = one call of K Euler steps; "
        "cycle n = prefill + n denoise calls, each call's actions copied to the host before the next (a control "
        "loop); cycle = cycle n=1.",
        "",
        "| config | dtype | layout | compiler options | suffix attention | device | batch | prefill ms | denoise ms | "
        "cycle ms | cycle n=1/4/8 ms | params MB | KV cache MB | XLA flags | commit | date |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in records:
        m = r["memory"]
        cyc = r.get("cycles") or {}
        cyc_s = " / ".join(f"{cyc[k]['median_ms']:.1f}" for k in sorted(cyc, key=int)) if cyc else "-"
        lines.append(
            f"| {r['config']} | {r['dtype']} | {r.get('params_layout', '-')} | {r.get('compiler_options', 'default')} | "
            f"{r.get('suffix_attention', 'xla')} | {r['device']} | {r['batch_size']} | "
            f"{r['prefill']['median_ms']:.2f} | {r['denoise']['median_ms']:.2f} | {r['cycle']['median_ms']:.2f} | "
            f"{cyc_s} | {m['params_bytes'] / 1e6:.1f} | {m['kv_cache_bytes'] / 1e6:.2f} | "
            f"{r.get('xla_flags') or '-'} | {r.get('commit')} | {r['date'][:10]} |"
        )
    return "\n".join(lines) + "\n"


def parse_args(argv: list[str] | None = None) -> tuple[argparse.Namespace, list[tuple[str, tuple[str, str, int, str]]]]:
    """The command line, and the (preset, denoise variant) pairs it asks for, in timing order."""
    parser = argparse.ArgumentParser(description="FAVLA model latency benchmark")
    parser.add_argument("--config", default="favla_small")
    parser.add_argument("--dtype", choices=mcfg.DTYPES, default=None, help="compute + param dtype (default: config's)")
    parser.add_argument("--batch-sizes", type=int, nargs="+", default=[1, 8])
    parser.add_argument("--runs", type=int, default=20)
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--denoise-steps", type=int, default=None, help="override num_denoise_steps (default 10)")
    parser.add_argument("--out", default=None, help="JSON path (default experiments/results/bench_model_<platform>.json)")
    parser.add_argument("--no-write", action="store_true")
    parser.add_argument("--raw-params", action="store_true",
                        help="time the stacked training layout instead of model.prepare_inference_params (the default)")
    parser.add_argument("--whole-params", action="store_true",
                        help="pass the whole params tree to prefill and denoise instead of each one's packed part "
                             "(model.entry_params; the default, as the policy runtime does)")
    parser.add_argument("--no-fuse", action="store_true",
                        help="prepared layout without fused [in, out] projections (prepare_inference_params fuse=False)")
    parser.add_argument("--cycle-n", type=int, nargs="*", default=[1, 4, 8],
                        help="action-expert calls per cycle to time (prefill + n denoise calls)")
    parser.add_argument("--compiler-options", nargs="+", default=[DEFAULT_PRESET], type=preset_arg,
                        help=f"favla.xla_options presets to time, each at every batch size: {sorted(PRESETS)}, or "
                             "several joined by '+' (prefill_no_graphs+pdl)")
    parser.add_argument("--suffix-attention", nargs="+", default=[_suffix_attention("xla")], type=_suffix_attention,
                        help="denoise variants, each timed at every preset and batch size: the attention over the KV "
                             "cache as xla, pallas or pallas:SPLITS (favla.kernels.cached_attention), optionally "
                             "+adapter (the force adapter as favla.kernels.adapter_kernel), e.g. xla pallas:4 "
                             "pallas:4+adapter; variants after the first also record their actions' largest "
                             "difference from the first's")
    parser.add_argument("--variants", nargs="+", default=None, type=_variant, metavar="PRESET/ATTENTION",
                        help="explicit (preset, denoise variant) pairs to time, in order, instead of every "
                             "--compiler-options x --suffix-attention combination, e.g. default/xla "
                             "prefill_no_graphs/pallas:4+adapter; @FIELD=VALUE[,...] adds ModelConfig overrides "
                             "for that variant alone (default/xla@suffix_key_multiple=1); the first pair is the "
                             "reference for actions")
    parser.add_argument("--model-overrides", nargs="*", default=(),
                        help="ModelConfig fields as key=value, e.g. the kernels' tuning from favla.kernels.bench "
                             "(suffix_attention_block_k=32 adapter_block_d=64)")
    parser.add_argument("--profile", action="store_true",
                        help="also record a kernel summary of prefill and denoise (favla.bench.profile)")
    parser.add_argument("--dump-hlo", type=pathlib.Path, metavar="DIR",
                        help="write each variant's compiled prefill and denoise HLO (gzipped text) into DIR")
    args = parser.parse_args(argv)
    if args.variants is not None and (args.compiler_options != [DEFAULT_PRESET]
                                      or args.suffix_attention != [_suffix_attention("xla")]):
        parser.error("--variants replaces --compiler-options and --suffix-attention; give one or the other")
    return args, args.variants or [(o, a, {})
                                   for a, o in itertools.product(args.suffix_attention, args.compiler_options)]


def main(argv: list[str] | None = None) -> list[dict[str, Any]]:
    """Time prefill, ``denoise`` and fast-slow cycles for each variant and batch size; print a table, write JSON."""
    args, variants = parse_args(argv)

    from favla.cache import enable_compilation_cache

    enable_compilation_cache()
    overrides: dict[str, Any] = {}
    if args.dtype:
        overrides.update(dtype=args.dtype, param_dtype=args.dtype)
    if args.denoise_steps:
        overrides["num_denoise_steps"] = args.denoise_steps
    from favla.training.config import parse_overrides

    overrides.update(parse_overrides(tuple(args.model_overrides)))
    cfg, base_impl = mcfg.get_configs(args.config, **overrides)
    dev = jax.devices()[0]
    common = {
        "config": args.config,
        "dtype": cfg.dtype,
        "num_denoise_steps": cfg.num_denoise_steps,
        "device": f"{dev.platform}:{getattr(dev, 'device_kind', '')}",
        "host": platform.node(),
        "cpu_count": os.cpu_count(),
        "load_avg_1min_at_start": os.getloadavg()[0],  # the CPU is shared: high load inflates CPU timings
        "jax_version": jax.__version__,
        "xla_flags": xla_flags(),
        "commit": git_commit(),
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
    }
    if jax.default_backend() == "cpu":
        params = model.init_params(cfg, jax.random.key(0))  # eager init: NumPy draws, no RNG compiles
    else:  # on the device: seconds instead of a minute of NumPy draws for the full model
        params = jax.jit(lambda k: model.init_params(cfg, k))(jax.random.key(0))
    if not args.raw_params:
        # What a policy should run: LoRA merged, weights in the compute dtype, per-layer lists (docs/performance.md)
        prep = lambda p: model.prepare_inference_params(p, cfg, fuse=not args.no_fuse, impl=base_impl)  # noqa: E731
        params = prep(params) if jax.default_backend() == "cpu" else jax.jit(prep)(params)
    common["params_layout"] = ("stacked" if args.raw_params else ("prepared" if args.no_fuse else "prepared_fused")) \
        + ("" if args.whole_params else "+entry")
    out = pathlib.Path(args.out or REPO / "experiments" / "results" / f"bench_model_{dev.platform}.json")
    records = []
    print(f"{'config':>14s} {'dtype':>9s} {'b':>3s} {'prefill ms':>11s} {'denoise ms':>11s} {'cycle ms':>9s} "
          f"{'compile s':>9s}  device={common['device']}")
    first_actions: dict[int, np.ndarray] = {}  # per batch size: the first variant timed
    for (opt_name, (label, impl, splits, adapter), vover), b in itertools.product(variants, args.batch_sizes):
        vcfg, vimpl = mcfg.get_configs(args.config, **{**overrides, **vover}) if vover else (cfg, base_impl)
        vimpl = dataclasses.replace(vimpl, suffix_attention=impl, suffix_attention_splits=splits, adapter_impl=adapter)
        if vover:
            label = label + "@" + ",".join(f"{k}={v}" for k, v in vover.items())
        if vimpl.expert_step == "pallas" and not args.raw_params and not args.no_fuse:
            from favla.kernels import expert_step

            lay = expert_step.layout(vimpl.expert_step_kernel_spec)
            if lay not in params.get("expert_step", {}):  # the step kernel's weights, once, as prepare does
                stacked = jax.jit(expert_step.stack_weights, static_argnums=1)(params["expert"]["layers"], lay)
                params = {**params, "expert_step": {**params.get("expert_step", {}), lay: stacked}}
        try:
            hlo = None  # write_bytes_atomic creates the directory
            if args.dump_hlo is not None:
                hlo = args.dump_hlo / re.sub(r"[^\w.=@+-]", "_", f"{args.config}_b{b}_{opt_name}_{label}")
            one = bench_one(vcfg, b, args.runs, args.warmup, params, tuple(args.cycle_n), args.profile, opt_name,
                            entry_params=not args.whole_params, hlo_prefix=hlo, impl=vimpl)
        except Exception as e:  # a kernel or an option this backend rejects: report it, time the other variants
            if impl == "xla" and adapter == "xla" and opt_name in ("default", DEFAULT_PRESET):
                raise
            print(f"variant {opt_name}/{label}, batch {b}: FAILED {type(e).__name__}: "
                  f"{str(e)[:2000]}", flush=True)
            continue
        rec = {**common, "suffix_attention": label, **({"variant_overrides": vover} if vover else {}), **one}
        actions = rec.pop("_actions")
        ref = first_actions.setdefault(b, actions)
        if ref is not actions:
            rec["actions_max_abs_diff_vs_first_variant"] = float(np.max(np.abs(actions - ref)))
        records.append(rec)
        cyc = "  ".join(f"n{k}={v['median_ms']:.1f}" for k, v in rec["cycles"].items())
        print(f"{args.config:>14s} {cfg.dtype:>9s} {b:>3d} {rec['prefill']['median_ms']:>11.2f} "
              f"{rec['denoise']['median_ms']:>11.2f} {rec['cycle']['median_ms']:>9.2f} "
              f"{rec['compile_prefill_s'] + rec['compile_denoise_s']:>9.1f}  cycles ms: {cyc}  [{opt_name}, {label}]"
              + (f" actions vs first variant: max |diff| {rec['actions_max_abs_diff_vs_first_variant']:.3g}"
                 if "actions_max_abs_diff_vs_first_variant" in rec else ""),
              flush=True)
        if "profile" in rec:
            from favla.bench.profile import gpu_summary_lines

            for path, prof in rec["profile"].items():
                for line in gpu_summary_lines(prof, path):
                    print(line, flush=True)
        if not args.no_write:  # after every record: a run cut short by a time limit keeps what it measured
            write_results(records, out)
    if not args.no_write:
        print(f"wrote {out} and {out.with_suffix('.md')}")
    return records


def _variant(value: str) -> tuple[str, tuple[str, str, int, str], dict[str, Any]]:
    """``PRESET/ATTENTION[@FIELD=VALUE,...]`` -> (preset, :func:`_suffix_attention`'s tuple, ModelConfig /
    ImplConfig overrides of this variant alone)."""
    spec, at, fields = value.partition("@")
    preset, slash, attention = spec.partition("/")
    if not slash or (at and not fields):
        raise argparse.ArgumentTypeError(f"--variants: {value!r}; expected PRESET/ATTENTION[@FIELD=VALUE,...], e.g. "
                                         "default/xla, prefill_no_graphs+pdl/pallas:4+adapter or "
                                         "default/xla@suffix_key_multiple=1")
    from favla.training.config import parse_overrides

    try:
        overrides = parse_overrides(tuple(fields.split(","))) if at else {}
        if overrides:
            mcfg.get_configs("favla_tiny", **overrides)  # unknown or invalid fields fail here, not mid-run
    except (TypeError, ValueError) as e:
        raise argparse.ArgumentTypeError(f"--variants: {value!r}: {e}") from e
    return preset_arg(preset), _suffix_attention(attention), overrides


def _suffix_attention(value: str) -> tuple[str, str, int, str]:
    """``ATTENTION[:SPLITS][+adapter]`` -> (label, suffix_attention, splits, adapter_impl)."""
    spec, plus, extra = value.partition("+")
    impl, _, splits = spec.partition(":")
    if (impl not in KERNEL_IMPLS or (splits and not splits.isdigit()) or (impl == "xla" and splits)
            or (plus and extra != "adapter")):
        raise argparse.ArgumentTypeError(f"--suffix-attention: {value!r}; expected xla, pallas or pallas:SPLITS, "
                                         "optionally followed by +adapter")
    splits_n = int(splits or 1)
    label = (impl if impl == "xla" else f"{impl}:{splits_n}") + ("+adapter" if plus else "")
    return label, impl, splits_n, "pallas" if plus else "xla"


if __name__ == "__main__":
    main()
