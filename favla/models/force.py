"""Force modules: the TCN force tokenizer and the force adapter of the action expert.

TCN tokenizer (paper, "Slow VLM Backbone"): a 1x1 temporal conv lifts each 6-D F/T sample to ``d_f``; then one
residual block per dilation (1, 2, 4, 8), each made of two causal dilated 1-D convs (kernel 3; left zero-padding of
``(k-1)*dilation`` so no output sees the future) each followed by LayerNorm, Swish and dropout 0.1, with
``x <- x + block(x)``; finally the sequence is downsampled to ``N_f = 4`` tokens by adaptive average pooling over time
(parameter-free, so the count matches the paper's 25.2M at d_f = 1024: 8 convs x (3*1024*1024 + 1024) + 1x1 conv +
norms = 25.19M). The SAME tokenizer encodes the frame-rate history (-> VLM prefix) and the sensor-rate latest window
(-> force adapter); its d_f features are mapped to each expert's width by two separate Dense layers (``force_proj``,
counted separately from the tokenizer).

Force adapter (paper Eq. 2): in every configured action-expert layer, after the self-attention residual, the noisy
action tokens cross-attend to the latest force tokens and the result is added: ``z_a <- z_a + Attn(Q_a, K_f, V_f)``.
Queries come from an RMSNorm of the action tokens, keys/values from an RMSNorm of the force tokens (no RoPE: force
tokens are a set of 4 summaries), the same GQA head layout as the expert. The output projection is zero-initialised so
a fresh adapter leaves a pi0 checkpoint's behaviour untouched.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from favla.models import init
from favla.models import transformer as tfm
from favla.models.config import ForceConfig, GemmaConfig
from favla.models.vision import _ln, dense, init_dense, layer_norm


# ------------------------------------------------------------------------------------------------------------ TCN
def init_tcn(rng: jax.Array, cfg: ForceConfig, force_dim: int, dtype) -> dict[str, Any]:
    d, k = cfg.d_f, cfg.kernel_size
    nb = len(cfg.dilations)
    ks = jax.random.split(rng, 3)

    def conv_stack(r):
        return {"kernel": init.normal(r, (nb, 2, k, d, d), k * d, dtype), "bias": init.zeros((nb, 2, d), dtype)}

    return {
        "input_proj": init_dense(ks[0], force_dim, d, dtype),  # the 1x1 temporal conv
        "blocks": {"conv": conv_stack(ks[1]), "norm": _ln((nb, 2, d), dtype)},
    }


def _causal_conv(x: Array, kernel: Array, bias: Array, dilation: int) -> Array:
    """x [b, t, c_in], kernel [k, c_in, c_out] -> [b, t, c_out]; output t sees inputs t, t-d, ..., t-(k-1)d.

    Written as one matmul over the ``k`` shifted copies of ``x`` (``[b, t, k c_in] @ [k c_in, c_out]``) rather than
    ``lax.conv_general_dilated``: on GPUs XLA lowers that conv to a cuDNN call, which runs outside the command buffer
    (CUDA graph) of the rest of ``prefill`` / ``denoise`` and splits it; a matmul stays inside. Same function as the
    conv (``tests/test_model.py::test_tcn_causal_conv_matches_lax_conv_and_is_causal``).
    """
    k, t = kernel.shape[0], x.shape[1]
    pad = (k - 1) * dilation  # left padding only: causal
    xp = jnp.pad(x, ((0, 0), (pad, 0), (0, 0)))
    taps = jnp.concatenate([xp[:, j * dilation: j * dilation + t] for j in range(k)], axis=-1)
    return taps @ kernel.reshape(-1, kernel.shape[-1]).astype(x.dtype) + bias.astype(x.dtype)


def _adaptive_avg_pool(x: Array, n: int) -> Array:
    """[b, t, c] -> [b, n, c]: token i averages steps floor(i*t/n) .. ceil((i+1)*t/n)-1 (like adaptive pooling)."""
    t = x.shape[1]
    tokens = []
    for i in range(n):
        lo, hi = (i * t) // n, -(-((i + 1) * t) // n)
        tokens.append(jnp.mean(x[:, lo:hi], axis=1))
    return jnp.stack(tokens, axis=1)


def tcn_encode(
    params: dict[str, Any],
    cfg: ForceConfig,
    force: Float[Array, "b t f"],
    dtype,
    *,
    rng: jax.Array | None = None,
    train: bool = False,
) -> Float[Array, "b n d_f"]:
    """Force sequence (oldest first) -> ``N_f`` tokens of width ``d_f``. Dropout only when ``train`` and ``rng``.

    A window that is exactly zero everywhere (a force input removed on purpose: ``TrainConfig.force_dropout``,
    ``RuntimeConfig.force_mask``) gives the same tokens but no gradient to the tokenizer. Its features are the same
    vector at every step, zero while the biases are (at initialization), and a LayerNorm of a zero-variance vector
    scales its backward by 1/sqrt(eps) = 1e3: over the eight norms the gradient reached 1e21, the global norm
    overflowed to inf and gradient clipping zeroed every update. Real readings never form such a window."""
    x = dense(params["input_proj"], force.astype(dtype))
    conv, norm = params["blocks"]["conv"], params["blocks"]["norm"]
    use_dropout = train and rng is not None and cfg.dropout > 0
    keys = jax.random.split(rng, 2 * len(cfg.dilations)) if use_dropout else None
    for bi, dil in enumerate(cfg.dilations):
        y = x
        for ci in range(2):
            y = _causal_conv(y, conv["kernel"][bi, ci], conv["bias"][bi, ci], dil)
            y = layer_norm(y, {"scale": norm["scale"][bi, ci], "bias": norm["bias"][bi, ci]})
            y = jax.nn.swish(y)
            if use_dropout:
                keep = jax.random.bernoulli(keys[2 * bi + ci], 1.0 - cfg.dropout, y.shape)
                y = jnp.where(keep, y / (1.0 - cfg.dropout), 0.0).astype(y.dtype)
        x = x + y
    z = _adaptive_avg_pool(x, cfg.num_tokens)
    silent = jnp.all(force == 0, axis=(1, 2))[:, None, None]
    return jnp.where(silent, jax.lax.stop_gradient(z), z)


# -------------------------------------------------------------------------------------------------------- adapter
def init_adapter(rng: jax.Array, cfg: GemmaConfig, num_layers: int, dtype) -> dict[str, Any]:
    """Stacked (over the adapted layers) cross-attention params; output projection zero-initialised."""
    L, D, N, K, H = num_layers, cfg.width, cfg.num_heads, cfg.num_kv_heads, cfg.head_dim
    kq, kkv = jax.random.split(rng)
    return {
        "query_norm": {"scale": init.zeros((L, D), dtype)},
        "force_norm": {"scale": init.zeros((L, D), dtype)},
        "q_einsum": {"w": init.normal(kq, (L, N, D, H), D, dtype)},
        "kv_einsum": {"w": init.normal(kkv, (L, 2, K, D, H), D, dtype)},
        "attn_vec_einsum": {"w": init.zeros((L, N, H, D), dtype)},
    }


def adapter_apply(
    p: dict[str, Any], cfg: GemmaConfig, x: Float[Array, "b t d"], force_tokens: Float[Array, "b n d"]
) -> Float[Array, "b t d"]:
    """One layer's cross-attention update ``Attn(Q_a, K_f, V_f)`` (without the residual add)."""
    dtype = x.dtype
    xq = tfm.rms_norm(x, p["query_norm"]["scale"])
    k, v = _adapter_kv(p, cfg, force_tokens, dtype)
    if "q" in p:  # fused inference layout (``fuse_adapter_layer``)
        b, t, _ = x.shape
        q = (xq @ p["q"]["w"].astype(dtype)).reshape(b, t, cfg.num_heads, cfg.head_dim)
    else:
        q = jnp.einsum("btd,ndh->btnh", xq, p["q_einsum"]["w"].astype(dtype))
    q = q * jnp.asarray(cfg.head_dim**-0.5, dtype)
    o = tfm.attention(q, k, v, None)
    if "out" in p:
        return o.reshape(*o.shape[:2], -1) @ p["out"]["w"].astype(dtype)
    return jnp.einsum("btnh,nhd->btd", o, p["attn_vec_einsum"]["w"].astype(dtype))


def _adapter_kv(p: dict[str, Any], cfg: GemmaConfig, force_tokens: Array, dtype) -> tuple[Array, Array]:
    """K, V ``[b, n, kv, h]`` of one adapter layer from the force tokens."""
    f = tfm.rms_norm(force_tokens.astype(dtype), p["force_norm"]["scale"])
    if "kv" in p:
        kv = (f @ p["kv"]["w"].astype(dtype)).reshape(*f.shape[:2], 2 * cfg.num_kv_heads, cfg.head_dim)
        return tuple(jnp.split(kv, 2, axis=2))
    return tuple(jnp.einsum("bsd,ckdh->cbskh", f, p["kv_einsum"]["w"].astype(dtype)))


def _adapter_qo(p: dict[str, Any], cfg: GemmaConfig) -> tuple[Array, Array]:
    """W_q as ``[D, N, H]`` and W_o as ``[N, H, D]`` in either layout."""
    n, h = cfg.num_heads, cfg.head_dim
    if "q" in p:
        d = p["q"]["w"].shape[0]
        return p["q"]["w"].reshape(d, n, h), p["out"]["w"].reshape(n, h, d)
    return jnp.transpose(p["q_einsum"]["w"], (1, 0, 2)), p["attn_vec_einsum"]["w"]


def adapter_precompute(
    p: dict[str, Any], cfg: GemmaConfig, force_tokens: Float[Array, "b n d"], dtype
) -> dict[str, Array]:
    """The force side of one adapter layer folded into its projections, once per ``denoise`` call.

    ``Attn(Q_a, K_f, V_f) W_o`` with ``Q_a = x W_q``: per query head j (kv head k(j)), the logits are
    ``x (W_q,j K_k^T) / sqrt(h)`` and the output ``sum_j P_j (V_k W_o,j)``. The force tokens do not change over the
    Euler steps, so ``qk = W_q K^T / sqrt(h)`` ``[b, D, N n]`` and ``vo = V W_o`` ``[b, N n, D]`` are formed once and
    each step runs two thin matmuls instead of reading W_q and W_o (8 MB per layer at full size) again. The same
    function up to rounding (products summed in float32)."""
    k, v = _adapter_kv(p, cfg, force_tokens, dtype)
    wq, wo = _adapter_qo(p, cfg)
    kvh, g = cfg.num_kv_heads, cfg.num_heads // cfg.num_kv_heads
    d = wq.shape[0]
    b, nf = k.shape[:2]
    f32 = jnp.float32
    qk = jnp.einsum("dkgh,bskh->bdkgs", wq.reshape(d, kvh, g, -1).astype(dtype), k, preferred_element_type=f32)
    vo = jnp.einsum("bskh,kghd->bkgsd", v, wo.reshape(kvh, g, -1, d).astype(dtype), preferred_element_type=f32)
    qk = (qk * cfg.head_dim**-0.5).reshape(b, d, cfg.num_heads * nf)
    return {"qk": qk.astype(dtype), "vo": vo.reshape(b, cfg.num_heads * nf, d).astype(dtype)}


def adapter_apply_precomputed(
    p: dict[str, Any], pre: dict[str, Array], cfg: GemmaConfig, x: Float[Array, "b t d"]
) -> Float[Array, "b t d"]:
    """``adapter_apply`` from ``adapter_precompute``'s tensors (the query norm still runs on ``x``)."""
    b, t, _ = x.shape
    xq = tfm.rms_norm(x, p["query_norm"]["scale"])
    logits = jnp.einsum("btd,bdm->btm", xq, pre["qk"], preferred_element_type=jnp.float32)
    probs = jax.nn.softmax(logits.reshape(b, t, cfg.num_heads, -1), axis=-1).astype(x.dtype)
    return jnp.einsum("btm,bmd->btd", probs.reshape(b, t, -1), pre["vo"])


def fuse_adapter_layer(p: dict[str, Any]) -> dict[str, Any]:
    """One adapter layer's projections as 2-D ``[in, out]`` matrices (inference layout; see
    ``transformer.fuse_layer``): ``q`` ``[D, N H]``, ``kv`` ``[D, 2 K H]``, ``out`` ``[N H, D]``."""
    q, kv, o = p["q_einsum"]["w"], p["kv_einsum"]["w"], p["attn_vec_einsum"]["w"]
    d = q.shape[1]
    return {
        "query_norm": p["query_norm"],
        "force_norm": p["force_norm"],
        "q": {"w": jnp.transpose(q, (1, 0, 2)).reshape(d, -1)},
        "kv": {"w": jnp.transpose(kv, (2, 0, 1, 3)).reshape(d, -1)},
        "out": {"w": o.reshape(-1, d)},
    }


def init_force_proj(rng: jax.Array, d_f: int, widths: dict[str, int], dtype) -> dict[str, Any]:
    ks = jax.random.split(rng, len(widths))
    return {name: init_dense(k, d_f, w, dtype) for k, (name, w) in zip(ks, widths.items())}
