"""Kernel-level summary of a JAX profiler trace (which kernels a jitted call runs, how many, how long).

    summary = profile_calls(lambda: fn(args), "denoise", calls=2)   # trace + summarize
    summary["/device:GPU:0"]["top"]                                  # [{name, count, us, frac}, ...]

Used by ``favla.bench.model --profile`` to show where a path's time goes (e.g. per-layer weight copies or many tiny
element-wise kernels) next to its timing. Reads the Perfetto trace that ``jax.profiler.trace`` writes. Given the
compiled program's optimized HLO (``compiled.as_text()``), each top kernel also names the HLO instruction it runs,
the ops fused into it and the model source line they come from (:func:`hlo_sources`): a kernel name such as
``loop_pad_fusion_323`` alone does not say which line of the model made it.
"""

from __future__ import annotations

import glob
import gzip
import json
import re
import tempfile
from typing import Any, Callable

import jax


_INSTR = re.compile(r"^\s*(?:ROOT )?%([\w.\-]+) = (.*)$")
_OPCODE = re.compile(r"^(?:\([^=]*?\)|\S+) ([\w\-]+)\(")  # after "name = ": the result shape, then the opcode
_FILE_LOC = re.compile(r"^(\d+) \{file_name_id=(\d+) function_name_id=(\d+) line=(\d+)")
_FRAME = re.compile(r"^(\d+) \{file_location_id=(\d+)")
_SKIP_OPS = {"parameter", "constant", "get-tuple-element", "tuple", "bitcast", "broadcast", "reshape"}


def hlo_sources(hlo_text: str) -> dict[str, dict[str, Any]]:
    """Optimized HLO text -> {instruction name: {"opcode", "op_name", "source", "fused"}} for every instruction.

    ``source`` is ``file:line (function)`` of the instruction's innermost stack frame (the HLO's ``StackFrames``
    tables); ``fused`` lists the distinct ops of a fusion's computation (its called computation, parameters,
    constants and pure layout ops left out), so ``loop_pad_fusion.3`` reads e.g. ``pad, concatenate, convert``.
    """
    files: dict[str, str] = {}
    funcs: dict[str, str] = {}
    locs: dict[str, str] = {}
    frames: dict[str, str] = {}
    comps: dict[str, list[str]] = {}  # computation name -> its instructions' opcodes
    instrs: dict[str, tuple[str, str, str]] = {}  # name -> (opcode, rest of line, called computation)
    section, comp = None, None
    for line in hlo_text.splitlines():
        stripped = line.strip()
        if stripped in ("FileNames", "FunctionNames", "FileLocations", "StackFrames"):
            section = stripped
            continue
        if section and stripped and not stripped.startswith("%") and not stripped.startswith("ENTRY"):
            if section in ("FileNames", "FunctionNames"):
                idx, _, name = stripped.partition(" ")
                (files if section == "FileNames" else funcs)[idx] = name.strip('"')
            elif section == "FileLocations" and (m := _FILE_LOC.match(stripped)):
                locs[m[1]] = f"{files.get(m[2], '?')}:{m[4]} ({funcs.get(m[3], '?')})"
            elif section == "StackFrames" and (m := _FRAME.match(stripped)):
                frames[m[1]] = locs.get(m[2], "?")
            continue
        section = None
        if stripped.endswith("{") and ("%" in stripped.split("(")[0] or stripped.startswith("ENTRY")):
            comp = stripped.split()[1 if stripped.startswith("ENTRY") else 0].lstrip("%")
            comps[comp] = []
            continue
        m = _INSTR.match(line)
        if not m:
            continue
        name, rest = m[1], m[2]
        op = _OPCODE.match(rest)
        opcode = op[1] if op else "?"
        if comp is not None:
            comps[comp].append(opcode)
        called = re.search(r"calls=%([\w.\-]+)", rest)
        instrs[name] = (opcode, rest, called[1] if called else "")
    out: dict[str, dict[str, Any]] = {}
    for name, (opcode, rest, called) in instrs.items():
        op_name = re.search(r'op_name="([^"]*)"', rest)
        frame = re.search(r"stack_frame_id=(\d+)", rest)
        src = re.search(r'source_file="([^"]*)" source_line=(\d+)', rest)  # older HLO metadata
        rec: dict[str, Any] = {"opcode": opcode, "op_name": op_name[1] if op_name else ""}
        if frame:
            rec["source"] = frames.get(frame[1], "?")
        elif src:
            rec["source"] = f"{src[1]}:{src[2]}"
        if called and called in comps:
            rec["fused"] = sorted({o for o in comps[called] if o not in _SKIP_OPS})
        out[name] = rec
    return out


def _kernel_instruction(kernel: str, args: dict[str, Any], names: dict[str, str]) -> str | None:
    """The HLO instruction a GPU kernel event ran: the instruction whose name with '.' and '-' as '_' is the
    kernel's name (XLA names a fusion's kernel that way), else the event's ``hlo_op`` argument (library calls such
    as cuBLAS' ``nvjet_*`` kernels). The name comes first because inside XLA's command buffers ``hlo_op`` is the
    buffer (``command_buffer_1``, hundreds of kernels in the H100 profiles)."""
    by_name = names.get(kernel)
    if by_name is not None:
        return by_name
    op = args.get("hlo_op")
    return str(op) if op else None


# Kernel classes by name (XLA's fusion names, cuBLAS / cuDNN / Triton kernel names), first match wins: where a
# training step or a prefill spends its time at a glance, when its top 30 kernels cover only part of it.
_CLASSES = (
    ("attention (cuDNN)", re.compile(r"cudnn|fmha|flash|sdpa", re.I)),
    ("pallas", re.compile(r"^favla_")),
    ("gemm", re.compile(r"gemm|nvjet|cutlass|xmma|cublas|^triton_.*dot|sm\d+_", re.I)),
    ("copy/memset", re.compile(r"memcpy|memset|^copy", re.I)),
    ("reduce", re.compile(r"reduce", re.I)),
    ("transpose", re.compile(r"transpose", re.I)),
    ("concat/pad/slice", re.compile(r"concatenate|pad|slice|dynamic_update", re.I)),
    ("elementwise/other fusion", re.compile(r"fusion|^loop_|^input_", re.I)),
)


def kernel_class(name: str) -> str:
    """The class of a GPU kernel name (:data:`_CLASSES`), ``"other"`` if none matches."""
    return next((c for c, pattern in _CLASSES if pattern.search(name)), "other")


def summarize_trace(log_dir: str, top: int = 40, hlo_text: str | None = None) -> dict[str, Any]:
    """Per process (GPU stream group / host threads): kernel count, busy and span time, and the ``top`` kernels by
    total time; with ``hlo_text``, each top row gains ``hlo`` (:func:`hlo_sources` of the instruction it ran).

    GPU processes also get ``by_class`` (count and time per :func:`kernel_class`, all kernels) and, with
    ``hlo_text``, ``by_source`` (the ``top`` model lines by the time of all kernels traced back to them)."""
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
    sources = hlo_sources(hlo_text) if hlo_text else {}
    kernel_names = {re.sub(r"[.\-]", "_", n): n for n in sources}
    for pid, xs in by_pid.items():
        agg: dict[str, list] = {}
        first_args: dict[str, dict] = {}
        tids: dict[Any, list] = {}
        for e in xs:
            a = agg.setdefault(e["name"], [0, 0.0])
            a[0] += 1
            a[1] += float(e.get("dur", 0))
            first_args.setdefault(e["name"], e.get("args") or {})
            tids.setdefault(e["tid"], []).append(e)
        per_tid = {}
        for tid, es in tids.items():
            es.sort(key=lambda e: e["ts"])
            span = es[-1]["ts"] + es[-1].get("dur", 0) - es[0]["ts"]
            per_tid[str(tid)] = {"n": len(es), "span_us": span, "busy_us": sum(e.get("dur", 0) for e in es)}
        tot = sum(a[1] for a in agg.values())
        rows = sorted(agg.items(), key=lambda kv: -kv[1][1])[:top]
        top_rows = []
        for k, (c, u) in rows:
            row: dict[str, Any] = {"name": k[:160], "count": c, "us": u, "frac": u / tot if tot else 0.0}
            instr = _kernel_instruction(k, first_args[k], kernel_names) if sources else None
            if instr is not None:
                row["hlo"] = {"instruction": instr, **sources.get(instr, {})}
            top_rows.append(row)
        proc = pname.get(pid, str(pid))
        out[proc] = {
            "total_us": tot,
            "n_events": len(xs),
            "per_thread": per_tid,
            "top": top_rows,
        }
        if "GPU" in proc:
            out[proc]["by_class"] = _grouped(agg, kernel_class)
            if sources:
                def source(k):
                    instr = _kernel_instruction(k, first_args[k], kernel_names)
                    return sources.get(instr, {}).get("source", "?") if instr is not None else "?"
                out[proc]["by_source"] = dict(list(_grouped(agg, source).items())[:top])
    return out


def _grouped(agg: dict[str, list], key: Callable[[str], str]) -> dict[str, dict[str, float]]:
    """``{key(kernel): {"count", "us"}}`` over ``agg``'s ``{kernel: [count, us]}``, costliest first."""
    groups: dict[str, list] = {}
    for k, (c, u) in agg.items():
        g = groups.setdefault(key(k), [0, 0.0])
        g[0] += c
        g[1] += u
    return {g: {"count": c, "us": u} for g, (c, u) in sorted(groups.items(), key=lambda kv: -kv[1][1])}


def profile_calls(fn: Callable[[], Any], name: str, calls: int = 2, top: int = 40,
                  hlo_text: str | None = None) -> dict[str, Any]:
    """Run ``fn`` once untraced (warm), then ``calls`` times under the profiler; return :func:`summarize_trace`
    (``hlo_text``: the compiled program's ``as_text()``, to name each top kernel's HLO ops and source line)."""
    jax.block_until_ready(fn())
    with tempfile.TemporaryDirectory(prefix=f"favla-trace-{name}-") as d:
        with jax.profiler.trace(d, create_perfetto_trace=True):
            for _ in range(calls):
                jax.block_until_ready(fn())
        s = summarize_trace(d, top, hlo_text)
    s["calls"] = calls
    return s


def gpu_summary_lines(prof: dict[str, Any], label: str, top: int = 8, sources: int = 12) -> list[str]:
    """Console lines for a :func:`profile_calls` result: per GPU process, kernels and busy time per call and the
    ``top`` kernels, then the ``sources`` costliest kernels with their fused ops and model line (where known)."""
    calls = prof.get("calls", 1)
    lines = []
    for proc, v in prof.items():
        if not (isinstance(v, dict) and "top" in v and "GPU" in proc):
            continue
        lines.append(f"  {label} {proc}: {v['n_events'] / calls:.0f} kernels/call, "
                     f"{v['total_us'] / calls / 1e3:.2f} ms busy/call; top: "
                     + ", ".join(f"{t['name'][:40]} x{t['count'] // calls} {t['us'] / calls:.0f}us"
                                 for t in v["top"][:top]))
        for key in ("by_class", "by_source"):
            if key in v:
                lines.append(f"    {key.replace('_', ' ')}: " + ", ".join(
                    f"{c} x{g['count'] // calls} {g['us'] / calls / 1e3:.2f}ms" for c, g in list(v[key].items())[:8]))
        for t in v["top"][:sources]:
            if "hlo" in t:
                h = t["hlo"]
                lines.append(f"    {t['name'][:40]:40s} {t['us'] / calls:7.0f}us "
                             f"{','.join(h.get('fused', [])) or h.get('opcode', h['instruction'])} <- "
                             f"{h.get('source', '?')}")
    return lines
