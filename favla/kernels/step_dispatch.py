"""How ``model.denoise`` runs every action-expert layer of an Euler step as one persistent kernel
(``ImplConfig.expert_step = "pallas"``, :mod:`favla.kernels.expert_step`): the operands it reads, whether the shapes
fit, and the velocity it computes in place of ``model._velocity_cached``. ``denoise`` imports this module only when
that option is on, and hands it the suffix's embedding, masks and output projection (``embed_suffix``,
``_suffix_masks``, ``_action_out``), so this module does not import it back."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, Callable

import jax
import jax.numpy as jnp

from favla.kernels import expert_step
from favla.models import transformer as tfm

if TYPE_CHECKING:  # annotations only: favla.models.model imports this module when the step kernel is on
    from favla.models.config import ModelConfig
    from favla.models.impl import ImplConfig


def weights(params, cfg: ModelConfig, impl: ImplConfig, ctx: Any) -> dict | None:
    """What the persistent step kernel (``impl.expert_step = "pallas"``) reads at every Euler step of one
    ``denoise`` call: the stacked weights (``model.prepare_inference_params``'s, else stacked here) and the force
    adapter's operands; None where the kernel is off or the params are not prepared (XLA's layers run)."""
    layers = params["expert"]["layers"]
    if impl.expert_step != "pallas" or not isinstance(layers, list) or "qkv" not in layers[0]["attn"]:
        return None
    lay = expert_step.layout(impl.expert_step_kernel_spec)
    stacked = params.get("expert_step", {}).get(lay)
    if stacked is None:  # params prepared for another config: stacked at every call (a copy of the weights)
        stacked = expert_step.stack_weights(layers, lay)
    ops = {"weights": stacked, "qk": None, "vo": None}
    if cfg.use_force_adapter:
        p, gate, pre = ctx.adapter_pre
        per_layer = (lambda tree: tree) if isinstance(p, list) else (
            lambda tree: [jax.tree.map(lambda a, l=l: a[l], tree) for l in range(cfg.expert.depth)])
        scales = [lp["query_norm"]["scale"] for lp in per_layer(p)]
        ops["qk"], ops["vo"] = expert_step.adapter_operands(scales, per_layer(pre), gate)
    return ops


def padded_rows(cfg: ModelConfig, ctx: Any) -> int:
    """The suffix's tokens (context tokens, if not cached yet, and the H action tokens) padded to a power of two:
    the kernel's row blocks (33 -> 64 at the first Euler step; the weights stream the same for either)."""
    n = ctx.tokens.shape[1] + cfg.action_horizon
    return 1 << (n - 1).bit_length()


def fits(cfg: ModelConfig, impl: ImplConfig, cache: Any, ctx: Any) -> bool:
    e, kern = cfg.expert, impl.expert_step_kernel_spec
    keys = -(-cache.k.shape[2] // kern.attn_block_k) * kern.attn_block_k  # velocity pads to this
    return expert_step.supported(cache.prefix_mask.shape[0], padded_rows(cfg, ctx), e.width, e.mlp_dim,
                                 e.num_heads, e.num_kv_heads, e.head_dim, keys,
                                 cfg.force.num_tokens if cfg.use_force_adapter else 0, kern)


def rows_context(cfg: ModelConfig, impl: ImplConfig, cache: Any, ctx: Any,
                 suffix_masks: Callable[[Any, int, int], tuple[Any, Any]]) -> dict:
    """What the kernel reads besides the weights at one cache (the first Euler step's, or the later steps'), made
    once per call: the cached keys padded to the kernel's key block (a no-op for the later steps, whose cache
    ``context_keys_padded`` aligns), their mask bias, the suffix's RoPE tables and own-key bias (as
    ``model._velocity_cached`` builds the mask and positions), its rows padded to :func:`padded_rows` (masked tokens
    that nothing sees), and the adapter's rows (the action tokens)."""
    e, h = cfg.expert, cfg.action_horizon
    b = cache.prefix_mask.shape[0]
    smask, sar = suffix_masks(ctx, b, h)
    ts = smask.shape[1]
    pad = padded_rows(cfg, ctx) - ts
    k, v, prefix_mask = tfm.pad_cache(cache.k, cache.v, cache.prefix_mask,
                                                   block_k=impl.expert_step_kernel_spec.attn_block_k)
    positions = jnp.sum(cache.prefix_mask, axis=-1, dtype=jnp.int32)[:, None] + jnp.cumsum(smask, axis=1) - 1
    rad = tfm.rope_radians(jnp.pad(positions, ((0, 0), (0, pad))), e.head_dim).reshape(-1, e.head_dim // 2)
    own = tfm.make_attn_mask(jnp.pad(smask, ((0, 0), (0, pad))), jnp.pad(sar, (0, pad)))
    rows = jnp.arange(ts + pad)
    return {"k": k, "v": v, "key_bias": tfm.mask_to_bias(prefix_mask[:, None])[:, 0],
            "new_bias": tfm.mask_to_bias(own), "cos": jnp.cos(rad), "sin": jnp.sin(rad), "pad": pad,
            "adapter_rows": jnp.broadcast_to((rows >= ts - h) & (rows < ts), (b, ts + pad)).astype(jnp.float32)}


def velocity(embed_suffix: Callable, action_out: Callable, params, cfg: ModelConfig, impl: ImplConfig, cache: Any,
             ctx: Any, ops: dict, rc: dict, x_t, t, *, with_kv: bool = False):
    """``model._velocity_cached`` with every expert layer in the persistent kernel (``rc``:
    :func:`rows_context`)."""
    x, _, _ = embed_suffix(params, cfg, ctx, x_t, t)
    ts = x.shape[1]
    out = expert_step.expert_step(
        jnp.pad(x, ((0, 0), (0, rc["pad"]), (0, 0))), ops["weights"], rc["k"], rc["v"], rc["key_bias"], rc["cos"],
        rc["sin"], ops["qk"], ops["vo"], num_heads=cfg.expert.num_heads, new_bias=rc["new_bias"],
        adapter_rows=rc["adapter_rows"], kernel=impl.expert_step_kernel_spec, with_kv=with_kv)
    y = tfm.rms_norm(out[0][:, :ts], params["expert"]["final_norm"]["scale"])
    v = action_out(params, cfg, y, cache.forcevla)
    return (v, (out[2][:, :, :ts], out[3][:, :, :ts])) if with_kv else v
