"""Attention masks as the decoder and the cached-key paths use them: the masked-logit value, a boolean mask as an
additive bias, and masked zero keys appended to a KV cache. Masked keys change no output."""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

BIG_NEG = -2.3819763e38
"""The masked-logit value of every attention path (openpi / big_vision's): finite, so a fully masked block gives
exp(0) = 1 in an online softmax, never NaN."""


def pad_cache(k: Array, v: Array, valid: Bool[Array, "b s"], block_k: int = 64, axis: int = 2,
              length: int | None = None):
    """Zero keys/values and ``False`` validity appended along ``axis`` (the sequence axis of the stacked cache
    ``[depth, b, s, kv, h]``) up to a multiple of ``block_k``, or up to ``length`` keys when given; masked keys
    change no output."""
    s = k.shape[axis]
    extra = -s % block_k if length is None else length - s
    if extra < 0:
        raise ValueError(f"pad_cache: length={length} is shorter than the {s} cached keys")
    if not extra:
        return k, v, valid
    widths = [(0, 0)] * k.ndim
    widths[axis] = (0, extra)
    return jnp.pad(k, widths), jnp.pad(v, widths), jnp.pad(valid, ((0, 0), (0, extra)))


def mask_to_bias(mask: Bool[Array, "b t s"]) -> Float[Array, "b t s"]:
    """Additive float32 logit bias of a boolean attention mask (computed once per call, shared by every layer)."""
    return jnp.where(mask, 0.0, BIG_NEG).astype(jnp.float32)
