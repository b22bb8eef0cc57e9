"""LoRA for the decoder's einsum weights, and the freeze mask that goes with it.

Every adapted weight lives in a dict ``{"w": W, "lora_a": A, "lora_b": B}``; the layer computes
``einsum(x, W) + (alpha / r) * einsum(einsum(x, A), B)`` with ``B`` zero-initialised, so a fresh LoRA leaves the model
unchanged. The factorisation keeps each site's head structure (per-head low-rank updates for Q/K/V, a rank-r bottleneck
through all heads for the output projection) so that the shapes of ``W`` stay exactly openpi's:

==================  ===================  ======================  ==================
site                W                    A                       B
==================  ===================  ======================  ==================
``q_einsum``        [N, D, H]            [N, D, r]               [N, r, H]
``kv_einsum``       [2, K, D, H]         [2, K, D, r]            [2, K, r, H]
``attn_vec_einsum`` [N, H, D]            [N, H, r]               [r, D]
``gating_einsum``   [2, D, F]            [2, D, r]               [2, r, F]
``linear``          [F, D]               [F, r]                  [r, D]
==================  ===================  ======================  ==================
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from favla.models import init
from favla.types import PyTree

# site -> (base equation, A equation, B equation)
SITES: dict[str, tuple[str, str, str]] = {
    "q_einsum": ("btd,ndh->btnh", "btd,ndr->btnr", "btnr,nrh->btnh"),
    "kv_einsum": ("bsd,ckdh->cbskh", "bsd,ckdr->cbskr", "cbskr,ckrh->cbskh"),
    "attn_vec_einsum": ("btnh,nhd->btd", "btnh,nhr->btr", "btr,rd->btd"),
    "gating_einsum": ("btd,cdf->cbtf", "btd,cdr->cbtr", "cbtr,crf->cbtf"),
    "linear": ("btf,fd->btd", "btf,fr->btr", "btr,rd->btd"),
}


def lora_shapes(site: str, w_shape: tuple[int, ...], rank: int) -> tuple[tuple[int, ...], tuple[int, ...]]:
    """Shapes of (A, B) for a weight of shape ``w_shape`` at ``site``."""
    if site == "q_einsum":
        n, d, h = w_shape
        return (n, d, rank), (n, rank, h)
    if site == "kv_einsum":
        c, k, d, h = w_shape
        return (c, k, d, rank), (c, k, rank, h)
    if site == "attn_vec_einsum":
        n, h, d = w_shape
        return (n, h, rank), (rank, d)
    if site == "gating_einsum":
        c, d, f = w_shape
        return (c, d, rank), (c, rank, f)
    if site == "linear":
        f, d = w_shape
        return (f, rank), (rank, d)
    raise ValueError(f"unknown LoRA site {site!r}")


def init_lora(
    rng: jax.Array, site: str, w_shape: tuple[int, ...], rank: int, dtype, depth: int | None = None
) -> dict[str, jax.Array]:
    """A ~ N(0, 1/fan_in) over the contracted input, B = 0 (a fresh LoRA is the identity update); ``depth`` adds a
    leading stacked-layers axis."""
    a_shape, b_shape = lora_shapes(site, w_shape, rank)
    if depth is not None:
        a_shape, b_shape = (depth, *a_shape), (depth, *b_shape)
    fan_in = w_shape[-2] if site != "attn_vec_einsum" else w_shape[0] * w_shape[1]
    return {"lora_a": init.normal(rng, a_shape, fan_in, dtype), "lora_b": init.zeros(b_shape, dtype)}


def einsum(site: str, x: jax.Array, p: dict[str, jax.Array], scale: float) -> jax.Array:
    """Apply the site's einsum with ``p["w"]`` plus the LoRA update when ``p`` carries one."""
    eq, eq_a, eq_b = SITES[site]
    w = p["w"].astype(x.dtype)
    y = jnp.einsum(eq, x, w)
    if "lora_a" in p:
        t = jnp.einsum(eq_a, x, p["lora_a"].astype(x.dtype))
        y = y + scale * jnp.einsum(eq_b, t, p["lora_b"].astype(x.dtype))
    return y


# site -> equation of the merged update A B (leading ``l`` = stacked layers)
MERGE_EQ: dict[str, str] = {
    "q_einsum": "lndr,lnrh->lndh",
    "kv_einsum": "lckdr,lckrh->lckdh",
    "attn_vec_einsum": "lnhr,lrd->lnhd",
    "gating_einsum": "lcdr,lcrf->lcdf",
    "linear": "lfr,lrd->lfd",
}


def merge(layers: PyTree, scale: float) -> PyTree:
    """Fold every LoRA update of a stacked expert's ``layers`` into its weight: ``W + scale * A B`` (summed in float32,
    stored in W's dtype), factors dropped. For inference: the same function with 10 fewer products per layer."""

    out: dict = {}
    for group, sub in layers.items():
        if group not in ("attn", "mlp"):
            out[group] = sub
            continue
        out[group] = {}
        for site, p in sub.items():
            if "lora_a" not in p:
                out[group][site] = p
                continue
            delta = jnp.einsum(MERGE_EQ[site], p["lora_a"].astype(jnp.float32), p["lora_b"].astype(jnp.float32))
            out[group][site] = {"w": (p["w"].astype(jnp.float32) + scale * delta).astype(p["w"].dtype)}
    return out


def is_lora_path(path: tuple) -> bool:
    """True for a key path that ends in a LoRA factor."""
    last = path[-1]
    name = getattr(last, "key", getattr(last, "name", last))
    return name in ("lora_a", "lora_b")


def freeze_mask(params: PyTree, frozen_top_level: tuple[str, ...]) -> PyTree:
    """Bool pytree: False (frozen) for leaves under ``frozen_top_level`` keys unless they are LoRA factors."""

    def trainable(path, _leaf) -> bool:
        top = getattr(path[0], "key", None)
        return bool(top not in frozen_top_level or is_lora_path(path))

    return jax.tree_util.tree_map_with_path(trainable, params)
