"""FAVLA model (and the pi0 / pi0+force / TA-VLA / ForceVLA baselines) as pure functions of a params pytree.

Public API (``cfg`` is a hashable ``ModelConfig``: jit with ``static_argnums=1``)::

    params = init_params(cfg, rng)
    loss, metrics = compute_loss(params, cfg, rng, batch, train=True)   # metrics: loss, action_loss, variance_loss
                                                                          # (+ force_loss for ta_vla)
    cache = prefill(params, cfg, obs)                  # PrefixCache; cache.variance f32[b] in [0,1] or None
    actions = denoise(params, cfg, cache, obs, noise)  # K Euler steps; reads obs.state, obs.force_latest (+history
                                                       # for ta_vla); noise [b,H,action_dim] or [b,H,flow_dim]
    actions = sample_actions(params, cfg, rng, obs, noise=None)
    noise = make_noise(cfg, rng, batch_size)           # [b, H, flow_dim], the distribution used in training
    mask = trainable_mask(params, cfg)                 # LoRA freeze mask (all True when cfg.lora is None)
    validate_obs(cfg, obs)                             # eager InputError check (NaN checks need concrete arrays)
    fast = prepare_inference_params(params, cfg)       # inference layout: LoRA merged, per-layer fused weights
    pp, dp = entry_params(fast, "prefill"), entry_params(fast, "denoise")   # each call's part, norms packed
    cache = prefill(pp, cfg, obs); actions = denoise(dp, cfg, cache, obs, noise)   # same values, fewer buffers

How the paper reads in code
---------------------------
- Slow VLM (``embed_prefix`` + ``prefill``): prefix = SigLIP tokens of every camera (masked out when the camera is
  missing) + language tokens (x sqrt(width)) + TCN tokens of the frame-rate force history (favla, favla_adapter_only,
  pi0_force) + one learnable variance query token (favla). One bidirectional block (``ar_mask`` all False). The
  prefill returns the per-layer K/V (``[depth, b, S_pre, kv_heads, head_dim]``, post-RoPE) and nu_hat.
- Fast action expert (``embed_suffix`` + ``denoise``): suffix = [TA-VLA force token] + state token + H action tokens
  (pi0: ``action_in_proj`` of x_t, sincos time embedding (min period 4e-3, max 4.0) concatenated, ->
  ``action_time_mlp_in`` -> swish -> ``action_time_mlp_out``). The state token opens a block, the action tokens open
  another (TA-VLA's token opens the state's block). Positions continue after the prefix (``cumsum(mask) - 1`` over
  the whole sequence). Every expert layer attends to [prefix cache, suffix]; with the adapter on, the action tokens
  then cross-attend to the TCN tokens of the latest sensor-rate force window (same TCN weights as the history).
- Flow matching (openpi convention, t=1 noise, t=0 data): t ~ Beta(1.5, 1) * 0.999 + 0.001, x_t = t eps + (1-t) a,
  target u = eps - a; sampling integrates dx = v dt from t=1 with dt = -1/K (K = ``num_denoise_steps``).
- State and actions are zero-padded to ``padded_action_dim`` inside the model; outputs are sliced back to
  ``action_dim``. With ``noise_on_padding=False`` (the model default) the padding channels carry no noise and are
  held at 0 during sampling, so a caller's ``[b, H, action_dim]`` noise is exactly the training distribution. With
  ``noise_on_padding=True`` (pi0's convention, which the trainer uses for pi0 weights) every padded channel carries
  noise, is integrated and enters the loss; pass ``[b, H, flow_dim]`` noise to sample as pi0 does.
- Loss = masked action MSE (``Batch.action_mask``) + variance_loss_weight * MSE(nu_hat, nu_tilde)
  (+ force_loss_weight * masked future-force MSE for TA-VLA).
- Stale prefix: at inference the k-th AE call of a visual cycle runs on the cache of the cycle's first frame with
  the state and force of frame k. A batch with ``expert_obs`` (``TrainConfig.prefix_delay``) trains exactly that
  pairing: the prefix reads ``batch.obs`` (frame t - d), the suffix ``batch.expert_obs`` (frame t). With
  ``ModelConfig.prefix_age_embedding`` the expert is also told d: a learned embedding of it (``Batch.prefix_delay``
  in training, ``denoise(prefix_age=)`` at inference) is added to the state token.

Param tree (top-level keys; ``L`` = depth)::

    vision/...                         SigLIP ViT (favla.models.vision docstring)
    vlm/embedder/input_embedding       [vocab, D0]
    vlm/layers/...                     expert 0 = Gemma VLM, stacked over L (favla.models.transformer docstring)
    vlm/final_norm/scale               [D0]
    expert/layers/..., expert/final_norm/scale       expert 1 = action expert
    action_io/{state_proj, action_in_proj, action_time_mlp_in, action_time_mlp_out, action_out_proj}/{kernel,bias}
    force_tokenizer/{input_proj, blocks/conv, blocks/norm}        (TCN; variants with force tokens)
    force_proj/{vlm, expert}/{kernel,bias}                       (d_f -> each expert's width)
    force_adapter/{query_norm, force_norm, q_einsum, kv_einsum, attn_vec_einsum}   stacked over adapted layers
    variance_head/{query [1, D0], mlp/fc1..fc3}
    ta_vla/{fc1, fc2}                  TA-VLA's force-history token MLP
    forcevla/{force_in, block, moe, out}
    prefix_age/embedding [A + 1, D1]   (ModelConfig.prefix_age_embedding = A > 0)
    LoRA factors sit next to the weights they adapt: .../q_einsum/{w, lora_a, lora_b}

openpi pi0 checkpoint -> this tree (a documented rename; the importer lives in the training workstream)
-----------------------------------------------------------------------------------------------------------
==============================================================  ==================================================
openpi key (``params/...``)                                    here
==============================================================  ==================================================
``PaliGemma/llm/embedder/input_embedding``                      ``vlm/embedder/input_embedding``
``PaliGemma/llm/layers/attn/{q,kv,attn_vec}_einsum/w``          ``vlm/layers/attn/{q,kv,attn_vec}_einsum/w``
``PaliGemma/llm/layers/attn/{q,kv,attn_vec}_einsum_1/w``        ``expert/layers/attn/{q,kv,attn_vec}_einsum/w``
``PaliGemma/llm/layers/pre_attention_norm/scale`` (``_1``)      ``vlm`` (``expert``) ``/layers/pre_attention_norm/scale``
``PaliGemma/llm/layers/pre_ffw_norm/scale`` (``_1``)            ``vlm`` (``expert``) ``/layers/pre_ffw_norm/scale``
``PaliGemma/llm/layers/mlp/{gating_einsum,linear}`` (``mlp_1``) ``vlm`` (``expert``) ``/layers/mlp/{gating_einsum,linear}/w``
``PaliGemma/llm/final_norm/scale`` (``final_norm_1``)           ``vlm`` (``expert``) ``/final_norm/scale``
``PaliGemma/img/embedding/{kernel,bias}``                       ``vision/embedding/{kernel,bias}``
``PaliGemma/img/pos_embedding``                                 ``vision/pos_embedding``
``PaliGemma/img/Transformer/encoderblock/LayerNorm_0`` (``_1``) ``vision/encoder/layers/ln_1`` (``ln_2``)
``.../encoderblock/MultiHeadDotProductAttention_0/{query,key,value,out}``  ``vision/encoder/layers/attn/{query,key,value,out}``
``.../encoderblock/MlpBlock_0/Dense_0`` (``Dense_1``)           ``vision/encoder/layers/mlp/fc1`` (``fc2``)
``PaliGemma/img/Transformer/encoder_norm``                      ``vision/encoder/encoder_norm``
``PaliGemma/img/head``                                          ``vision/head``
``state_proj``, ``action_in_proj``, ``action_time_mlp_in``,     ``action_io/<same name>``
``action_time_mlp_out``, ``action_out_proj``
==============================================================  ==================================================
Shapes agree one to one (openpi's Gemma and SigLIP params are scanned over depth like ours; SigLIP's kernel is
already HWIO). openpi's ``llm`` layers are ``[L, ...]`` under ``layers``; if a checkpoint stores them unstacked
(``layers_0``...), stack them along axis 0. pi0's ``state_proj``/``action_in_proj`` expect ``padded_action_dim=32``.
New modules (force, variance, baselines' extras, LoRA) are freshly initialised.
"""

from __future__ import annotations

import functools
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from jaxtyping import Array, Bool, Float, Int

from favla import types
from favla.models import force as force_mod
from favla.models import heads, init, lora, packing, vision
from favla.models import transformer as tfm
from favla.models.config import ModelConfig
from favla.models.impl import ImplConfig
from favla.types import Batch, InputError, Observation, PyTree


@struct.dataclass
class PrefixCache:
    """What the slow VLM hands to the fast action expert."""

    k: Float[Array, "depth b s kv h"]
    v: Float[Array, "depth b s kv h"]
    prefix_mask: Bool[Array, "b s"]
    variance: Float[Array, " b"] | None = None  # nu_hat in [0, 1]; None without a variance head
    forcevla: Float[Array, "b horizon d"] | None = None  # ForceVLA's fusion output (added before action_out_proj)


def _dt(name: str):
    return jnp.bfloat16 if name == "bfloat16" else jnp.float32


# ------------------------------------------------------------------------------------------------------------ init
def init_params(cfg: ModelConfig, rng: jax.Array) -> PyTree:
    """Fresh parameters for ``cfg`` (nested dicts of arrays in ``cfg.param_dtype``).

    Eager calls draw from NumPy seeded by the JAX key (no per-shape RNG compiles), jitted calls from jax.random; see
    ``favla.models.init``. Both are deterministic in ``rng``."""
    with init.mode_for(rng):
        return _init_params(cfg, rng)


def _init_params(cfg: ModelConfig, rng: jax.Array) -> PyTree:
    pd = _dt(cfg.param_dtype)
    ks = iter(jax.random.split(rng, 16))
    vlm_rank = cfg.lora.vlm_rank if cfg.lora else None
    exp_rank = cfg.lora.expert_rank if cfg.lora else None
    D0, D1 = cfg.vlm.width, cfg.expert.width
    emb = init.normal(next(ks), (cfg.vocab_size, D0), D0, pd)
    params: dict[str, Any] = {
        "vision": vision.init_vision(next(ks), cfg.vision, cfg.image_size, D0, pd),
        "vlm": {"embedder": {"input_embedding": emb}, **tfm.init_expert(next(ks), cfg.vlm, vlm_rank, pd)},
        "expert": tfm.init_expert(next(ks), cfg.expert, exp_rank, pd),
    }
    kio = jax.random.split(next(ks), 5)
    params["action_io"] = {
        "state_proj": vision.init_dense(kio[0], cfg.padded_action_dim, D1, pd),
        "action_in_proj": vision.init_dense(kio[1], cfg.flow_dim, D1, pd),
        "action_time_mlp_in": vision.init_dense(kio[2], 2 * D1, D1, pd),
        "action_time_mlp_out": vision.init_dense(kio[3], D1, D1, pd),
        "action_out_proj": vision.init_dense(kio[4], D1, cfg.flow_dim, pd),
    }
    if cfg.use_prefix_force or cfg.use_force_adapter:
        params["force_tokenizer"] = force_mod.init_tcn(next(ks), cfg.force, cfg.force_dim, pd)
        widths = {}
        if cfg.use_prefix_force:
            widths["vlm"] = D0
        if cfg.use_force_adapter:
            widths["expert"] = D1
        params["force_proj"] = force_mod.init_force_proj(next(ks), cfg.force.d_f, widths, pd)
    if cfg.use_force_adapter:
        params["force_adapter"] = force_mod.init_adapter(next(ks), cfg.expert, len(cfg.adapter_layer_indices), pd)
    if cfg.use_variance_head:
        params["variance_head"] = heads.init_variance_head(next(ks), cfg, pd)
    if cfg.use_ta_force_token:
        params["ta_vla"] = heads.init_ta_token(next(ks), cfg, pd)
    if cfg.use_forcevla:
        params["forcevla"] = heads.init_forcevla(next(ks), cfg, pd)
    if cfg.prefix_age_embedding:
        params["prefix_age"] = {"embedding": jnp.zeros((cfg.prefix_age_embedding + 1, D1), pd)}
    return params


FROZEN_UNDER_LORA = ("vlm", "expert")
"""Top-level groups whose pretrained weights LoRA freezes (all but their LoRA factors): both Gemma experts, as
openpi's pi0 LoRA filter does; ``vision`` joins them with ``LoRAConfig.freeze_vision``."""


def trainable_mask(params: PyTree, cfg: ModelConfig) -> PyTree:
    """Bool pytree like ``params``: with LoRA, the pretrained VLM/expert weights are frozen (False) except their LoRA
    factors, and SigLIP (``vision``) too when ``cfg.lora.freeze_vision``; everything else trains (SigLIP by default, as
    in openpi; action_io, force_*, variance_head, ta_vla, forcevla). All True without LoRA."""
    if cfg.lora is None:
        return jax.tree.map(lambda _: True, params)
    return lora.freeze_mask(params, FROZEN_UNDER_LORA + (("vision",) if cfg.lora.freeze_vision else ()))


# ------------------------------------------------------------------------------------------- inference params
_CAST_LEAVES = ("w", "kernel", "pos_embedding")  # consumed as ``leaf.astype(compute dtype)``: casting once is exact


def cast_frozen_weights(params: PyTree, cfg: ModelConfig) -> PyTree:
    """Frozen matmul weights (under LoRA: the pretrained VLM / expert ``w``, and SigLIP's ``kernel``,
    ``pos_embedding`` when ``cfg.lora.freeze_vision``) stored in the compute dtype; trainable leaves and everything else
    unchanged.

    Exact for training: every use casts these leaves to the compute dtype (``lora.einsum``, ``vision.dense``), and
    frozen leaves get no update. With bf16 compute it halves their memory and removes the per-layer f32 -> bf16
    convert that each forward, remat recompute and backward pass otherwise re-does for ~2.8B frozen parameters
    (openpi likewise keeps frozen weights in bf16). No-op without LoRA or with float32 compute.
    """
    dtype = _dt(cfg.dtype)
    if cfg.lora is None or dtype == jnp.float32:
        return params

    def cast(path, leaf, trainable):
        name = getattr(path[-1], "key", None)
        return leaf if trainable or name not in _CAST_LEAVES else leaf.astype(dtype)

    return jax.tree_util.tree_map_with_path(cast, params, trainable_mask(params, cfg))


def is_prepared(params: PyTree) -> bool:
    """True for a tree from :func:`prepare_inference_params` (per-layer lists instead of stacked layers)."""
    params = packing.unpack(params)
    return any(isinstance(params.get(k, {}).get("layers"), list) for k in ("expert", "vlm"))


# What only one of the two inference entry points reads (top-level keys, or (key, sub-key)); everything else goes
# to both. ``entry_params`` hands each jitted call only its own part.
_PREFILL_ONLY = ("vision", "vlm", "variance_head", "forcevla", ("force_proj", "vlm"))
_DENOISE_ONLY = ("expert", "expert_step", "action_io", "force_adapter", "ta_vla", "prefix_age",
                 ("force_proj", "expert"))
ENTRIES = ("prefill", "denoise")


def entry_params(params: PyTree, entry: str, *, pack: bool = True) -> PyTree:
    """The part of ``params`` that ``prefill`` or ``denoise`` reads (the same arrays, no copy), with the
    normalisation parameters packed into one buffer per dtype (``favla.models.packing``) when ``pack``.

    Both functions accept the result in place of the whole tree and compute the same values. Why: every argument
    buffer of a jitted call costs host time (~1 us each); the prepared ``favla_full`` tree has 667, of which
    ``denoise`` reads under a quarter."""
    if entry not in ENTRIES:
        raise ValueError(f"entry: expected one of {ENTRIES}, got {entry!r}")
    params = packing.unpack(params)
    drop = _DENOISE_ONLY if entry == "prefill" else _PREFILL_ONLY
    out = {k: v for k, v in params.items() if k not in drop}
    for key in drop:
        if isinstance(key, tuple) and isinstance(out.get(key[0]), dict):
            out[key[0]] = {k: v for k, v in out[key[0]].items() if k != key[1]}
    return packing.pack(out) if pack else out


def prepare_inference_params(params: PyTree, cfg: ModelConfig, *, fuse: bool = True,
                             impl: ImplConfig = ImplConfig()) -> PyTree:
    """Parameters laid out for fast ``prefill`` / ``denoise`` / ``sample_actions`` (call once after loading).

    1. LoRA merged: ``W + (alpha/r) A B`` per adapted weight (float32 sum, stored in W's dtype). The same function up
       to rounding (rel. 3e-3 on the actions in bf16, 3e-6 in float32).
    2. Matmul weights (``w``, ``kernel``, ``pos_embedding``; not the variance head, which runs in float32) stored in
       the compute dtype: every use casts them to it anyway, so this is exact, and a float32 training checkpoint
       stops streaming 4-byte weights through every Euler step.
    3. Stacked layers split into per-layer lists (SigLIP, VLM, action expert, force adapter): the layers then run as
       straight-line code without slicing each layer's weights out of the stack (on an H100 at favla_full this and
       the merge take ``denoise`` from 32.2 to 15.3 ms and ``prefill`` from 15.6 to ~12.3 ms; see
       docs/performance.md). Training keeps the stacked tree (``compute_loss`` rejects a prepared one).
    4. ``fuse`` (default): each layer's projections as contiguous ``[in, out]`` matrices with Q/K/V (and the GeGLU
       gate/up) merged into one matmul (``transformer.fuse_layer``, ``vision.fuse_layer``,
       ``force.fuse_adapter_layer``). Exact: a re-layout of the same numbers.
    5. With ``impl.expert_step = "pallas"`` (and ``fuse``), also the expert's weights stacked over depth with the
       RMSNorm gains folded in (``expert_step.stack_weights``), the persistent step kernel's operands: a second copy
       of the expert's matmul weights (0.6 GB at favla_full, bf16), since the first Euler step keeps the per-layer
       ones. Without them ``denoise`` stacks them at every call.
    """
    if is_prepared(params):
        return params
    dtype = _dt(cfg.dtype)
    out = dict(params)
    if cfg.lora is not None:
        s0, s1 = _lora_scales(cfg)
        out["vlm"] = {**params["vlm"], "layers": lora.merge(params["vlm"]["layers"], s0)}
        out["expert"] = {**params["expert"], "layers": lora.merge(params["expert"]["layers"], s1)}

    def cast(path, leaf):
        name = getattr(path[-1], "key", None)
        if name in _CAST_LEAVES and getattr(path[0], "key", None) != "variance_head":
            return leaf.astype(dtype)
        return leaf

    out = jax.tree_util.tree_map_with_path(cast, out)

    def split(tree, n, fuse_fn):
        layers = [jax.tree.map(lambda a, i=i: a[i], tree) for i in range(n)]
        return [fuse_fn(lp) for lp in layers] if fuse else layers

    out["vlm"] = {**out["vlm"], "layers": split(out["vlm"]["layers"], cfg.vlm.depth, tfm.fuse_layer)}
    out["expert"] = {**out["expert"], "layers": split(out["expert"]["layers"], cfg.expert.depth, tfm.fuse_layer)}
    enc = out["vision"]["encoder"]
    out["vision"] = {**out["vision"],
                     "encoder": {**enc, "layers": split(enc["layers"], cfg.vision.depth, vision.fuse_layer)}}
    if cfg.use_force_adapter and len(cfg.adapter_layer_indices) == cfg.expert.depth:
        out["force_adapter"] = split(out["force_adapter"], cfg.expert.depth, force_mod.fuse_adapter_layer)
    if fuse and impl.expert_step == "pallas":
        from favla.kernels import expert_step

        kern = impl.expert_step_kernel_spec
        lay = expert_step.layout(kern)
        out["expert_step"] = {lay: expert_step.stack_weights(out["expert"]["layers"], lay)}
    return out


def _lora_scales(cfg: ModelConfig) -> tuple[float, float]:
    if cfg.lora is None:
        return (1.0, 1.0)
    return (cfg.lora.vlm_alpha / cfg.lora.vlm_rank, cfg.lora.expert_alpha / cfg.lora.expert_rank)


# ------------------------------------------------------------------------------------------------------ validation
def _check(name: str, x: Any, shape: tuple, kind: str = "float", finite: bool = True) -> None:
    types._check_array(name, x, shape, kind, finite)


def validate_obs(cfg: ModelConfig, obs: Observation) -> None:
    """Eager check of every observation field (shape, dtype, finiteness) against ``cfg``; raises ``InputError``.

    The public functions call it too, but inside ``jax.jit`` the values are tracers and only shapes/dtypes can be
    checked: call this on the concrete arrays before a jitted call to also catch NaN/Inf."""
    _validate_obs(cfg, obs)


def _validate_obs(cfg: ModelConfig, obs: Observation) -> None:
    if not isinstance(obs, Observation):
        raise InputError(f"obs: expected favla.types.Observation, got {type(obs).__name__}")
    types.validate_observation(
        obs,
        camera_names=cfg.camera_names,
        image_size=(cfg.image_size, cfg.image_size),
        state_dim=cfg.state_dim,
        force_history_len=cfg.force_history_len,
        force_latest_len=cfg.force_latest_len,
        max_token_len=cfg.max_token_len,
        force_dim=cfg.force_dim,
        vocab_size=cfg.vocab_size,
    )


def _validate_fast(cfg: ModelConfig, obs: Observation, b: int) -> None:
    """The fields ``denoise`` reads (the fast inputs)."""
    _check("state", obs.state, (b, cfg.state_dim))
    _check("force_latest", obs.force_latest, (b, cfg.force_latest_len, cfg.force_dim))
    if cfg.use_ta_force_token:
        _check("force_history", obs.force_history, (b, cfg.force_history_len, cfg.force_dim))


# --------------------------------------------------------------------------------------------------------- prefix
def embed_prefix(
    params: PyTree, cfg: ModelConfig, obs: Observation, *, rng: jax.Array | None = None, train: bool = False,
    impl: ImplConfig = ImplConfig(),
) -> tuple[Float[Array, "b s d"], Bool[Array, "b s"], Bool[Array, " s"]]:
    """Prefix tokens (images, text, [force history], [variance query]), their validity mask and ar_mask."""
    dtype = _dt(cfg.dtype)
    b = obs.state.shape[0]
    cams = cfg.camera_names
    imgs = jnp.concatenate([obs.images[c] for c in cams], axis=0)  # one ViT pass over all cameras
    img_tok = vision.encode(params["vision"], cfg.vision, imgs, dtype, attention=impl.vision_attention)
    img_tok = img_tok.reshape(len(cams), b, *img_tok.shape[1:])
    tokens, masks = [], []
    for i, c in enumerate(cams):
        tokens.append(img_tok[i])
        masks.append(jnp.broadcast_to(obs.image_masks[c][:, None], img_tok.shape[1:3]))
    tokens.append(tfm.embed_tokens(params["vlm"]["embedder"], obs.tokenized_prompt, dtype))
    masks.append(obs.tokenized_prompt_mask)
    if cfg.use_prefix_force:
        z = force_mod.tcn_encode(params["force_tokenizer"], cfg.force, obs.force_history, dtype, rng=rng, train=train)
        tokens.append(vision.dense(params["force_proj"]["vlm"], z))
        masks.append(jnp.ones(z.shape[:2], bool))
    if cfg.use_variance_head:
        tokens.append(jnp.broadcast_to(params["variance_head"]["query"].astype(dtype)[None], (b, 1, cfg.vlm.width)))
        masks.append(jnp.ones((b, 1), bool))
    x = jnp.concatenate(tokens, axis=1)
    mask = jnp.concatenate(masks, axis=1)
    return x, mask, jnp.zeros((x.shape[1],), bool)


def _prefix_heads(params, cfg, obs, vlm_out, prefix_mask, readout, *, rng=None, train=False):
    variance = None
    if cfg.use_variance_head:
        variance = heads.variance_head(
            params["variance_head"], cfg, readout, params["vlm"]["final_norm"]["scale"], rng=rng, train=train
        )
    fvla = None
    if cfg.use_forcevla:
        # ForceVLA's force token is the latest frame-rate F/T reading (the slow stream's newest sample).
        fvla = heads.forcevla_fusion(params["forcevla"], cfg, vlm_out, prefix_mask, obs.force_history[:, -1])
    return variance, fvla


def _names_missing_params(fn):
    """A params tree of another model (or the other entry point's ``entry_params``) fails with a ``KeyError`` deep
    in the forward pass; say which entry is missing and what that usually means instead."""

    @functools.wraps(fn)
    def wrapped(params, cfg, *args, **kwargs):
        try:
            return fn(params, cfg, *args, **kwargs)
        except KeyError as e:
            tree = packing.unpack(params)
            have = sorted(tree) if isinstance(tree, dict) else type(tree).__name__
            raise InputError(
                f"params: no entry {e.args[0]!r} that {fn.__name__} of {cfg.name} reads (params have {have}); "
                f"params of another variant, or entry_params for the other entry point?") from e

    return wrapped


@_names_missing_params
def prefill(params: PyTree, cfg: ModelConfig, obs: Observation, *, impl: ImplConfig = ImplConfig()) -> PrefixCache:
    """Run the slow VLM over the prefix once: per-layer K/V cache, nu_hat (favla) and ForceVLA's fusion output."""
    _validate_obs(cfg, obs)
    params = packing.unpack(params)
    x, mask, ar = embed_prefix(params, cfg, obs, impl=impl)
    n = x.shape[1]
    collect = n - 1 if cfg.use_variance_head else None  # the variance token, last before any padding
    pad = impl.prefill_len(cfg) - n
    x = jnp.pad(x, ((0, 0), (0, pad), (0, 0)))
    mask, ar = jnp.pad(mask, ((0, 0), (0, pad))), jnp.pad(ar, (0, pad))
    attn = tfm.make_attn_mask(mask, ar)
    positions = jnp.cumsum(mask.astype(jnp.int32), axis=1) - 1
    (out, _), (k, v), readout = tfm.forward(
        [params["vlm"], params.get("expert")],
        [cfg.vlm, cfg.expert],
        _lora_scales(cfg),
        [x, None],
        attn,
        positions,
        collect_index=collect,
        remat=False,
        joint_attention=impl.prefix_attention,
    )
    # the heads see the prefix as training does (ForceVLA reads its last tokens)
    variance, fvla = _prefix_heads(params, cfg, obs, out[:, :n], mask[:, :n], readout)
    return PrefixCache(k=k, v=v, prefix_mask=mask, variance=variance, forcevla=fvla)


# --------------------------------------------------------------------------------------------------------- suffix
def posemb_sincos(t: Float[Array, " b"], dim: int, min_period: float, max_period: float) -> Float[Array, "b d"]:
    """pi0's sine-cosine embedding of the flow time."""
    fraction = jnp.linspace(0.0, 1.0, dim // 2)
    period = min_period * (max_period / min_period) ** fraction
    arg = jnp.einsum("i,j->ij", t.astype(jnp.float32), 1.0 / period * 2 * jnp.pi, precision=jax.lax.Precision.HIGHEST)
    return jnp.concatenate([jnp.sin(arg), jnp.cos(arg)], axis=-1)


def _pad_last(x: Array, n: int) -> Array:
    return jnp.pad(x, [(0, 0)] * (x.ndim - 1) + [(0, n - x.shape[-1])])


@struct.dataclass
class _SuffixContext:
    """The parts of the suffix that stay fixed over the K denoising steps of one call."""

    tokens: Array  # [b, n_ctx, d]: ([TA-VLA token], state token)
    ar: tuple = struct.field(pytree_node=False)
    force_tokens: Array | None  # latest-force tokens at expert width (adapter)
    adapter_pre: Any = None  # the adapter's per-layer hook inputs (``_adapter_precompute``), set by ``denoise``


def _prefix_age_embedding(params, cfg, prefix_age, b: int, dtype) -> Array:
    """``[b, d]``: the learned embedding of each sample's prefix age (None = 0), clipped to the table."""
    age = jnp.zeros((b,), jnp.int32) if prefix_age is None else jnp.asarray(prefix_age, jnp.int32).reshape(b)
    return params["prefix_age"]["embedding"][jnp.clip(age, 0, cfg.prefix_age_embedding)].astype(dtype)


def _suffix_context(params, cfg, obs, *, prefix_age=None, rng=None, train=False) -> _SuffixContext:
    dtype = _dt(cfg.dtype)
    io = params["action_io"]
    state = _pad_last(obs.state.astype(dtype), cfg.padded_action_dim)
    toks, ar = [], []
    if cfg.use_ta_force_token:
        toks.append(heads.ta_token(params["ta_vla"], obs.force_history, dtype))
        ar.append(True)
    state_tok = vision.dense(io["state_proj"], state)
    if cfg.prefix_age_embedding:
        state_tok = state_tok + _prefix_age_embedding(params, cfg, prefix_age, state.shape[0], dtype)
    toks.append(state_tok[:, None])
    ar.append(not cfg.use_ta_force_token)
    ftok = None
    if cfg.use_force_adapter:
        z = force_mod.tcn_encode(params["force_tokenizer"], cfg.force, obs.force_latest, dtype, rng=rng, train=train)
        ftok = vision.dense(params["force_proj"]["expert"], z)
    return _SuffixContext(tokens=jnp.concatenate(toks, axis=1), ar=tuple(ar), force_tokens=ftok)


def embed_suffix(
    params: PyTree, cfg: ModelConfig, ctx: _SuffixContext, x_t: Float[Array, "b h a"], t: Float[Array, " b"]
) -> tuple[Float[Array, "b s d"], Bool[Array, "b s"], Bool[Array, " s"]]:
    """Suffix tokens ([TA-VLA token], state, H action tokens with the time embedding), mask and ar_mask."""
    dtype = _dt(cfg.dtype)
    io = params["action_io"]
    b, h = x_t.shape[:2]
    a = vision.dense(io["action_in_proj"], x_t.astype(dtype))
    temb = posemb_sincos(t, cfg.expert.width, min_period=4e-3, max_period=4.0).astype(dtype)
    temb = jnp.broadcast_to(temb[:, None], (b, h, cfg.expert.width))
    at = vision.dense(io["action_time_mlp_in"], jnp.concatenate([a, temb], axis=-1))
    at = vision.dense(io["action_time_mlp_out"], jax.nn.swish(at))
    x = jnp.concatenate([ctx.tokens.astype(dtype), at], axis=1)
    return (x, *_suffix_masks(ctx, b, h))


def _suffix_masks(ctx: _SuffixContext, b: int, h: int) -> tuple[Array, Array]:
    """The suffix's input mask ``[b, s]`` (all valid) and ar_mask ``[s]``: context tokens as ``ctx.ar`` says, the H
    action tokens one block."""
    ar = jnp.array(ctx.ar + (True,) + (False,) * (h - 1))
    return jnp.ones((b, ar.shape[0]), bool), ar


def _adapter_params(params: PyTree, cfg: ModelConfig) -> tuple[Any, Array | None]:
    """The force adapter's params with one entry per expert layer, and the per-layer gate (None = all adapted)."""
    idx = cfg.adapter_layer_indices
    depth = cfg.expert.depth
    p = params["force_adapter"]
    if len(idx) == depth:
        return p, None
    # Spread the stacked adapter params over depth; layers without an adapter get gate 0.
    slot = [idx.index(i) if i in idx else 0 for i in range(depth)]
    p = jax.tree.map(lambda a: jnp.take(a, jnp.array(slot), axis=0), p)
    return p, jnp.array([1.0 if i in idx else 0.0 for i in range(depth)], jnp.float32)


def _adapter_precompute(params: PyTree, cfg: ModelConfig, force_tokens: Array) -> tuple[Any, Array | None, Any]:
    """The adapter's per-layer ``hook_xs`` for a ``denoise`` call: (params, gate, ``force.adapter_precompute``),
    the last a list or stacked over depth like the params."""
    p, gate = _adapter_params(params, cfg)
    fn = functools.partial(force_mod.adapter_precompute, cfg=cfg.expert, force_tokens=force_tokens,
                           dtype=_dt(cfg.dtype))
    return p, gate, ([fn(pl) for pl in p] if isinstance(p, list) else jax.vmap(fn)(p))


def _adapter_hook(params: PyTree, cfg: ModelConfig, force_tokens: Array | None, pre: Any = None,
                  impl: ImplConfig = ImplConfig()):
    """(hook, hook_xs) applying the force adapter to the action tokens of the configured layers; with ``pre``
    (``_adapter_precompute``, what ``denoise`` passes) the force side comes folded into the projections."""
    if not cfg.use_force_adapter:
        return None, None
    p, gate, pre_layers = pre if pre is not None else (*_adapter_params(params, cfg), None)
    h = cfg.action_horizon

    e = cfg.expert

    if impl.adapter_impl == "pallas":  # opt-in kernel (favla.kernels)
        from favla.kernels import adapter_kernel

    def hook(xs_l, x):
        p_l, g, pre_l = xs_l
        if (impl.adapter_impl == "pallas" and pre_l is not None and g is None and x.shape[1] == h
                and adapter_kernel.supported(h, e.width, e.num_heads, pre_l["qk"].shape[-1] // e.num_heads,
                                             impl.adapter_block_d)):
            # the later Euler steps (only the action tokens run): norm, both products and residual in one kernel
            return adapter_kernel.adapter_residual(x, p_l["query_norm"]["scale"], pre_l["qk"], pre_l["vo"],
                                                   num_heads=e.num_heads, block_d=impl.adapter_block_d,
                                                   num_warps=impl.adapter_warps)
        if pre_l is None:
            upd = force_mod.adapter_apply(p_l, cfg.expert, x[:, -h:], force_tokens)
        else:
            upd = force_mod.adapter_apply_precomputed(p_l, pre_l, cfg.expert, x[:, -h:])
        if g is not None:
            upd = upd * g.astype(upd.dtype)
        # A zero-padded add (exact: x + 0 == x) rather than ``x.at[:, -h:].add``: XLA fuses it into the residual's
        # consumers, where the update-slice ran as its own kernel per layer and Euler step (H100 profile, docs/performance.md).
        return x + jnp.pad(upd.astype(x.dtype), ((0, 0), (x.shape[1] - h, 0), (0, 0)))

    return hook, (p, gate, pre_layers)


def _action_out(params, cfg, expert_out, fvla) -> Array:
    out = expert_out[:, -cfg.action_horizon :]
    if fvla is not None:
        out = out + fvla.astype(out.dtype)
    return vision.dense(params["action_io"]["action_out_proj"], out).astype(jnp.float32)


def _velocity_cached(params, cfg, impl: ImplConfig, cache: PrefixCache, ctx: _SuffixContext, x_t, t, *,
                     with_kv: bool = False):
    """v(x_t, t) from the prefix cache: the suffix alone runs through the action expert. ``with_kv``: also return
    the suffix tokens' keys and values ``[depth, b, s, kv, h]`` (``denoise`` caches the context tokens' ones; off
    elsewhere, since unused stacked K/V still cost compile time before XLA drops them)."""
    x, smask, sar = embed_suffix(params, cfg, ctx, x_t, t)
    b, ts = smask.shape
    prefix_attn = jnp.broadcast_to(cache.prefix_mask[:, None, :], (b, ts, cache.prefix_mask.shape[1]))
    attn = jnp.concatenate([prefix_attn, tfm.make_attn_mask(smask, sar)], axis=-1)
    positions = jnp.sum(cache.prefix_mask, axis=-1, dtype=jnp.int32)[:, None] + jnp.cumsum(smask, axis=1) - 1
    hook, hook_xs = _adapter_hook(params, cfg, ctx.force_tokens, ctx.adapter_pre, impl)
    (_, out), kv, _ = tfm.forward(
        [params.get("vlm"), params["expert"]],
        [cfg.vlm, cfg.expert],
        _lora_scales(cfg),
        [None, x],
        attn,
        positions,
        kv_cache=(cache.k, cache.v),
        hook=hook,
        hook_xs=hook_xs,
        remat=False,
        attn_impl=impl.suffix_attention,
        attn_kernel={"num_splits": impl.suffix_attention_splits, "block_k": impl.suffix_attention_block_k,
                     "num_warps": impl.suffix_attention_warps, "heads_per_program": impl.suffix_attention_heads},
        expert_tiles=impl.expert_tiles if impl.expert_matmul == "pallas" else None,
    )
    v = _action_out(params, cfg, out, cache.forcevla)
    return (v, kv) if with_kv else v


def _with_context_cached(cache: PrefixCache, ctx: _SuffixContext, kv: tuple[Array, Array], cfg: ModelConfig,
                         impl: ImplConfig):
    """(cache, ctx) for the Euler steps after the first: the context tokens' keys/values (the first ``n_ctx`` of
    the suffix's ``kv``) appended to the prefix cache as always-visible keys, and no context tokens left to embed.
    The action tokens keep their RoPE positions (prefix length + n_ctx + j) and see the same keys in the same
    order, so the velocity is the one the full suffix gives. Masked zero keys pad the cache to
    :func:`context_keys_padded` (no output changes)."""
    n = ctx.tokens.shape[1]
    k = jnp.concatenate([cache.k, kv[0][:, :, :n].astype(cache.k.dtype)], axis=2)
    v = jnp.concatenate([cache.v, kv[1][:, :, :n].astype(cache.v.dtype)], axis=2)
    mask = jnp.concatenate([cache.prefix_mask, jnp.ones((cache.prefix_mask.shape[0], n), bool)], axis=1)
    k, v, mask = tfm.pad_cache(k, v, mask, length=context_keys_padded(cfg, k.shape[2], impl))
    ctx = ctx.replace(tokens=ctx.tokens[:, :0], ar=())
    return cache.replace(k=k, v=v, prefix_mask=mask), ctx


def full_forward(
    params: PyTree,
    cfg: ModelConfig,
    obs: Observation,
    x_t: Float[Array, "b h a"],
    t: Float[Array, " b"],
    *,
    rng: jax.Array | None = None,
    train: bool = False,
    expert_obs: Observation | None = None,
    prefix_age: Int[Array, " b"] | None = None,
    impl: ImplConfig = ImplConfig(),
) -> tuple[Float[Array, "b h a"], Float[Array, " b"] | None]:
    """One forward pass over the whole [prefix; suffix] sequence (both experts at once, as in training).

    The prefix reads ``obs``; the suffix (state token, latest-force tokens, TA-VLA's token) reads ``expert_obs``
    (default ``obs``) and, with ``cfg.prefix_age_embedding``, ``prefix_age`` (frames from ``obs`` to ``expert_obs``;
    None = 0). Returns (v over ``flow_dim`` channels, nu_hat or None).
    ``denoise(prefill(obs), expert_obs, prefix_age=)`` computes the same thing on a cache.
    """
    r_pre, r_suf, r_head = jax.random.split(rng, 3) if rng is not None else (None, None, None)
    px, pmask, par = embed_prefix(params, cfg, obs, rng=r_pre, train=train, impl=impl)
    ctx = _suffix_context(params, cfg, obs if expert_obs is None else expert_obs, prefix_age=prefix_age, rng=r_suf,
                          train=train)
    sx, smask, sar = embed_suffix(params, cfg, ctx, x_t, t)
    mask = jnp.concatenate([pmask, smask], axis=1)
    attn = tfm.make_attn_mask(mask, jnp.concatenate([par, sar]))
    positions = jnp.cumsum(mask.astype(jnp.int32), axis=1) - 1
    hook, hook_xs = _adapter_hook(params, cfg, ctx.force_tokens)
    (pout, sout), _, readout = tfm.forward(
        [params["vlm"], params["expert"]],
        [cfg.vlm, cfg.expert],
        _lora_scales(cfg),
        [px, sx],
        attn,
        positions,
        hook=hook,
        hook_xs=hook_xs,
        collect_index=px.shape[1] - 1 if cfg.use_variance_head else None,
        remat=impl.remat and train,
        joint_attention=impl.train_attention,
    )
    variance, fvla = _prefix_heads(params, cfg, obs, pout, pmask, readout, rng=r_head, train=train)
    return _action_out(params, cfg, sout, fvla), variance


# ---------------------------------------------------------------------------------------------- flow matching
def _channel_mask(cfg: ModelConfig) -> Array:
    """1 on the channels that carry noise/signal, 0 on the zero padding between action_dim and padded_action_dim."""
    m = jnp.ones((cfg.flow_dim,), jnp.float32)
    if not cfg.noise_on_padding:
        m = m.at[cfg.action_dim : cfg.padded_action_dim].set(0.0)
    return m


def make_noise(cfg: ModelConfig, rng: jax.Array, batch_size: int) -> Float[Array, "b h a"]:
    """Gaussian noise of shape ``[b, H, flow_dim]`` with the training-time channel mask applied."""
    eps = jax.random.normal(rng, (batch_size, cfg.action_horizon, cfg.flow_dim), jnp.float32)
    return eps * _channel_mask(cfg)


def _expand_noise(cfg: ModelConfig, noise: Array, b: int) -> Array:
    """Accept ``[b, H, action_dim]`` (other channels start at 0, their mean) or full ``[b, H, flow_dim]`` noise."""
    shape_ok = hasattr(noise, "shape") and noise.ndim == 3 and tuple(noise.shape[:2]) == (b, cfg.action_horizon)
    if not shape_ok or noise.shape[-1] not in (cfg.action_dim, cfg.flow_dim):
        got = tuple(noise.shape) if hasattr(noise, "shape") else type(noise).__name__
        raise InputError(
            f"noise: expected shape ({b}, {cfg.action_horizon}, {cfg.action_dim}) or "
            f"({b}, {cfg.action_horizon}, {cfg.flow_dim}), got {got}"
        )
    _check("noise", noise, (b, cfg.action_horizon, noise.shape[-1]))
    noise = noise.astype(jnp.float32)
    if noise.shape[-1] == cfg.action_dim:
        noise = _pad_last(noise, cfg.flow_dim)
    return noise * _channel_mask(cfg)


def context_keys_padded(cfg: ModelConfig, cached: int, impl: ImplConfig = ImplConfig()) -> int:
    """How many cached keys (prefix + context tokens, ``cached`` before padding) the later Euler steps read, with
    masked zero keys appended: a multiple of the Pallas attention kernel's key block where it runs (it reads the
    cache in blocks), else so many that cache + action tokens is a multiple of ``impl.suffix_key_multiple`` (XLA's
    attention GEMMs then need no padding of their own), rounded up to the step kernel's key block where
    ``impl.expert_step = "pallas"``."""
    bk = impl.suffix_attention_block_k
    if impl.suffix_attention == "pallas":
        from favla.kernels import cached_attention

        if cached_attention.supported(cfg.action_horizon, cfg.expert.head_dim, bk, bk):
            return -(-cached // bk) * bk
    m, h = impl.suffix_key_multiple, cfg.action_horizon
    n = -(-(cached + h) // m) * m - h
    if impl.expert_step == "pallas":  # the step kernel reads the keys in blocks too
        n = -(-n // impl.expert_step_kernel_spec.attn_block_k) * impl.expert_step_kernel_spec.attn_block_k
    return n


def _euler_update(cfg: ModelConfig, x: Array, v: Array) -> Array:
    """x + dt v with dt = -1/K, padding channels held at 0 unless ``cfg.noise_on_padding``."""
    return (x + (-1.0 / cfg.num_denoise_steps) * v) * _channel_mask(cfg)


def euler_integrate(velocity_fn, x1: Array, cfg: ModelConfig, unroll: bool = False, first_step: int = 0) -> Array:
    """K Euler steps from t=1 (noise) to t=0 with dt = -1/K; padding channels held at 0 unless
    ``cfg.noise_on_padding`` (see ``_channel_mask``).
    ``unroll``: the K steps as straight-line code (used with prepared inference params). ``first_step``: start at
    step i (t = 1 - i/K) from an ``x1`` that already took the steps before it."""
    k = cfg.num_denoise_steps
    b = x1.shape[0]

    def step(i, x):
        t = jnp.full((b,), 1.0, jnp.float32) + i.astype(jnp.float32) * (-1.0 / k)
        return _euler_update(cfg, x, velocity_fn(x, t))

    return jax.lax.fori_loop(first_step, k, step, x1, **({"unroll": True} if unroll else {}))


@_names_missing_params
def denoise(
    params: PyTree, cfg: ModelConfig, cache: PrefixCache, obs: Observation, noise: Float[Array, "b h a"], *,
    prefix_age: Int[Array, " b"] | None = None, impl: ImplConfig = ImplConfig(),
) -> Float[Array, "b h a"]:
    """Fast action expert: K Euler steps of flow matching on the prefix cache, conditioned on the latest state and
    force window. Reads only ``obs.state`` and ``obs.force_latest`` (and ``obs.force_history`` for ta_vla), and
    with ``cfg.prefix_age_embedding`` the frames since the cache's observation ``prefix_age`` (None = 0; ignored
    without it). Returns actions ``[b, H, action_dim]`` (still normalized)."""
    b = cache.prefix_mask.shape[0]
    _validate_fast(cfg, obs, b)
    if prefix_age is not None:
        _check("prefix_age", prefix_age, (b,), "int")
    params = packing.unpack(params)
    x1 = _expand_noise(cfg, noise, b)
    ctx = _suffix_context(params, cfg, obs, prefix_age=prefix_age)
    if cfg.use_force_adapter:  # the force tokens are fixed for the call: fold them into the adapter once
        ctx = ctx.replace(adapter_pre=_adapter_precompute(params, cfg, ctx.force_tokens))
    ops = None
    if impl.expert_step == "pallas":  # opt-in: every expert layer of an Euler step as one kernel (favla.kernels)
        from favla.kernels import step_dispatch

        ops = step_dispatch.weights(params, cfg, impl, ctx)

    def velocity(cache, ctx):  # v(x, t, with_kv=) at this cache: the step kernel where it fits, else XLA's layers
        if ops is not None and step_dispatch.fits(cfg, impl, cache, ctx):
            rc = step_dispatch.rows_context(cfg, impl, cache, ctx, _suffix_masks)
            return functools.partial(step_dispatch.velocity, embed_suffix, _action_out, params, cfg, impl, cache, ctx,
                                     ops, rc)
        return functools.partial(_velocity_cached, params, cfg, impl, cache, ctx)

    first = 0
    if impl.cache_context_tokens and cfg.num_denoise_steps > 1:
        # First Euler step (t = 1) on the whole suffix, keeping the context tokens' keys/values; the later steps run
        # the H action tokens alone against them (one token fewer per matmul at every layer and step).
        v1, kv = velocity(cache, ctx)(x1, jnp.ones((b,), jnp.float32), with_kv=True)
        x1 = _euler_update(cfg, x1, v1)
        cache, ctx = _with_context_cached(cache, ctx, kv, cfg, impl)
        first = 1
    x0 = euler_integrate(velocity(cache, ctx), x1, cfg, unroll=is_prepared(params), first_step=first)
    return x0[..., : cfg.action_dim]


def sample_actions(
    params: PyTree, cfg: ModelConfig, rng: jax.Array, obs: Observation, noise: Array | None = None, *,
    impl: ImplConfig = ImplConfig(),
) -> Float[Array, "b h a"]:
    """``prefill`` + ``denoise``; noise drawn with ``make_noise`` when not given."""
    _validate_obs(cfg, obs)
    if noise is None:
        noise = make_noise(cfg, rng, obs.state.shape[0])
    return denoise(params, cfg, prefill(params, cfg, obs, impl=impl), obs, noise, impl=impl)


# ----------------------------------------------------------------------------------------------------------- loss
def _validate_batch(cfg: ModelConfig, batch: Batch) -> None:
    if not isinstance(batch, Batch):
        raise InputError(f"batch: expected favla.types.Batch, got {type(batch).__name__}")
    _validate_obs(cfg, batch.obs)
    b = batch.obs.state.shape[0]
    if batch.expert_obs is not None:
        _validate_fast(cfg, batch.expert_obs, b)
    if batch.prefix_delay is not None:
        _check("prefix_delay", batch.prefix_delay, (b,), "int")
    h = cfg.action_horizon
    _check("actions", batch.actions, (b, h, cfg.action_dim))
    _check("action_mask", batch.action_mask, (b, h), "bool", False)
    _check("variance_target", batch.variance_target, (b,))
    if not isinstance(batch.variance_target, jax.core.Tracer):
        v = np.asarray(batch.variance_target)
        if v.size and not (v.min() >= 0.0 and v.max() <= 1.0):
            raise InputError(f"variance_target: expected values in [0, 1] (the label nu~), got min {v.min()}, "
                             f"max {v.max()}")
    _check("future_force", batch.future_force, (b, h, cfg.force_dim))


@_names_missing_params
def compute_loss(
    params: PyTree, cfg: ModelConfig, rng: jax.Array, batch: Batch, train: bool = True, *,
    impl: ImplConfig = ImplConfig(), axis_name: str | tuple[str, ...] | None = None,
) -> tuple[Float[Array, ""], dict[str, Array]]:
    """Flow-matching loss (+ lambda * variance MSE, + TA-VLA future-force loss). Dropout only when ``train``.

    ``axis_name``: inside a ``shard_map`` whose devices each hold a part of the batch (named by these mesh axes,
    the same number of samples each): the loss and metrics returned are this device's share, its samples' sums
    divided by the whole batch's counts (the valid action steps are counted over all devices, exactly, in
    integers), so the shares add up over the devices to the loss of the whole batch
    (``favla.training.reduction``, ``ordered_reduction``). None: the loss of ``batch``."""
    if is_prepared(params):
        raise InputError("params: a prepare_inference_params tree (LoRA merged, layers split) is for inference only; "
                         "train on the stacked parameter tree")
    _validate_batch(cfg, batch)
    r_noise, r_time, r_model = jax.random.split(rng, 3)
    b = batch.actions.shape[0]
    a = _pad_last(batch.actions.astype(jnp.float32), cfg.padded_action_dim)
    if cfg.predict_future_force:
        a = jnp.concatenate([a, batch.future_force.astype(jnp.float32)], axis=-1)
    eps = make_noise(cfg, r_noise, b)
    t = jax.random.beta(r_time, 1.5, 1.0, (b,)) * 0.999 + 0.001
    x_t = t[:, None, None] * eps + (1.0 - t[:, None, None]) * a
    u = eps - a
    v, variance = full_forward(params, cfg, batch.obs, x_t, t, rng=r_model, train=train, expert_obs=batch.expert_obs,
                               prefix_age=batch.prefix_delay, impl=impl)
    err = jnp.square(v - u)
    m = batch.action_mask.astype(jnp.float32)[..., None]
    if axis_name is None:
        n_valid = jnp.maximum(jnp.sum(m), 1.0)
    else:  # the whole batch's count, summed in integers: exact in any order
        n_valid = jnp.maximum(jax.lax.psum(jnp.sum(batch.action_mask.astype(jnp.int32)), axis_name), 1)
        n_valid = n_valid.astype(jnp.float32)
    act_ch = cfg.padded_action_dim if cfg.noise_on_padding else cfg.action_dim
    action_loss = jnp.sum(err[..., :act_ch] * m) / (n_valid * act_ch)
    metrics = {"action_loss": action_loss}
    loss = action_loss
    if variance is not None:
        sq = jnp.square(variance - batch.variance_target.astype(jnp.float32))
        if axis_name is None:
            variance_loss = jnp.mean(sq)
        else:  # this device's share of the mean over the whole batch
            variance_loss = jnp.sum(sq) / (sq.size * jax.lax.axis_size(axis_name))
        loss = loss + cfg.variance_loss_weight * variance_loss
    else:
        variance_loss = jnp.zeros((), jnp.float32)
    metrics["variance_loss"] = variance_loss
    if cfg.predict_future_force:
        force_loss = jnp.sum(err[..., cfg.padded_action_dim :] * m) / (n_valid * cfg.force_dim)
        loss = loss + cfg.force_loss_weight * force_loss
        metrics["force_loss"] = force_loss
    metrics["loss"] = loss
    return loss, metrics
