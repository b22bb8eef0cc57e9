"""Benchmarks: analytical FLOPs/bytes (flops), hardware ceilings (roofline), model and training speed.

Shared record helpers: :func:`git_commit` (the commit a record is stamped with), :func:`xla_flags`, :func:`quantile`
and :func:`device_memory_stat`.
"""

from __future__ import annotations

import os
import pathlib
import subprocess

REPO = pathlib.Path(__file__).resolve().parents[2]


def git_commit() -> str | None:
    """HEAD's short hash; ``FAVLA_COMMIT`` overrides it (a copied tree on a remote machine may carry a stale .git)."""
    if os.environ.get("FAVLA_COMMIT"):
        return os.environ["FAVLA_COMMIT"]
    try:
        r = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=REPO, capture_output=True, text=True,
                           timeout=10)
        return r.stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        return None


def xla_flags() -> str | None:
    """The process's ``XLA_FLAGS`` (None when unset or blank): records of a compiler-flag A/B must say which side
    they are."""
    return os.environ.get("XLA_FLAGS", "").strip() or None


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
