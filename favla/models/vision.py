"""SigLIP-style ViT image encoder (sizes from ``VisionConfig``; nothing hard-coded).

Patch embedding (a stride-``p`` conv written as reshape + matmul, kernel stored HWIO like a flax Conv), learned
position embedding, pre-norm encoder blocks (LayerNorm -> multi-head attention -> residual, LayerNorm -> GELU MLP ->
residual) stacked over depth and run with ``lax.scan``, a final LayerNorm and a linear head to the VLM width (openpi
uses SigLIP with ``pool_type="none"`` and ``num_classes = VLM width`` — every patch becomes one prefix token).

Param layout (``L`` = depth, ``W`` = width, ``n`` = heads, ``h = W / n``)::

    embedding/kernel [p, p, 3, W], embedding/bias [W]
    pos_embedding [1, tokens, W]
    encoder/layers/ln_1/{scale,bias} [L, W]
    encoder/layers/attn/{query,key,value}/kernel [L, W, n, h], .../bias [L, n, h]
    encoder/layers/attn/out/kernel [L, n, h, W], out/bias [L, W]
    encoder/layers/ln_2/{scale,bias} [L, W]
    encoder/layers/mlp/fc1/kernel [L, W, mlp], fc1/bias [L, mlp], fc2/kernel [L, mlp, W], fc2/bias [L, W]
    encoder/encoder_norm/{scale,bias} [W]
    head/kernel [W, D_vlm], head/bias [D_vlm]
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from favla.models import init
from favla.models.config import VisionConfig
from favla.models.transformer import cudnn_attention


def layer_norm(x: Array, p: dict[str, Array], eps: float = 1e-6) -> Array:
    xf = x.astype(jnp.float32)
    mean = jnp.mean(xf, axis=-1, keepdims=True)
    var = jnp.mean(jnp.square(xf - mean), axis=-1, keepdims=True)
    y = (xf - mean) * jax.lax.rsqrt(var + eps) * p["scale"].astype(jnp.float32) + p["bias"].astype(jnp.float32)
    return y.astype(x.dtype)


def dense(p: dict[str, Array], x: Array) -> Array:
    return x @ p["kernel"].astype(x.dtype) + p["bias"].astype(x.dtype)


def init_dense(rng: jax.Array, d_in: int, d_out: int, dtype, zero: bool = False) -> dict[str, Array]:
    k = init.zeros((d_in, d_out), dtype) if zero else init.normal(rng, (d_in, d_out), d_in, dtype)
    return {"kernel": k, "bias": init.zeros((d_out,), dtype)}


def _ln(shape, dtype):
    return {"scale": init.ones(shape, dtype), "bias": init.zeros(shape, dtype)}


def init_vision(rng: jax.Array, cfg: VisionConfig, image_size: int, out_width: int, dtype) -> dict[str, Any]:
    W, L, n, p = cfg.width, cfg.depth, cfg.num_heads, cfg.patch_size
    h = W // n
    tokens = (image_size // p) ** 2
    ks = jax.random.split(rng, 9)

    def nrm(k, shape, fan_in):
        return init.normal(k, shape, fan_in, dtype)

    attn = {
        name: {"kernel": nrm(ks[i], (L, W, n, h), W), "bias": init.zeros((L, n, h), dtype)}
        for i, name in enumerate(("query", "key", "value"))
    }
    attn["out"] = {"kernel": nrm(ks[3], (L, n, h, W), W), "bias": init.zeros((L, W), dtype)}
    layers = {
        "ln_1": _ln((L, W), dtype),
        "attn": attn,
        "ln_2": _ln((L, W), dtype),
        "mlp": {
            "fc1": {"kernel": nrm(ks[4], (L, W, cfg.mlp_dim), W), "bias": init.zeros((L, cfg.mlp_dim), dtype)},
            "fc2": {"kernel": nrm(ks[5], (L, cfg.mlp_dim, W), cfg.mlp_dim), "bias": init.zeros((L, W), dtype)},
        },
    }
    return {
        "embedding": {"kernel": nrm(ks[6], (p, p, 3, W), p * p * 3), "bias": init.zeros((W,), dtype)},
        "pos_embedding": nrm(ks[7], (1, tokens, W), W),
        "encoder": {"layers": layers, "encoder_norm": _ln((W,), dtype)},
        "head": init_dense(ks[8], W, out_width, dtype),
    }


def fuse_layer(lp: dict[str, Any], mlp_multiple: int = 128) -> dict[str, Any]:
    """One encoder layer in the inference layout: Q/K/V as one ``[W, 3W]`` dense, the output as ``[W, W]`` (see
    ``transformer.fuse_layer``), and the MLP's hidden width zero-padded up to a multiple of ``mlp_multiple``.

    The padding is exact (GELU(0) = 0 meets zero rows of fc2) and done once here: So400m's 4304 is not a multiple of
    the GEMM tiles, and on an H100 XLA otherwise pads both MLP weights on every call (two copy kernels per layer,
    ~12 us at batch 1 in an H100 prefill profile).
    """
    a = lp["attn"]
    w = a["query"]["kernel"].shape[0]
    qkv = {
        "kernel": jnp.concatenate([a[n]["kernel"].reshape(w, -1) for n in ("query", "key", "value")], axis=1),
        "bias": jnp.concatenate([a[n]["bias"].reshape(-1) for n in ("query", "key", "value")]),
    }
    out = {"kernel": a["out"]["kernel"].reshape(-1, w), "bias": a["out"]["bias"]}
    fc1, fc2 = lp["mlp"]["fc1"], lp["mlp"]["fc2"]
    extra = -fc1["kernel"].shape[1] % mlp_multiple
    mlp = {
        "fc1": {"kernel": jnp.pad(fc1["kernel"], ((0, 0), (0, extra))), "bias": jnp.pad(fc1["bias"], (0, extra))},
        "fc2": {"kernel": jnp.pad(fc2["kernel"], ((0, extra), (0, 0))), "bias": fc2["bias"]},
    }
    return {**lp, "attn": {"qkv": qkv, "out": out}, "mlp": mlp}


def patch_embed(params: dict[str, Any], cfg: VisionConfig, images: Float[Array, "b hh ww 3"],
                dtype) -> Float[Array, "b tokens width"]:
    """Non-overlapping ``patch_size`` patches, linearly embedded, plus the learned position embedding."""
    b, hh, ww, c = images.shape
    p = cfg.patch_size
    x = images.astype(dtype).reshape(b, hh // p, p, ww // p, p, c).transpose(0, 1, 3, 2, 4, 5)
    x = x.reshape(b, (hh // p) * (ww // p), p * p * c)
    kernel = params["embedding"]["kernel"].reshape(p * p * c, -1).astype(dtype)
    x = x @ kernel + params["embedding"]["bias"].astype(dtype)
    return x + params["pos_embedding"].astype(dtype)


def encode(params: dict[str, Any], cfg: VisionConfig, images: Float[Array, "b hh ww 3"], dtype,
           attention: str = "xla") -> Array:
    """Images in [-1, 1] -> ``[b, tokens, D_vlm]`` patch tokens. ``attention`` (``impl.ATTENTION_IMPLS``): each
    layer's attention as XLA's einsums or one cuDNN flash-attention kernel (``transformer.cudnn_attention``)."""
    x = patch_embed(params, cfg, images, dtype)
    n = cfg.num_heads
    scale = (cfg.width // n) ** -0.5

    def block(x, lp):
        y = layer_norm(x, lp["ln_1"])
        a = lp["attn"]
        if "qkv" in a:  # fused inference layout (``fuse_layer``)
            q, k, v = (t.reshape(*y.shape[:2], n, -1) for t in jnp.split(dense(a["qkv"], y), 3, axis=-1))
        else:
            q, k, v = (jnp.einsum("btd,dnh->btnh", y, a[name]["kernel"].astype(dtype)) + a[name]["bias"].astype(dtype)
                       for name in ("query", "key", "value"))
        o = cudnn_attention(q, k, v, None, scale=scale, impl=attention)
        if o is None:
            logits = jnp.einsum("btnh,bsnh->bnts", q * jnp.asarray(scale, dtype), k,
                                preferred_element_type=jnp.float32)
            probs = jax.nn.softmax(logits, axis=-1).astype(dtype)
            o = jnp.einsum("bnts,bsnh->btnh", probs, v)
        if "qkv" in a:
            x = x + dense(a["out"], o.reshape(*o.shape[:2], -1))
        else:
            x = x + jnp.einsum("btnh,nhd->btd", o, a["out"]["kernel"].astype(dtype)) + a["out"]["bias"].astype(dtype)
        y = layer_norm(x, lp["ln_2"])
        y = jax.nn.gelu(dense(lp["mlp"]["fc1"], y), approximate=True)
        return x + dense(lp["mlp"]["fc2"], y), None

    layers = params["encoder"]["layers"]
    if isinstance(layers, list):  # per-layer params (model.prepare_inference_params): no stacked-weight slicing
        for lp in layers:
            x, _ = block(x, lp)
    else:
        x, _ = jax.lax.scan(block, x, layers)
    x = layer_norm(x, params["encoder"]["encoder_norm"])
    return dense(params["head"], x)
