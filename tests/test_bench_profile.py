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


def _tanh_matmul(x, w):
    return jnp.tanh(x @ w).sum(0)  # the fusion's source line below


def test_hlo_sources_name_fused_ops_and_the_model_line():
    """A compiled program's fusion is traced back to the ops it fused and the Python line that made them."""
    x = jnp.ones((64, 64))
    text = jax.jit(_tanh_matmul).lower(x, x).compile().as_text()
    src = profile.hlo_sources(text)
    fusions = {n: r for n, r in src.items() if r["opcode"] == "fusion"}
    assert fusions, sorted(src)
    rec = next(r for r in fusions.values() if "dot" in r.get("fused", []))
    assert {"dot", "tanh", "reduce"} <= set(rec["fused"]), rec
    assert rec["source"].startswith(__file__) or "test_bench_profile.py:" in rec["source"], rec
    line = int(rec["source"].split(":")[1].split()[0])
    assert "the fusion's source line" in open(__file__).read().splitlines()[line - 1]
    assert "_tanh_matmul" in rec["source"]
    assert rec["op_name"].startswith("jit(_tanh_matmul)/")


def test_summarize_trace_names_each_kernels_hlo_instruction(tmp_path):
    """Kernel names are matched to HLO instructions by XLA's naming ('.' -> '_'), or by the event's hlo_op."""
    hlo = """HloModule m

FileNames
1 "model.py"

FunctionNames
1 "attend"

FileLocations
1 {file_name_id=1 function_name_id=1 line=42 end_line=42 column=1 end_column=9}

StackFrames
1 {file_location_id=1 parent_frame_id=1}

%fused_pad (param_0: bf16[4,3]) -> bf16[4,8] {
  %param_0 = bf16[4,3]{1,0} parameter(0)
  %constant.1 = bf16[] constant(0)
  %convert.2 = f32[4,3]{1,0} convert(%param_0)
  ROOT %pad.3 = f32[4,8]{1,0} pad(%convert.2, %constant.1), padding=0_0x0_5
}

ENTRY %main.9 (p: bf16[4,3]) -> f32[4,8] {
  %p = bf16[4,3]{1,0} parameter(0)
  %loop_pad_fusion.323 = f32[4,8]{1,0} fusion(%p), kind=kLoop, calls=%fused_pad, metadata={op_name="jit(f)/pad" stack_frame_id=1}
  ROOT %custom-call.7 = f32[4,8]{1,0} custom-call(%loop_pad_fusion.323), custom_call_target="__cublas$gemm"
}
"""
    ev = [
        {"ph": "M", "name": "process_name", "pid": 1, "args": {"name": "/device:GPU:0"}},
        # inside a command buffer the event's hlo_op is the buffer: the kernel's name finds its instruction
        {"ph": "X", "pid": 1, "tid": 7, "name": "loop_pad_fusion_323", "ts": 0, "dur": 3,
         "args": {"hlo_op": "command_buffer_1"}},
        {"ph": "X", "pid": 1, "tid": 7, "name": "nvjet_sm90_tst", "ts": 5, "dur": 9, "args": {"hlo_op": "custom-call.7"}},
        {"ph": "X", "pid": 1, "tid": 7, "name": "memcpy", "ts": 20, "dur": 1},
        # a kernel naming an instruction the HLO text lacks (on the H100 of 2026-12-21: a KeyError in the summary)
        {"ph": "X", "pid": 1, "tid": 7, "name": "cutlass_kernel", "ts": 30, "dur": 2, "args": {"hlo_op": "gone.3"}},
    ]
    d = tmp_path / "plugins" / "profile" / "run"
    d.mkdir(parents=True)
    with gzip.open(d / "perfetto_trace.json.gz", "wt") as f:
        json.dump({"traceEvents": ev}, f)
    top = {t["name"]: t for t in profile.summarize_trace(str(tmp_path), hlo_text=hlo)["/device:GPU:0"]["top"]}
    assert top["loop_pad_fusion_323"]["hlo"] == {
        "instruction": "loop_pad_fusion.323", "opcode": "fusion", "op_name": "jit(f)/pad",
        "source": "model.py:42 (attend)", "fused": ["convert", "pad"]}
    assert top["nvjet_sm90_tst"]["hlo"]["instruction"] == "custom-call.7"
    assert top["nvjet_sm90_tst"]["hlo"]["opcode"] == "custom-call"
    assert "hlo" not in top["memcpy"]  # no instruction of that name: nothing guessed
    lines = profile.gpu_summary_lines({**profile.summarize_trace(str(tmp_path), hlo_text=hlo), "calls": 1}, "denoise")
    assert lines[0].startswith("  denoise /device:GPU:0: 4 kernels/call")
    assert any("cutlass_kernel" in ln and "gone.3 <- ?" in ln for ln in lines), lines
    assert any("loop_pad_fusion_323" in ln and "convert,pad <- model.py:42 (attend)" in ln for ln in lines), lines
    # every kernel is classed, and traced back to its model line where the HLO names one
    gpu = profile.summarize_trace(str(tmp_path), hlo_text=hlo)["/device:GPU:0"]
    assert gpu["by_class"] == {"gemm": {"count": 2, "us": 11.0}, "concat/pad/slice": {"count": 1, "us": 3.0},
                               "copy/memset": {"count": 1, "us": 1.0}}
    assert gpu["by_source"] == {"?": {"count": 3, "us": 12.0}, "model.py:42 (attend)": {"count": 1, "us": 3.0}}
    assert any(ln.startswith("    by class: gemm x2 0.01ms") for ln in lines), lines
    # without the HLO text the rows are as before, and there is no by_source
    plain = profile.summarize_trace(str(tmp_path))["/device:GPU:0"]
    assert "hlo" not in plain["top"][0] and "by_source" not in plain and plain["by_class"] == gpu["by_class"]


def test_kernel_class_of_real_kernel_names():
    """Names seen in the H100 profiles of prefill, denoise and training (experiments/results/gpu_*)."""
    assert profile.kernel_class("nvjet_sm90_tst_128x288_64x4_2x1_v_bz_coopA_NNT") == "gemm"
    assert profile.kernel_class("gemm_fusion_dot_222") == "gemm"
    assert profile.kernel_class("cudnn_generated_fort_native_sdpa_sm90_flash_fprop") == "attention (cuDNN)"
    assert profile.kernel_class("input_reduce_fusion_200") == "reduce"
    assert profile.kernel_class("input_transpose_fusion_46") == "transpose"
    assert profile.kernel_class("loop_pad_fusion_323") == "concat/pad/slice"
    assert profile.kernel_class("loop_multiply_fusion_44") == "elementwise/other fusion"
    assert profile.kernel_class("favla_cached_attention") == "pallas"
    assert profile.kernel_class("memcpy128") == "copy/memset"
    assert profile.kernel_class("Memset 0") == "copy/memset"
