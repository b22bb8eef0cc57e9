"""favla.bench.profile: a real profiler trace of a jitted call is read back into per-process kernel/event counts."""

from __future__ import annotations

import gzip
import json

import jax
import jax.numpy as jnp

from favla.bench import profile


def test_profile_calls_counts_the_traced_calls():
    f = jax.jit(lambda x: jnp.sin(x) @ x)
    x = jnp.ones((32, 32))
    s = profile.profile_calls(lambda: f(x), "t", calls=3)
    assert s["calls"] == 3
    host = s["/host:CPU"]
    names = [t["name"] for t in host["top"]]
    # every traced call dispatches the jitted function once (and only the traced calls: the warm-up is outside)
    pjit = [t for t in host["top"] if t["name"].startswith("PjitFunction")]
    assert pjit and sum(t["count"] for t in pjit) % 3 == 0, names
    assert host["n_events"] >= 3 and host["total_us"] > 0
    if len(host["top"]) < 40:  # every event name is listed: the fractions cover the whole trace
        assert abs(sum(t["frac"] for t in host["top"]) - 1.0) < 1e-6


def test_summarize_trace_aggregates_by_name(tmp_path):
    ev = [
        {"ph": "M", "name": "process_name", "pid": 1, "args": {"name": "/device:GPU:0"}},
        {"ph": "X", "pid": 1, "tid": 7, "name": "gemm", "ts": 0, "dur": 10},
        {"ph": "X", "pid": 1, "tid": 7, "name": "gemm", "ts": 20, "dur": 10},
        {"ph": "X", "pid": 1, "tid": 7, "name": "norm", "ts": 40, "dur": 5},
    ]
    d = tmp_path / "plugins" / "profile" / "run"
    d.mkdir(parents=True)
    with gzip.open(d / "perfetto_trace.json.gz", "wt") as f:
        json.dump({"traceEvents": ev}, f)
    s = profile.summarize_trace(str(tmp_path))
    gpu = s["/device:GPU:0"]
    assert gpu["n_events"] == 3 and gpu["total_us"] == 25
    assert gpu["top"][0] == {"name": "gemm", "count": 2, "us": 20.0, "frac": 0.8}
    assert gpu["per_thread"]["7"] == {"n": 3, "span_us": 45, "busy_us": 25}
    assert "error" in profile.summarize_trace(str(tmp_path / "none"))
