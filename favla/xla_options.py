"""Named XLA compiler-option presets for the jitted inference paths (prefill, ``denoise``).

XLA's command buffers record a compiled program's kernels into CUDA graphs that the host launches as a whole; the
batch-1 action expert runs ~4700 small kernels per ``denoise`` call. jax's defaults already put most of them into
graphs (docs/performance.md); ``cuda_graphs`` also captures the one-kernel stretches between them,
``no_graphs`` turns them off, and a preset may set prefill and ``denoise`` apart (``prefill_no_graphs``).
The presets are passed per compile (``Lowered.compile(options)`` /
``jax.jit(..., compiler_options=...)``) rather than through the process-wide ``XLA_FLAGS``, so one process can
time them side by side and a policy can opt in without changing training's compiles. GPU options are accepted and
ignored by the CPU backend.
"""

from __future__ import annotations

import argparse
from types import MappingProxyType
from typing import Mapping

_COMMAND_BUFFER_KINDS = "FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN"
ENTRIES = ("prefill", "denoise")
"""The compiled entry points a preset can set apart (the runtime's ensemble-only step counts as ``denoise``)."""

_ALL_GRAPHS = MappingProxyType({"xla_gpu_enable_command_buffer": _COMMAND_BUFFER_KINDS,
                                "xla_gpu_graph_min_graph_size": "1"})
_NO_GRAPHS = MappingProxyType({"xla_gpu_enable_command_buffer": ""})  # every kernel launched on its own
_NONE = MappingProxyType({})
# XLA's Triton GEMM emitter for every dot, not only where its heuristics pick it: a Triton GEMM fusion can take
# the elementwise producers and consumers of a dot (RMSNorm scale, GeGLU, residual add) into the GEMM's own
# kernel, where cuBLAS leaves each as a separate ~1.8 us fusion (an H100 denoise profile: ~16 per layer-step).
_TRITON_GEMM = MappingProxyType({"xla_gpu_triton_gemm_any": True})
# Programmatic dependent launch (Hopper): a kernel may start its prologue while the one before it drains. denoise is
# ~4500 kernels of ~2.7 us, so the gap between two kernels is a large part of each.
_PDL = MappingProxyType({"xla_gpu_enable_pdl": True})
# Every fusion emitted through XLA's Triton path, which may fuse producers into reductions ("heroless" priority
# fusion) where the default emitter would launch one kernel per reduce/elementwise group.
_TRITON_FUSIONS = MappingProxyType({"xla_gpu_experimental_all_fusions_with_triton": True,
                                    "xla_gpu_experimental_enable_triton_heroless_priority_fusion": True})

# Every dot as a cuBLAS / cuBLASLt call instead of XLA's Triton GEMM fusions. An H100 prefill profile: SigLIP's
# Triton GEMMs (512 rows: two images of 256 patches) run at ~330 TFLOP/s, half of the VLM's cuBLAS GEMMs; prefill
# 10.03 -> 9.36 ms with cuBLAS (denoise 15.7 -> 19.2 ms, so denoise keeps Triton's).
_CUBLAS_GEMM = MappingProxyType({"xla_gpu_enable_triton_gemm": False})
# cuBLASLt, whose epilogues take a dot's bias add and GELU into the GEMM.
_CUBLASLT = MappingProxyType({"xla_gpu_enable_cublaslt": True})


def _per_entry(prefill: Mapping[str, str | bool], denoise: Mapping[str, str | bool]):
    return MappingProxyType({"prefill": prefill, "denoise": denoise})


PRESETS: Mapping[str, Mapping[str, Mapping[str, str | bool]]] = MappingProxyType({
    "default": _per_entry(_NONE, _NONE),
    # Every kernel of the program in command buffers, even one-kernel graphs (XLA's default minimum is 5 ops,
    # which leaves the many small fusions between GEMMs launched one by one).
    "cuda_graphs": _per_entry(_ALL_GRAPHS, _ALL_GRAPHS),
    # No command buffers. Launching a CUDA graph is one host call that the GPU waits on: prefill's ~770-node graph
    # took 2.4 ms of host time per call (an H100 trace), where kernels launched one by one (~4 us each) overlap
    # with prefill's ~9 us mean kernel. denoise's mean kernel (~2.7 us) is shorter than a launch, so it keeps them.
    "no_graphs": _per_entry(_NO_GRAPHS, _NO_GRAPHS),
    "prefill_no_graphs": _per_entry(_NO_GRAPHS, _NONE),
    "triton_gemm": _per_entry(_TRITON_GEMM, _TRITON_GEMM),
    "pdl": _per_entry(_PDL, _PDL),
    "triton_fusions": _per_entry(_TRITON_FUSIONS, _TRITON_FUSIONS),
    "prefill_cublas": _per_entry(_CUBLAS_GEMM, _NONE),
    "cublaslt": _per_entry(_CUBLASLT, _CUBLASLT),
})

DEFAULT_PRESET = "prefill_cublas"
"""The preset the policy runtime, ``favla.evaluate`` and ``favla.bench.model`` compile with unless told otherwise.
H100, full size, batch 1 (experiments/results/gpu_full.md): prefill 7.32 ms against
7.55 under XLA's defaults (39.8 / 41.4 ms at batch 8), denoise the same (it keeps the defaults). The CPU backend
ignores it."""


def _merged(name: str, field: str) -> dict[str, dict[str, str | bool]]:
    """Per entry, the union of the options of the ``+``-joined presets in ``name``; ``ValueError`` naming ``field``
    for an unknown preset or two presets that set one option differently."""
    parts = name.split("+")
    unknown = [p for p in parts if p not in PRESETS]
    if unknown:
        raise ValueError(f"{field}: unknown preset {unknown[0]!r} in {name!r}; expected one of {sorted(PRESETS)} "
                         "or several joined by '+'")
    out: dict[str, dict[str, str | bool]] = {}
    for entry in ENTRIES:
        merged = out[entry] = {}
        for p in parts:
            for k, v in PRESETS[p][entry].items():
                if merged.setdefault(k, v) != v:
                    raise ValueError(f"{field}: {name!r} sets {k} to both {merged[k]!r} and {v!r} for {entry}")
    return out


def check_preset(name: str, field: str = "compiler_options") -> str:
    """``name`` if it names a preset or a ``+``-joined combination of presets (``prefill_no_graphs+pdl``) whose
    options do not contradict each other; else ``ValueError`` naming ``field``."""
    _merged(name, field)
    return name


def preset_arg(value: str) -> str:
    """argparse ``type=`` for a ``--compiler-options`` value (:func:`check_preset`, as a usage error)."""
    try:
        return check_preset(value, "--compiler-options")
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def compiler_options(name: str, entry: str) -> dict[str, str | bool]:
    """The compiler options of preset ``name`` (or a ``+``-joined combination, see :func:`check_preset`) for
    ``entry`` (one of :data:`ENTRIES`; a fresh dict, safe to pass to ``compile``)."""
    merged = _merged(name, "compiler_options")
    if entry not in ENTRIES:
        raise ValueError(f"compiler_options: entry={entry!r}; expected one of {ENTRIES}")
    return merged[entry]
