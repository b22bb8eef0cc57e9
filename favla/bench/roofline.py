"""Measure the two hardware ceilings the floors in ``favla.bench.flops`` are divided by.

- matmul rate: large bf16 matrix products (default 4096^3 and 8192^3, float32 accumulation inside the GEMM, bf16
  out, as the model's own matmuls), random normal operands (never zeros: they can run faster than real data),
  several operand sets rotated; the ceiling is the best median over the sizes. Why several: on an H100 the
  8192^3 product ran at 513 TFLOP/s while the VLM's own gate/up GEMM in prefill ran at ~760 TFLOP/s by kernel time
  (docs/performance.md), so one large square size under-states the rate a shorter GEMM gets.
- HBM bandwidth: a large device-to-device elementwise pass ``y = x + 1`` over a buffer far larger than L2, counting
  bytes read plus bytes written.

Each is jitted, warmed up, then timed with ``block_until_ready`` (host clock after the device is done), a sample
being one call or, for a short product, several enqueued calls per sync; the median over the samples is reported,
with min/max for the spread.

    python -m favla.bench.roofline [--sizes 4096 8192] [--copy-gib 2] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from typing import Any, Callable

import jax
import jax.numpy as jnp

from favla.io import write_text_atomic


def time_fn(fn: Callable[..., Any], args_list: list[tuple], warmup: int = 3, repeats: int = 20,
            per_sync: int = 1) -> dict[str, float]:
    """Median/min/max wall time (ms) per call of ``fn(*args)``; rotates ``args_list``. Each sample enqueues
    ``per_sync`` calls and then waits for the device once (so a short kernel is not dominated by the host sync)."""
    for i in range(warmup):
        jax.block_until_ready(fn(*args_list[i % len(args_list)]))
    times = []
    for i in range(repeats):
        t0 = time.perf_counter()
        outs = [fn(*args_list[(i * per_sync + j) % len(args_list)]) for j in range(per_sync)]
        jax.block_until_ready(outs)
        times.append((time.perf_counter() - t0) * 1e3 / per_sync)
    return {"median_ms": statistics.median(times), "min_ms": min(times), "max_ms": max(times), "n": repeats,
            "calls_per_sync": per_sync}


def matmul_rate(size: int = 8192, dtype=jnp.bfloat16, sets: int = 3, repeats: int = 20) -> dict[str, float]:
    """TFLOP/s of a ``size^3`` matrix product (2 * size^3 FLOPs)."""
    keys = jax.random.split(jax.random.key(0), 2 * sets)
    args = [
        (jax.random.normal(keys[2 * i], (size, size), dtype), jax.random.normal(keys[2 * i + 1], (size, size), dtype))
        for i in range(sets)
    ]
    f = jax.jit(jnp.matmul)
    t = time_fn(f, args, repeats=repeats, per_sync=min(64, max(1, (8192 // size) ** 3)))
    fl = 2.0 * size**3
    return {"size": size, "dtype": jnp.dtype(dtype).name, **t, "tflops": fl / (t["median_ms"] * 1e-3) / 1e12,
            "tflops_best": fl / (t["min_ms"] * 1e-3) / 1e12}


def copy_bandwidth(gib: float = 2.0, sets: int = 2, repeats: int = 20) -> dict[str, float]:
    """TB/s of ``y = x + 1`` over ``gib`` GiB of bf16 (read + write counted)."""
    n = int(gib * 2**30) // 2
    keys = jax.random.split(jax.random.key(1), sets)
    args = [(jax.random.normal(k, (n,), jnp.bfloat16),) for k in keys]
    f = jax.jit(lambda x: x + jnp.asarray(1, x.dtype))
    t = time_fn(f, args, repeats=repeats)
    nbytes = 2.0 * n * 2
    return {"gib": gib, **t, "tb_s": nbytes / (t["median_ms"] * 1e-3) / 1e12,
            "tb_s_best": nbytes / (t["min_ms"] * 1e-3) / 1e12}


def measure(sizes: tuple[int, ...] = (4096, 8192), copy_gib: float = 2.0) -> dict[str, Any]:
    """Both ceilings plus the device's name; ``matmul`` is the size with the best median rate, ``matmul_by_size``
    every size."""
    dev = jax.devices()[0]
    by_size = [matmul_rate(n) for n in sizes]
    return {
        "device": getattr(dev, "device_kind", str(dev)),
        "platform": dev.platform,
        "jax": jax.__version__,
        "matmul": max(by_size, key=lambda r: r["tflops"]),
        "matmul_by_size": by_size,
        "copy": copy_bandwidth(copy_gib),
    }


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description="Measure the bf16 matmul rate and the HBM copy bandwidth")
    parser.add_argument("--sizes", type=int, nargs="+", default=[4096, 8192])
    parser.add_argument("--copy-gib", type=float, default=2.0)
    parser.add_argument("--json", default=None, help="also write the result here")
    args = parser.parse_args(argv)
    res = measure(tuple(args.sizes), args.copy_gib)
    print(f"{res['device']}: matmul {res['matmul']['tflops']:.1f} TFLOP/s (bf16 {res['matmul']['size']}^3, median), "
          f"copy {res['copy']['tb_s']:.3f} TB/s (read+write, median)")
    if args.json:
        write_text_atomic(args.json, json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
