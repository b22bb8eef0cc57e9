"""Named XLA compiler-option presets for the jitted inference paths (prefill, ``denoise``).

At batch 1 the full-size action expert is paced by the host launching ~4700 small kernels one by one
(experiments/gpu/NOTES.md, session 2 profile). XLA's command buffers record a compiled program's kernels into a
CUDA graph that the host launches once. The presets are passed per compile (``Lowered.compile(options)`` /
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
