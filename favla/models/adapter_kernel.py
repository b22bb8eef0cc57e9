"""The force adapter's update at one ``denoise`` layer-step as one Pallas (Triton) kernel.

Why: with the force side folded into the projections (``force.adapter_precompute``) the adapter per layer-step is
the query RMSNorm, a thin ``[t, D] x [D, N n]`` logits product, a per-head softmax over the n force tokens, a thin
``[t, N n] x [N n, D]`` product and the residual add. On an H100 at batch 1 that is ~5 small kernels of 1.5-2.5 us
(call 3's profile, experiments/results/gpu_full.md), for ~130 KB of weights. Here each program normalises the
action tokens, forms all heads' logits and softmax in registers and writes one column block of ``x + update``.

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

BLOCK_D = 128
"""Output columns per program (8 programs per batch row at the expert's width 1024)."""

_SQ = getattr(pl, "squeezed", None)


def _pow2(n: int, least: int = 16) -> bool:
    return n >= least and n & (n - 1) == 0


def supported(t: int, width: int, num_heads: int, num_force_tokens: int, block_d: int = BLOCK_D) -> bool:
    """Whether the kernel takes these shapes (else the caller uses XLA's ops)."""
    m = num_heads * num_force_tokens
    return (_pow2(t) and _pow2(width) and _pow2(m) and _pow2(num_force_tokens, 1) and _pow2(block_d)
            and width % block_d == 0)


def _kernel(x_ref, s_ref, qk_ref, vo_ref, o_ref, *, num_heads: int, block_d: int):
    j = pl.program_id(1)
    x = x_ref[...]  # [t, D]
    t, _ = x.shape
    xf = x.astype(jnp.float32)
    var = jnp.mean(xf * xf, axis=1, keepdims=True)
    xn = (xf * jax.lax.rsqrt(var + 1e-6) * (1.0 + s_ref[...].astype(jnp.float32))[None, :]).astype(x.dtype)
    logits = jnp.dot(xn, qk_ref[...].astype(x.dtype), preferred_element_type=jnp.float32)  # [t, N n]
    m = logits.shape[1]
    z = logits.reshape(t, num_heads, m // num_heads)
    p = jnp.exp(z - jnp.max(z, axis=2, keepdims=True))
    p = (p / jnp.sum(p, axis=2, keepdims=True)).reshape(t, m).astype(x.dtype)
    cols = pl.ds(pl.multiple_of(j * block_d, block_d), block_d)
    upd = jnp.dot(p, vo_ref[:, cols].astype(x.dtype), preferred_element_type=jnp.float32).astype(x.dtype)
    o_ref[...] = x_ref[:, cols] + upd


@functools.partial(jax.jit, static_argnames=("num_heads", "block_d", "interpret", "num_warps"))
def adapter_residual(
    x: Float[Array, "b t d"],
    norm_scale: Float[Array, " d"],
    qk: Float[Array, "b d m"],
    vo: Float[Array, "b m d"],
    *,
    num_heads: int,
    block_d: int = BLOCK_D,
    interpret: bool | None = None,
    num_warps: int = 4,
) -> Float[Array, "b t d"]:
    """``x`` plus the adapter's update from the folded projections (``force.adapter_precompute``'s ``qk``/``vo``,
    ``m = num_heads x force tokens``, heads major)."""
    b, t, d = x.shape
    m = qk.shape[2]
    if qk.shape != (b, d, m) or vo.shape != (b, m, d) or norm_scale.shape != (d,):
        raise ValueError(f"adapter_residual: x {x.shape}, norm_scale {norm_scale.shape}, qk {qk.shape}, vo "
                         f"{vo.shape}: expected [b, t, d], [d], [b, d, m], [b, m, d]")
    if m % num_heads or not supported(t, d, num_heads, m // num_heads, block_d):
        raise ValueError(f"adapter_residual: t={t}, d={d}, m={m} over {num_heads} heads: need t, d, m powers of "
                         f"two >= 16, m / heads a power of two and d a multiple of block_d={block_d}")

    def call(interp: bool, *operands):
        return pl.pallas_call(
            functools.partial(_kernel, num_heads=num_heads, block_d=block_d),
            grid=(b, d // block_d),
            in_specs=[pl.BlockSpec((_SQ, t, d), lambda bi, j: (bi, 0, 0)),
                      pl.BlockSpec((d,), lambda bi, j: (0,)),
                      pl.BlockSpec((_SQ, d, m), lambda bi, j: (bi, 0, 0)),
                      pl.BlockSpec((_SQ, m, d), lambda bi, j: (bi, 0, 0))],
            out_specs=pl.BlockSpec((_SQ, t, block_d), lambda bi, j: (bi, 0, j)),
            out_shape=jax.ShapeDtypeStruct(x.shape, x.dtype),
            interpret=interp,
            name="favla_adapter_residual",
            **({} if interp else {"compiler_params": _triton_params(num_warps)}),
        )(*operands)

    operands = (x, norm_scale, qk, vo)
    if interpret is None:  # chosen when lowering: Triton for CUDA, the interpreter elsewhere
        return jax.lax.platform_dependent(*operands, cuda=functools.partial(call, False),
                                          default=functools.partial(call, True))
    return call(interpret, *operands)


def _triton_params(num_warps: int):
    from jax.experimental.pallas import triton as plgpu

    return plgpu.CompilerParams(num_warps=num_warps, num_stages=2)
