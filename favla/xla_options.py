"""Named XLA compiler-option presets for the jitted inference paths (prefill, ``denoise``).

XLA's command buffers record a compiled program's kernels into CUDA graphs that the host launches as a whole; the
batch-1 action expert runs ~4700 small kernels per ``denoise`` call. jax's defaults already put most of them into
graphs (experiments/gpu/NOTES.md, session 3); ``cuda_graphs`` also captures the one-kernel stretches between them.
The presets are passed per compile (``Lowered.compile(options)`` /
``jax.jit(..., compiler_options=...)``) rather than through the process-wide ``XLA_FLAGS``, so one process can
time them side by side and a policy can opt in without changing training's compiles. GPU options are accepted and
ignored by the CPU backend.
"""

from __future__ import annotations

from types import MappingProxyType
from typing import Mapping

_COMMAND_BUFFER_KINDS = "FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN"

PRESETS: Mapping[str, Mapping[str, str | bool]] = MappingProxyType({
    "default": MappingProxyType({}),
    # Every kernel of the program in command buffers, even one-kernel graphs (XLA's default minimum is 5 ops,
    # which leaves the many small fusions between GEMMs launched one by one).
    "cuda_graphs": MappingProxyType({
        "xla_gpu_enable_command_buffer": _COMMAND_BUFFER_KINDS,
        "xla_gpu_graph_min_graph_size": "1",
    }),
})


def compiler_options(name: str) -> dict[str, str | bool]:
    """The compiler options of preset ``name`` (a fresh dict, safe to pass to ``compile``)."""
    if name not in PRESETS:
        raise ValueError(f"compiler_options: unknown preset {name!r}; expected one of {sorted(PRESETS)}")
    return dict(PRESETS[name])
