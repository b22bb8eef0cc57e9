"""Benchmarks: analytical FLOPs/bytes (flops), hardware ceilings (roofline), model and training speed.

Shared record helpers: :func:`git_commit` (the commit a record is stamped with), :func:`xla_flags`,
:func:`host_info`, :func:`quantile` and :func:`device_memory_stat`.
"""

from __future__ import annotations

import os
import pathlib
import subprocess

REPO = pathlib.Path(__file__).resolve().parents[2]


def git_commit() -> str | None:
    """HEAD's short hash, plus " + uncommitted changes" when the code (``favla/``, ``sim_tasks/``, ``configs/``)
    differs from it; ``FAVLA_COMMIT`` overrides it (a copied tree on a remote machine may carry a stale .git)."""
    if os.environ.get("FAVLA_COMMIT"):
        return os.environ["FAVLA_COMMIT"]
    try:
        r = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=REPO, capture_output=True, text=True,
                           timeout=10)
        dirty = subprocess.run(["git", "status", "--porcelain", "--", "favla", "sim_tasks", "configs"], cwd=REPO,
                               capture_output=True, text=True, timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return None
    commit = r.stdout.strip()
    return (commit + " + uncommitted changes" if dirty else commit) or None


def xla_flags() -> str | None:
    """The process's ``XLA_FLAGS`` (None when unset or blank): records of a compiler-flag A/B must say which side
    they are."""
    return os.environ.get("XLA_FLAGS", "").strip() or None


# Widest first: XLA's CPU backend compiles for the host's widest vector extension, so this names the code path.
_SIMD_LEVELS = (("avx512f", "avx512"), ("avx2", "avx2"), ("avx", "avx"), ("sse4_2", "sse4.2"), ("asimd", "neon"))


def host_info() -> dict:
    """The machine a result came from: OS, CPU model, widest SIMD extension, core count, Python, ``XLA_FLAGS``.

    CPU results repeat bit for bit on one machine but not across machines: XLA:CPU compiles for the host's SIMD
    extension (``--xla_cpu_max_isa``) and splits work by its thread count, and both change the float rounding of
    every training step (``experiments/results/cpu_scale/reproducibility.md``). So two records can be compared bit
    for bit only where ``cpu_model``, ``simd`` and ``cpus`` agree.
    """
    import platform
    import sys

    model, flags = None, set()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                key, _, value = line.partition(":")
                key = key.strip()
                if key in ("model name", "Model") and model is None:
                    model = value.strip()
                elif key in ("flags", "Features") and not flags:
                    flags = set(value.split())
    except OSError:  # not Linux: the platform module's processor string is all there is
        pass
    simd = next((name for flag, name in _SIMD_LEVELS if flag in flags), None)
    return {"platform": platform.platform(), "processor": platform.processor() or platform.machine(),
            "cpu_model": model, "simd": simd, "cpus": os.cpu_count(), "python": sys.version.split()[0],
            "xla_flags": xla_flags()}


def quantile(xs: list[float], q: float) -> float:
    """The ``q`` quantile of ``xs`` by rank (no interpolation: a measured sample)."""
    s = sorted(xs)
    return s[min(len(s) - 1, int(q * len(s)))]


def device_memory_stat(key: str) -> int | None:
    """One entry of the first JAX device's ``memory_stats()`` (e.g. ``peak_bytes_in_use``, ``bytes_limit``), or None
    where the backend reports none (the CPU)."""
    import jax

    try:
        stats = jax.devices()[0].memory_stats()
    except Exception:  # noqa: BLE001  (not every backend implements memory_stats)
        return None
    return int(stats[key]) if stats and key in stats else None


def merge_records(out: pathlib.Path, records: list[dict], key, markdown, indent: int = 1) -> list[dict]:
    """Merge ``records`` into the JSON list at ``out`` (an older record with the same ``key(r)`` is replaced) and
    rewrite ``out`` and the Markdown ``markdown(merged)`` next to it (``.md``), both atomically. Returns the merged
    list."""
    import json

    from favla.io import write_text_atomic

    out = pathlib.Path(out)
    old = json.loads(out.read_text()) if out.is_file() else []
    keys = {key(r) for r in records}
    merged = [r for r in old if key(r) not in keys] + list(records)
    write_text_atomic(out, json.dumps(merged, indent=indent))
    write_text_atomic(out.with_suffix(".md"), markdown(merged))
    return merged
