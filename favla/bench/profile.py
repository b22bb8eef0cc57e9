"""Kernel-level summary of a JAX profiler trace (which kernels a jitted call runs, how many, how long).

    summary = profile_calls(lambda: fn(args), "denoise", calls=2)   # trace + summarize
    summary["/device:GPU:0"]["top"]                                  # [{name, count, us, frac}, ...]

Used by ``favla.bench.model --profile`` to show where a path's time goes (e.g. per-layer weight copies or many tiny
element-wise kernels) next to its timing. Reads the Perfetto trace that ``jax.profiler.trace`` writes.
"""

from __future__ import annotations

import glob
import gzip
import json
import tempfile
from typing import Any, Callable

import jax


def summarize_trace(log_dir: str, top: int = 40) -> dict[str, Any]:
    """Per process (GPU stream group / host threads): kernel count, busy and span time, and the ``top`` kernels by
    total time."""
    files = glob.glob(f"{log_dir}/**/perfetto_trace.json.gz", recursive=True)
    if not files:
        return {"error": f"no perfetto trace under {log_dir}"}
    with gzip.open(files[0]) as f:
        d = json.load(f)
    ev = d["traceEvents"] if isinstance(d, dict) else d
    pname = {e["pid"]: e["args"]["name"] for e in ev if e.get("ph") == "M" and e.get("name") == "process_name"}
    out: dict[str, Any] = {"processes": {str(k): v for k, v in pname.items()}}
    by_pid: dict[Any, list] = {}
    for e in ev:
        if e.get("ph") == "X":
            by_pid.setdefault(e["pid"], []).append(e)
    for pid, xs in by_pid.items():
        agg: dict[str, list] = {}
        tids: dict[Any, list] = {}
        for e in xs:
            a = agg.setdefault(e["name"], [0, 0.0])
            a[0] += 1
            a[1] += float(e.get("dur", 0))
            tids.setdefault(e["tid"], []).append(e)
        per_tid = {}
        for tid, es in tids.items():
            es.sort(key=lambda e: e["ts"])
            span = es[-1]["ts"] + es[-1].get("dur", 0) - es[0]["ts"]
            per_tid[str(tid)] = {"n": len(es), "span_us": span, "busy_us": sum(e.get("dur", 0) for e in es)}
        tot = sum(a[1] for a in agg.values())
        rows = sorted(agg.items(), key=lambda kv: -kv[1][1])[:top]
        out[pname.get(pid, str(pid))] = {
            "total_us": tot,
            "n_events": len(xs),
            "per_thread": per_tid,
            "top": [{"name": k[:160], "count": c, "us": u, "frac": u / tot if tot else 0.0} for k, (c, u) in rows],
        }
    return out


def profile_calls(fn: Callable[[], Any], name: str, calls: int = 2, top: int = 40) -> dict[str, Any]:
    """Run ``fn`` once untraced (warm), then ``calls`` times under the profiler; return :func:`summarize_trace`."""
    jax.block_until_ready(fn())
    with tempfile.TemporaryDirectory(prefix=f"favla-trace-{name}-") as d:
        with jax.profiler.trace(d, create_perfetto_trace=True):
            for _ in range(calls):
                jax.block_until_ready(fn())
        s = summarize_trace(d, top)
    s["calls"] = calls
    return s
