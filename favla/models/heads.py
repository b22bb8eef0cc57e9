"""Small heads: the FAVLA force variance head and the baselines' extra modules (TA-VLA token, ForceVLA fusion).

Force variance head and the paper's "input dimension 6144"
-------------------------------------------------------------
The paper feeds "the VLF token corresponding to the learnable input token" to an MLP (hidden 256, 128; GELU;
dropout 0.1) whose input is 6144-wide and which has 1.6M parameters. One VLM state is 2048-wide, and
6144 x 256 + 256 + 256 x 128 + 128 + 128 + 1 = 1,606,145 ~ 1.6M, so the input is three 2048-wide vectors. We read
them from the SAME single learnable variance token: its hidden states after the last ``variance_readout_layers = 3``
VLM layers, each passed through the VLM's final RMSNorm, concatenated (3 x 2048 = 6144 at full size;
``3 x vlm.width`` in general). This keeps "one learnable token, read out from H_VLF" while matching both the input
width and the parameter count; multi-layer read-outs are a standard way to give a probe access to intermediate
features. Output: ``nu_hat = sigmoid(MLP(.))`` in [0, 1].
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

from favla.models import init
from favla.models import transformer as tfm
from favla.models.config import GemmaConfig, ModelConfig
from favla.models.vision import dense, init_dense


def _dropout(rng, x, rate):
    keep = jax.random.bernoulli(rng, 1.0 - rate, x.shape)
    return jnp.where(keep, x / (1.0 - rate), 0.0).astype(x.dtype)


# ------------------------------------------------------------------------------------------------- variance head
def init_variance_head(rng: jax.Array, cfg: ModelConfig, dtype) -> dict[str, Any]:
    ks = jax.random.split(rng, len(cfg.variance_hidden) + 2)
    width = cfg.vlm.width
    dims = (cfg.variance_readout_layers * width, *cfg.variance_hidden, 1)
    mlp = {f"fc{i + 1}": init_dense(ks[i], dims[i], dims[i + 1], dtype) for i in range(len(dims) - 1)}
    query = init.normal(ks[-1], (1, width), width, dtype)
    return {"query": query, "mlp": mlp}


def variance_head(
    params: dict[str, Any],
    cfg: ModelConfig,
    readout: Float[Array, "depth b d"],
    final_norm_scale: Array,
    *,
    rng: jax.Array | None = None,
    train: bool = False,
) -> Float[Array, " b"]:
    """``readout``: the variance token's state after every VLM layer; uses the last ``variance_readout_layers``."""
    r = cfg.variance_readout_layers
    states = tfm.rms_norm(readout[-r:], final_norm_scale)  # [r, b, d]
    x = jnp.transpose(states, (1, 0, 2)).reshape(states.shape[1], -1).astype(jnp.float32)
    n = len(params["mlp"])
    keys = jax.random.split(rng, n) if (train and rng is not None and cfg.variance_dropout > 0) else None
    for i in range(n):
        x = dense(jax.tree.map(lambda a: a.astype(jnp.float32), params["mlp"][f"fc{i + 1}"]), x)
        if i < n - 1:
            x = jax.nn.gelu(x, approximate=False)
            if keys is not None:
                x = _dropout(keys[i], x, cfg.variance_dropout)
    return jax.nn.sigmoid(x[:, 0])


# ----------------------------------------------------------------------------------------------------- TA-VLA
def init_ta_token(rng: jax.Array, cfg: ModelConfig, dtype) -> dict[str, Any]:
    k1, k2 = jax.random.split(rng)
    hidden = cfg.ta_hidden or cfg.expert.width
    return {
        "fc1": init_dense(k1, cfg.force_history_len * cfg.force_dim, hidden, dtype),
        "fc2": init_dense(k2, hidden, cfg.expert.width, dtype),
    }


def ta_token(params: dict[str, Any], force_history: Float[Array, "b tau f"], dtype) -> Float[Array, "b 1 d"]:
    """TA-VLA's single force-history token: flatten(history) -> Linear -> swish -> Linear."""
    x = force_history.astype(dtype).reshape(force_history.shape[0], -1)
    return dense(params["fc2"], jax.nn.swish(dense(params["fc1"], x)))[:, None]


# --------------------------------------------------------------------------------------------------- ForceVLA
def forcevla_block_config(cfg: ModelConfig) -> GemmaConfig:
    return GemmaConfig(
        width=cfg.vlm.width,
        depth=1,
        mlp_dim=cfg.forcevla_mlp_dim,
        num_heads=cfg.vlm.num_heads,
        num_kv_heads=cfg.vlm.num_kv_heads,
        head_dim=cfg.vlm.head_dim,
    )


def init_forcevla(rng: jax.Array, cfg: ModelConfig, dtype) -> dict[str, Any]:
    ks = jax.random.split(rng, 6)
    w, m, e = cfg.vlm.width, cfg.forcevla_mlp_dim, cfg.forcevla_num_experts
    return {
        "force_in": init_dense(ks[0], cfg.force_dim, w, dtype),
        "block": tfm.init_expert(ks[1], forcevla_block_config(cfg), None, dtype),
        "moe": {
            "norm": {"scale": init.zeros((w,), dtype)},
            "router": init_dense(ks[2], w, e, dtype),
            "fc1": init.normal(ks[3], (e, w, m), w, dtype),
            "fc2": init.normal(ks[4], (e, m, w), m, dtype),
        },
        # Zero-init so a fresh fusion module starts as plain pi0 (like the adapter's zero output projection).
        "out": init_dense(ks[5], w, cfg.expert.width, dtype, zero=True),
    }


def forcevla_fusion(
    params: dict[str, Any],
    cfg: ModelConfig,
    vlm_out: Float[Array, "b s d"],
    prefix_mask: Bool[Array, "b s"],
    force: Float[Array, "b f"],
) -> Float[Array, "b h d_e"]:
    """ForceVLA's FVLMoE: [VLM outputs; force token] -> transformer block -> top-1 MoE (residual) -> last H tokens
    -> Dense to the expert width. Invalid prefix positions are zeroed so they carry nothing (e.g. a missing camera)."""
    dtype = vlm_out.dtype
    ftok = dense(params["force_in"], force.astype(dtype))[:, None]
    x = jnp.concatenate([vlm_out, ftok], axis=1)
    mask = jnp.concatenate([prefix_mask, jnp.ones((x.shape[0], 1), bool)], axis=1)
    attn = tfm.make_attn_mask(mask, jnp.zeros(mask.shape[1], bool))
    positions = jnp.cumsum(mask.astype(jnp.int32), axis=1) - 1
    (x,), _, _ = tfm.forward([params["block"]], [forcevla_block_config(cfg)], [1.0], [x], attn, positions)
    moe = params["moe"]
    h = tfm.rms_norm(x, moe["norm"]["scale"])
    probs = jax.nn.softmax(dense(moe["router"], h).astype(jnp.float32), axis=-1)  # [b, s, E]
    top = jnp.argmax(probs, axis=-1)
    gate = jnp.take_along_axis(probs, top[..., None], axis=-1)  # top-1 gate keeps the router differentiable
    hidden = jax.nn.gelu(jnp.einsum("bsd,edm->ebsm", h, moe["fc1"].astype(dtype)), approximate=True)
    y_all = jnp.einsum("ebsm,emd->ebsd", hidden, moe["fc2"].astype(dtype))
    onehot = jax.nn.one_hot(top, cfg.forcevla_num_experts, dtype=dtype)  # [b, s, E]
    y = jnp.einsum("ebsd,bse->bsd", y_all, onehot) * gate.astype(dtype)
    x = (x + y) * mask[..., None].astype(dtype)
    return dense(params["out"], x[:, -cfg.action_horizon :])
