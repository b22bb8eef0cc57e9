"""The force adapter's update at one ``denoise`` layer-step as one Pallas (Triton) kernel.

Why: with the force side folded into the projections (``force.adapter_precompute``) the adapter per layer-step is
the query RMSNorm, a thin ``[t, D] x [D, N n]`` logits product, a per-head softmax over the n force tokens, a thin
``[t, N n] x [N n, D]`` product and the residual add. On an H100 at batch 1 that is ~5 small kernels of 1.5-2.5 us
(experiments/results/gpu_full.md), for ~130 KB of weights. Here each program normalises the
action tokens, forms all heads' logits (both a loop over ``CHUNK``-column tiles) and their softmax, and writes one
column block of ``x + update``.

Math: ``x + adapter_apply_precomputed(p, pre, cfg, x)`` with the same roundings (normalised query and
probabilities in ``x``'s dtype, products accumulated in float32). As with :mod:`cached_attention`, the kernel is
Triton when lowered for CUDA and Pallas' interpreter elsewhere.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl
from jaxtyping import Array, Float

from favla.kernels.pallas_common import SQUEEZED as _SQ
from favla.kernels.pallas_common import pallas_run, pow2

BLOCK_D = 128
"""Output columns per program (8 programs per batch row at the expert's width 1024)."""
CHUNK = 128
"""Columns of ``x`` / rows of ``qk`` per step of the norm and logits loops: a [t, 128] tile in registers, never the
whole [t, D] row block (on an H100 a [32, 1024] float32 tile took 10.7 us per call, slower than XLA's five kernels,
most likely from register spills; experiments/results/gpu_full.md)."""


def supported(t: int, width: int, num_heads: int, num_force_tokens: int, block_d: int = BLOCK_D,
              chunk: int = CHUNK) -> bool:
    """Whether the kernel takes these shapes (else the caller uses XLA's ops)."""
    m = num_heads * num_force_tokens
    return (pow2(t) and pow2(width) and pow2(m) and pow2(num_force_tokens, 1) and pow2(block_d) and pow2(chunk)
            and width % block_d == 0 and width % chunk == 0)


def _kernel(x_ref, s_ref, qk_ref, vo_ref, o_ref, *, num_heads: int, block_d: int, chunk: int):
    j = pl.program_id(1)
    t, d = x_ref.shape
    m = qk_ref.shape[1]
    steps = d // chunk

    def cols_of(i):
        return pl.ds(pl.multiple_of(i * chunk, chunk), chunk)

    def sum_sq(i, acc):
        xf = x_ref[:, cols_of(i)].astype(jnp.float32)
        return acc + jnp.sum(xf * xf, axis=1)

    inv = jax.lax.rsqrt(jax.lax.fori_loop(0, steps, sum_sq, jnp.zeros((t,), jnp.float32)) / d + 1e-6)

    def logits_step(i, acc):
        c = cols_of(i)
        xn = (x_ref[:, c].astype(jnp.float32) * inv[:, None]
              * (1.0 + s_ref[c].astype(jnp.float32))[None, :]).astype(x_ref.dtype)
        return acc + jnp.dot(xn, qk_ref[c, :].astype(x_ref.dtype), preferred_element_type=jnp.float32)

    logits = jax.lax.fori_loop(0, steps, logits_step, jnp.zeros((t, m), jnp.float32))  # [t, N n]
    z = logits.reshape(t, num_heads, m // num_heads)
    p = jnp.exp(z - jnp.max(z, axis=2, keepdims=True))
    p = (p / jnp.sum(p, axis=2, keepdims=True)).reshape(t, m).astype(x_ref.dtype)
    cols = pl.ds(pl.multiple_of(j * block_d, block_d), block_d)
    upd = jnp.dot(p, vo_ref[:, cols].astype(x_ref.dtype), preferred_element_type=jnp.float32).astype(x_ref.dtype)
    o_ref[...] = x_ref[:, cols] + upd


@functools.partial(jax.jit, static_argnames=("num_heads", "block_d", "chunk", "interpret", "num_warps", "num_stages"))
def adapter_residual(
    x: Float[Array, "b t d"],
    norm_scale: Float[Array, " d"],
    qk: Float[Array, "b d m"],
    vo: Float[Array, "b m d"],
    *,
    num_heads: int,
    block_d: int = BLOCK_D,
    chunk: int = CHUNK,
    interpret: bool | None = None,
    num_warps: int = 4,
    num_stages: int = 2,
) -> Float[Array, "b t d"]:
    """``x`` plus the adapter's update from the folded projections (``force.adapter_precompute``'s ``qk``/``vo``,
    ``m = num_heads x force tokens``, heads major). ``block_d`` output columns per program, ``chunk`` columns per
    step of the norm / logits loops; ``num_warps`` / ``num_stages`` are Triton's."""
    b, t, d = x.shape
    m = qk.shape[2]
    if qk.shape != (b, d, m) or vo.shape != (b, m, d) or norm_scale.shape != (d,):
        raise ValueError(f"adapter_residual: x {x.shape}, norm_scale {norm_scale.shape}, qk {qk.shape}, vo "
                         f"{vo.shape}: expected [b, t, d], [d], [b, d, m], [b, m, d]")
    if m % num_heads or not supported(t, d, num_heads, m // num_heads, block_d, chunk):
        raise ValueError(f"adapter_residual: t={t}, d={d}, m={m} over {num_heads} heads: need t, d, m powers of "
                         f"two >= 16, m / heads a power of two and d a multiple of block_d={block_d} and of "
                         f"chunk={chunk}")

    return pallas_run(functools.partial(_kernel, num_heads=num_heads, block_d=block_d, chunk=chunk),
                      (x, norm_scale, qk, vo),
                      grid=(b, d // block_d),
                      in_specs=[pl.BlockSpec((_SQ, t, d), lambda bi, j: (bi, 0, 0)),
                                pl.BlockSpec((d,), lambda bi, j: (0,)),
                                pl.BlockSpec((_SQ, d, m), lambda bi, j: (bi, 0, 0)),
                                pl.BlockSpec((_SQ, m, d), lambda bi, j: (bi, 0, 0))],
                      out_specs=pl.BlockSpec((_SQ, t, block_d), lambda bi, j: (bi, 0, j)),
                      out_shape=jax.ShapeDtypeStruct(x.shape, x.dtype), name="favla_adapter_residual",
                      interpret=interpret, num_warps=num_warps, num_stages=num_stages)
