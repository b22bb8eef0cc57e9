"""What the model's Pallas kernels share: Triton when lowered for CUDA, Pallas' interpreter on any other platform;
and the grid-wide barrier of the persistent kernels (:func:`grid_barrier`).

The choice is made at lowering (``lax.platform_dependent``), so one jitted function runs the Triton kernel on a GPU,
runs interpreted in the CPU tests, and can be lowered for CUDA on a machine without a GPU
(``jit(f).trace(...).lower(lowering_platforms=("cuda",))``), which checks the Triton lowering in CI.
"""

from __future__ import annotations

from typing import Any, Callable, Sequence

import jax
import jax.numpy as jnp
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


def grid_barrier(cnt_ref, target, *, sync: bool, spin_cap: int, atomic_spin: bool):
    """Wait until ``target`` arrivals: the grid-wide barrier of a persistent kernel (``cnt_ref[0]`` arrivals,
    ``cnt_ref[1]`` timeouts), which every program calls with the running total it expects. Every program must be
    resident (a grid of at most one wave), or the barrier never opens; a spin past ``spin_cap`` reads gives up and
    counts a timeout, so a broken barrier shows as a count rather than a hung device. ``sync``: the CTA barriers
    around it (Triton; the interpreter has none).
    The counters are float32 (exact to 2**24 arrivals): Pallas' Triton lowering of ``atomic_add`` on an integer
    block emits a float add (it tests the block's type, not its element type, for an integer; jax 0.10.2), which the
    interpreter's integer add would hide.

    The spin reads the counter with volatile loads (``atomic_spin``: with atomics, every read a read-modify-write
    on the one contended word); one acquire-release atomic after it orders the later loads."""
    from jax.experimental.pallas import triton as plgpu

    if sync:
        plgpu.debug_barrier()  # every thread's stores of this program done before its arrival is published
    one = jnp.ones((1,), jnp.float32)
    first = plgpu.atomic_add(cnt_ref, pl.ds(0, 1), one) + 1

    def read(_):
        if atomic_spin:
            return plgpu.atomic_add(cnt_ref, pl.ds(0, 1), one * 0)
        return plgpu.load(cnt_ref.at[pl.ds(0, 1)], volatile=True)

    target = jnp.asarray(target, jnp.float32)
    seen, _ = jax.lax.while_loop(lambda c: (c[0][0] < target) & (c[1] < spin_cap), lambda c: (read(c), c[1] + 1),
                                 (first, 0))
    if not atomic_spin:
        # the acquire, after the spin: its operand depends on the spin's result. The timeout check below reads that
        # result too: a loop of pure (volatile) loads whose result nothing uses is dead code to JAX, which removed
        # it in the first version (found in the Triton IR on the CPU, tests/test_bench_persistent.py)
        plgpu.atomic_add(cnt_ref, pl.ds(0, 1), seen * 0)

    @pl.when(seen[0] < target)
    def _():
        plgpu.atomic_add(cnt_ref, pl.ds(1, 1), one)

    if sync:
        plgpu.debug_barrier()
