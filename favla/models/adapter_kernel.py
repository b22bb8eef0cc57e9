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

from favla.models.pallas_common import SQUEEZED as _SQ
from favla.models.pallas_common import pallas_run, pow2

BLOCK_D = 128
"""Output columns per program (8 programs per batch row at the expert's width 1024)."""

def supported(t: int, width: int, num_heads: int, num_force_tokens: int, block_d: int = BLOCK_D) -> bool:
    """Whether the kernel takes these shapes (else the caller uses XLA's ops)."""
    m = num_heads * num_force_tokens
    return (pow2(t) and pow2(width) and pow2(m) and pow2(num_force_tokens, 1) and pow2(block_d)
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

    return pallas_run(functools.partial(_kernel, num_heads=num_heads, block_d=block_d), (x, norm_scale, qk, vo),
                      grid=(b, d // block_d),
                      in_specs=[pl.BlockSpec((_SQ, t, d), lambda bi, j: (bi, 0, 0)),
                                pl.BlockSpec((d,), lambda bi, j: (0,)),
                                pl.BlockSpec((_SQ, d, m), lambda bi, j: (bi, 0, 0)),
                                pl.BlockSpec((_SQ, m, d), lambda bi, j: (bi, 0, 0))],
                      out_specs=pl.BlockSpec((_SQ, t, block_d), lambda bi, j: (bi, 0, j)),
                      out_shape=jax.ShapeDtypeStruct(x.shape, x.dtype), name="favla_adapter_residual",
                      interpret=interpret, num_warps=num_warps)
