"""What the model's Pallas kernels share: Triton when lowered for CUDA, Pallas' interpreter on any other platform.

The choice is made at lowering (``lax.platform_dependent``), so one jitted function runs the Triton kernel on a GPU,
runs interpreted in the CPU tests, and can be lowered for CUDA on a machine without a GPU
(``jit(f).trace(...).lower(lowering_platforms=("cuda",))``), which checks the Triton lowering in CI.
"""

from __future__ import annotations

from typing import Any, Callable, Sequence

import jax
from jax.experimental import pallas as pl

SQUEEZED = getattr(pl, "squeezed", None)
"""A size-1 block dimension dropped from the kernel's view of a ref."""


def pow2(n: int, least: int = 16) -> bool:
    """``n`` a power of two and ``>= least`` (Triton's tensor sizes; its dot operands need >= 16)."""
    return n >= least and n & (n - 1) == 0


def pallas_run(kernel: Callable, operands: Sequence[jax.Array], *, grid: tuple[int, ...], in_specs: Any,
               out_specs: Any, out_shape: Any, name: str, interpret: bool | None = None, num_warps: int = 4,
               num_stages: int = 2):
    """``pallas_call(kernel, ...)(*operands)``; ``interpret=None`` picks Triton for CUDA and the interpreter
    elsewhere when the caller is lowered."""

    def call(interp: bool, *args):
        extra = {} if interp else {"compiler_params": triton_params(num_warps, num_stages)}
        return pl.pallas_call(kernel, grid=grid, in_specs=in_specs, out_specs=out_specs, out_shape=out_shape,
                              interpret=interp, name=name, **extra)(*args)

    if interpret is None:
        return jax.lax.platform_dependent(*operands, cuda=lambda *a: call(False, *a),
                                          default=lambda *a: call(True, *a))
    return call(interpret, *operands)


def triton_params(num_warps: int, num_stages: int):
    """Triton's compiler params for ``pallas_call`` (CUDA only)."""
    from jax.experimental.pallas import triton as plgpu  # imported on use: the module needs jaxlib's Triton bindings

    return plgpu.CompilerParams(num_warps=num_warps, num_stages=num_stages)
