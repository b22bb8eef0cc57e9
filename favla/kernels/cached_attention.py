"""The action expert's attention over the prefix KV cache as one Pallas (Triton) kernel.

Why a kernel: at batch 1 a ``denoise`` layer-step attends 32 action tokens to ~570 cached keys. XLA runs that as
about ten small kernels (the cache/new-token K and V concatenations, the QK product, the mask select, softmax's
max / exp / sum / scale, the PV product), each 1.6-3.4 us on an H100 and latency-bound: ~19 us of a ~72 us
layer-step in an H100 profile (experiments/results/gpu_full.md). This kernel reads the cached keys and values
in place (the layer's slice of the stacked cache, no concatenation) and the new tokens' separately, and does the
masked softmax and both products in registers: flash attention's online softmax, one program per (batch row,
query head, key split).

Math: ``softmax(q k^T + bias) v`` over the keys ``[cache ; new]``, exactly what :func:`transformer.attention` gives
for the mask the bias encodes (``0`` where visible, :data:`BIG_NEG` where not); logits, softmax and accumulation
in float32. ``q`` is already scaled and RoPE'd.

Shapes the Triton backend needs (:func:`supported`): the query and key-block lengths and the head dimension are
powers of two (>= 16) and the cache length is a multiple of the key block (``pad_cache`` pads it once per call).
Lowered for CUDA it is a Triton kernel, elsewhere Pallas' interpreter (tests, slow; :mod:`pallas_common`). Lowering
for CUDA works on a machine without a GPU (``jit(...).trace(...).lower(lowering_platforms=("cuda",))``), which is
how the tests check the Triton lowering at the full model's shapes.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl
from jaxtyping import Array, Bool, Float

from favla.kernels.pallas_common import SQUEEZED as _SQ
from favla.kernels.pallas_common import pallas_run, pow2
from favla.models.masks import BIG_NEG, mask_to_bias, pad_cache  # noqa: F401 -- this module's API too

BLOCK_K = 64
"""Keys per inner step: [32, 256] x [256, 64] logits and a [64, 256] value block per iteration."""

def supported(t: int, head_dim: int, cache_len: int, block_k: int = BLOCK_K) -> bool:
    """Whether the kernel takes these shapes (else the caller uses XLA's attention)."""
    return pow2(t) and pow2(head_dim) and pow2(block_k) and cache_len % block_k == 0 and cache_len > 0


def _kernel(q_ref, kc_ref, vc_ref, kn_ref, vn_ref, bc_ref, bn_ref, *out_refs, block_k: int, chunks: int,
            num_splits: int, heads: int):
    split = pl.program_id(2)
    q = q_ref[...]  # [t, h], or [t, heads, h] for a program over several query heads of one kv group
    t, h = q.shape[0], q.shape[-1]
    rows = t * heads
    q = q.reshape(rows, h)  # row = token * heads + head

    def rows_bias(bias):  # [t, keys] -> [rows, keys]: every head of a token sees the token's mask
        if heads == 1:
            return bias
        return jnp.broadcast_to(bias[:, None, :], (t, heads, bias.shape[1])).reshape(rows, bias.shape[1])

    def update(carry, k, v, bias):
        m, l, acc = carry
        s = jax.lax.dot_general(q, k, (((1,), (1,)), ((), ())), preferred_element_type=jnp.float32) + rows_bias(bias)
        m_new = jnp.maximum(m, jnp.max(s, axis=1))
        alpha = jnp.exp(m - m_new)
        p = jnp.exp(s - m_new[:, None])
        l = alpha * l + jnp.sum(p, axis=1)
        acc = alpha[:, None] * acc + jnp.dot(p.astype(v.dtype), v, preferred_element_type=jnp.float32)
        return m_new, l, acc

    carry = (jnp.full((rows,), BIG_NEG, jnp.float32), jnp.zeros((rows,), jnp.float32),
             jnp.zeros((rows, h), jnp.float32))
    # The new tokens belong to split 0 (other splits see them fully masked): every query sees at least itself, so
    # split 0's running max is a real logit, and a split whose keys are all masked gets weight 0 in the combine.
    own = (split != 0).astype(jnp.float32) * BIG_NEG
    carry = update(carry, kn_ref[...].astype(q.dtype), vn_ref[...].astype(q.dtype), bn_ref[...] + own)
    per_split = chunks // num_splits

    def body(i, carry):
        start = pl.multiple_of((split * per_split + i) * block_k, block_k)
        sl = pl.ds(start, block_k)
        return update(carry, kc_ref[sl, :].astype(q.dtype), vc_ref[sl, :].astype(q.dtype), bc_ref[:, sl])

    m, l, acc = jax.lax.fori_loop(0, per_split, body, carry)
    shape = (t, h) if heads == 1 else (t, heads, h)
    if num_splits == 1:
        (o_ref,) = out_refs
        o_ref[...] = (acc / l[:, None]).reshape(shape).astype(o_ref.dtype)
    else:
        acc_ref, m_ref, l_ref = out_refs
        acc_ref[...] = acc.reshape(shape)
        m_ref[...] = m.reshape(shape[:-1])
        l_ref[...] = l.reshape(shape[:-1])


def _splits(chunks: int, num_splits: int) -> int:
    """The largest divisor of ``chunks`` not above ``num_splits`` (each split runs the same number of blocks)."""
    return max(d for d in range(1, min(num_splits, chunks) + 1) if chunks % d == 0)


@functools.partial(jax.jit, static_argnames=("layer", "block_k", "num_splits", "heads_per_program", "interpret",
                                             "num_warps", "num_stages"))
def cached_attention(
    q: Float[Array, "b t n h"],
    k_new: Float[Array, "b t kv h"],
    v_new: Float[Array, "b t kv h"],
    k_cache: Float[Array, "depth b s kv h"],
    v_cache: Float[Array, "depth b s kv h"],
    bias_cache: Float[Array, "b t s"],
    bias_new: Float[Array, "b t t"],
    *,
    layer: int,
    block_k: int = BLOCK_K,
    num_splits: int = 1,
    heads_per_program: int = 1,
    interpret: bool | None = None,
    num_warps: int = 4,
    num_stages: int = 2,
) -> Float[Array, "b t n h"]:
    """Attention of the new tokens' queries over ``[cache layer ; new tokens]``; output in ``q``'s dtype.

    ``k_cache``/``v_cache`` are the whole stacked cache: the kernel reads layer ``layer``'s slice in place.
    ``num_splits`` > 1 splits the cached keys over more programs (flash-decoding) and merges the partial softmaxes
    with a small XLA reduction; 1 keeps it one kernel. Grouped-query heads (``n`` a multiple of ``kv``) share
    their group's keys; ``heads_per_program`` > 1 runs that many heads of one group in one program, so each key
    block is loaded once for all of them and the products have ``t x heads`` rows. ``num_warps`` /
    ``num_stages``: Triton's (``favla.kernels.bench`` sweeps them).
    """
    b, t, n, h = q.shape
    depth, _, s, kvh, _ = k_cache.shape
    if not supported(t, h, s, block_k):
        raise ValueError(f"cached_attention: q [b, t={t}, n, h={h}] with a cache of length {s}: need t, h, "
                         f"block_k={block_k} powers of two >= 16 and the cache length a multiple of block_k "
                         "(pad_cache)")
    if not 0 <= layer < depth:
        raise ValueError(f"cached_attention: layer={layer} outside the cache's depth {depth}")
    for name, x, want in (("k_new", k_new, (b, t, kvh, h)), ("v_new", v_new, (b, t, kvh, h)),
                          ("v_cache", v_cache, k_cache.shape), ("bias_cache", bias_cache, (b, t, s)),
                          ("bias_new", bias_new, (b, t, t))):
        if x.shape != want:
            raise ValueError(f"cached_attention: {name} has shape {x.shape}, expected {want}")
    if n % kvh:
        raise ValueError(f"cached_attention: {n} query heads do not group over {kvh} kv heads")
    g = n // kvh
    hp = heads_per_program
    if hp < 1 or g % hp or (hp > 1 and not pow2(hp, 2)):
        raise ValueError(f"cached_attention: heads_per_program={hp} must be 1 or a power of two dividing the "
                         f"{g} query heads per kv head")
    chunks = s // block_k
    splits = _splits(chunks, num_splits)
    hd = _SQ if hp == 1 else hp  # the head axis of a program's blocks (dropped for one head)

    in_specs = [
        pl.BlockSpec((_SQ, t, hd, h), lambda bi, hi, si: (bi, 0, hi, 0)),
        pl.BlockSpec((_SQ, _SQ, s, _SQ, h), lambda bi, hi, si: (layer, bi, 0, hi * hp // g, 0)),
        pl.BlockSpec((_SQ, _SQ, s, _SQ, h), lambda bi, hi, si: (layer, bi, 0, hi * hp // g, 0)),
        pl.BlockSpec((_SQ, t, _SQ, h), lambda bi, hi, si: (bi, 0, hi * hp // g, 0)),
        pl.BlockSpec((_SQ, t, _SQ, h), lambda bi, hi, si: (bi, 0, hi * hp // g, 0)),
        pl.BlockSpec((_SQ, t, s), lambda bi, hi, si: (bi, 0, 0)),
        pl.BlockSpec((_SQ, t, t), lambda bi, hi, si: (bi, 0, 0)),
    ]
    if splits == 1:
        out_shape = [jax.ShapeDtypeStruct((b, t, n, h), q.dtype)]
        out_specs = [pl.BlockSpec((_SQ, t, hd, h), lambda bi, hi, si: (bi, 0, hi, 0))]
    else:
        out_shape = [jax.ShapeDtypeStruct((b, splits, t, n, h), jnp.float32),
                     jax.ShapeDtypeStruct((b, splits, t, n), jnp.float32),
                     jax.ShapeDtypeStruct((b, splits, t, n), jnp.float32)]
        out_specs = [pl.BlockSpec((_SQ, _SQ, t, hd, h), lambda bi, hi, si: (bi, si, 0, hi, 0)),
                     pl.BlockSpec((_SQ, _SQ, t, hd), lambda bi, hi, si: (bi, si, 0, hi)),
                     pl.BlockSpec((_SQ, _SQ, t, hd), lambda bi, hi, si: (bi, si, 0, hi))]

    outs = pallas_run(functools.partial(_kernel, block_k=block_k, chunks=chunks, num_splits=splits, heads=hp),
                      (q, k_cache, v_cache, k_new, v_new, bias_cache, bias_new), grid=(b, n // hp, splits),
                      in_specs=in_specs, out_specs=out_specs, out_shape=out_shape, name="favla_cached_attention",
                      interpret=interpret, num_warps=num_warps, num_stages=num_stages)
    if splits == 1:
        return outs[0]
    acc, m, l = outs  # merge the splits' partial softmaxes: weights exp(m_i - max_i m_i)
    w = jnp.exp(m - jnp.max(m, axis=1, keepdims=True))  # [b, splits, t, n]
    out = jnp.sum(w[..., None] * acc, axis=1) / jnp.sum(w * l, axis=1)[..., None]
    return out.astype(q.dtype)

