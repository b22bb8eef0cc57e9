"""Gemma-style decoder with several "experts" that share every attention layer (pi0's scheme).

Each expert has its own RMSNorms, Q/K/V/output projections and GeGLU MLP; at every layer the Q/K/V of all experts'
tokens are concatenated along the sequence and ONE attention runs over the whole sequence, so prefix tokens (expert 0,
the VLM) and suffix tokens (expert 1, the action expert) see each other exactly as the attention mask allows.

Conventions follow openpi / big_vision:

- RMSNorm: ``x * rsqrt(mean(x^2) + 1e-6) * (1 + scale)``, computed in float32, scale zero-initialised.
- RoPE on Q and K (max wavelength 10_000, first half / second half rotation), then ``q *= head_dim**-0.5``.
- Grouped-query attention; logits and softmax in float32; masked logits set to a large negative number.
- GeGLU MLP: ``gelu_tanh(x W_gate[0]) * (x W_gate[1]) W_linear``.
- Attention mask from (input_mask, ar_mask) with :func:`make_attn_mask`: ``ar_mask=True`` opens a new block; a token
  sees every earlier block and its own block, and only valid tokens.
- Layer parameters are stacked over depth (leading axis) and run with ``lax.scan``; per-layer K/V come out stacked,
  ``[depth, b, s, kv_heads, head_dim]``, which is the prefix KV cache.

Param layout of one expert (shapes as openpi's, leading ``depth`` axis on everything under ``layers``)::

    layers/pre_attention_norm/scale   [L, D]
    layers/attn/q_einsum/w            [L, N, D, H]
    layers/attn/kv_einsum/w           [L, 2, K, D, H]
    layers/attn/attn_vec_einsum/w     [L, N, H, D]
    layers/pre_ffw_norm/scale         [L, D]
    layers/mlp/gating_einsum/w        [L, 2, D, F]
    layers/mlp/linear/w               [L, F, D]
    final_norm/scale                  [D]
"""

from __future__ import annotations

from typing import Any, Callable, Mapping, Sequence

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from favla.models import init, lora
from favla.models.masks import BIG_NEG, mask_to_bias, pad_cache  # noqa: F401 -- part of this module's API
from favla.models.config import GemmaConfig
from favla.models.impl import KERNEL_IMPLS

# ----------------------------------------------------------------------------------------------------------- pieces
def rms_norm(x: Float[Array, "... d"], scale: Float[Array, " d"]) -> Float[Array, "... d"]:
    """Gemma RMSNorm with a (1 + scale) gain; statistics in float32, result in x's dtype."""
    xf = x.astype(jnp.float32)
    var = jnp.mean(jnp.square(xf), axis=-1, keepdims=True)
    y = xf * jax.lax.rsqrt(var + 1e-6) * (1.0 + scale.astype(jnp.float32))
    return y.astype(x.dtype)


def rope_radians(positions: Int[Array, "b t"], head_dim: int, max_wavelength: float = 10_000.0
                 ) -> Float[Array, "b t half"]:
    """RoPE's angles: position over ``max_wavelength ** (2 i / head_dim)`` for each of the ``head_dim / 2`` pairs."""
    freq_exponents = 2.0 * jnp.arange(head_dim // 2, dtype=jnp.float32) / head_dim
    timescale = max_wavelength**freq_exponents
    return positions[..., None].astype(jnp.float32) / timescale


def apply_rope(x: Float[Array, "b t n h"], positions: Int[Array, "b t"], max_wavelength: float = 10_000.0):
    """Rotary position embedding over the head dimension (halves rotated against each other)."""
    radians = rope_radians(positions, x.shape[-1], max_wavelength)[..., None, :]  # broadcast over heads
    sin, cos = jnp.sin(radians), jnp.cos(radians)
    x1, x2 = jnp.split(x.astype(jnp.float32), 2, axis=-1)
    out = jnp.concatenate([x1 * cos - x2 * sin, x2 * cos + x1 * sin], axis=-1)
    return out.astype(x.dtype)


def make_attn_mask(input_mask: Bool[Array, "b s"], ar_mask: Bool[Array, "b s"] | Bool[Array, " s"]) -> Bool[Array, "b s s"]:
    """Prefix-LM / block-causal mask (big_vision): token i may attend to token j iff j's block <= i's block and both
    tokens are valid. ``ar_mask[j] = True`` starts a new block at j (False continues the previous block)."""
    ar_mask = jnp.broadcast_to(ar_mask, input_mask.shape)
    cumsum = jnp.cumsum(ar_mask.astype(jnp.int32), axis=1)
    attn = cumsum[:, None, :] <= cumsum[:, :, None]
    valid = input_mask[:, None, :] & input_mask[:, :, None]
    return attn & valid


def attention(
    q: Float[Array, "b t n h"],
    k: Float[Array, "b s kv h"],
    v: Float[Array, "b s kv h"],
    mask: Bool[Array, "b t s"] | None,
    impl: str = "xla",
) -> Float[Array, "b t n h"]:
    """Grouped-query dot-product attention (q already scaled); float32 logits/softmax.

    ``impl`` (``impl.ATTENTION_IMPLS``): ``"cudnn"`` runs the same attention as one cuDNN kernel
    (:func:`cudnn_attention`), ``"auto"`` does so where cuDNN can."""
    out = cudnn_attention(q, k, v, mask, scale=1.0, impl=impl)
    if out is not None:
        return out
    b, t, n, h = q.shape
    kvh = k.shape[2]
    qg = q.reshape(b, t, kvh, n // kvh, h)
    # Logits keep q's (t, g) order: with one kv head (Gemma 2B / 300M) both products then read and write their
    # operands as laid out, where a (g, t) order makes XLA transpose q or the output at every layer.
    logits = jnp.einsum("btkgh,bskh->bktgs", qg, k, preferred_element_type=jnp.float32)
    if mask is not None:
        logits = jnp.where(mask[:, None, :, None, :], logits, BIG_NEG)
    probs = jax.nn.softmax(logits, axis=-1).astype(v.dtype)
    out = jnp.einsum("bktgs,bskh->btkgh", probs, v)
    return out.reshape(b, t, n, h)


def fused_attention(
    q: Float[Array, "b t n h"],
    k: Float[Array, "b s kv h"],
    v: Float[Array, "b s kv h"],
    mask: Bool[Array, "b #n t s"] | None,
    *,
    scale: float,
    implementation: str | None,
) -> Float[Array, "b t n h"]:
    """``jax.nn.dot_product_attention`` on the ``[b, t, heads, head_dim]`` layout the projections produce (no
    head-major transposes); ``implementation="cudnn"`` is one flash-attention kernel, ``"xla"`` JAX's reference
    lowering of the same call (what the CPU tests compare with :func:`attention`)."""
    if q.shape[-1] != k.shape[-1] or k.shape != v.shape or q.shape[2] % k.shape[2]:
        raise ValueError(f"fused_attention: q {q.shape}, k {k.shape}, v {v.shape}; expected [b, t, n, h] and "
                         "[b, s, kv, h] with kv dividing n")
    return jax.nn.dot_product_attention(q, k.astype(q.dtype), v.astype(q.dtype), mask=mask, scale=scale,
                                        implementation=implementation)


def cudnn_attention(
    q: Float[Array, "b t n h"],
    k: Float[Array, "b s kv h"],
    v: Float[Array, "b s kv h"],
    mask: Bool[Array, "b t s"] | None,
    *,
    scale: float,
    impl: str,
) -> Float[Array, "b t n h"] | None:
    """:func:`fused_attention` as cuDNN flash attention for ``impl="cudnn"``; for ``impl="auto"`` the same where
    cuDNN can run it, else None (the caller's XLA einsums): off CUDA, in float32 (cuDNN's kernels take bf16/fp16),
    or where ``jax.nn.dot_product_attention`` rejects the shapes (a head size above what the GPU's cuDNN supports,
    e.g. 256 before Hopper); always None for ``impl="xla"``. Decided while tracing, so a jitted function holds one
    or the other."""
    if impl == "xla":
        return None
    if impl == "auto" and (jax.default_backend() != "gpu" or q.dtype not in (jnp.bfloat16, jnp.float16)):
        return None
    m = None if mask is None else mask[:, None]
    run = lambda q, k, v: fused_attention(q, k, v, m, scale=scale, implementation="cudnn")
    try:
        if impl == "auto":
            # cuDNN's shape checks also run in the backward's forward rule, which a gradient traces later than
            # this call (outside this try): probe the VJP abstractly so that "auto" falls back here, not there.
            # The probe applies the training checks to every call, so a shape cuDNN runs only forward (odd
            # lengths with a mask) takes the einsums under "auto" in prefill too; "cudnn" skips the probe.
            jax.eval_shape(lambda q, k, v: jax.vjp(run, q, k, v)[0], q, k, v)
        return run(q, k, v)
    except (NotImplementedError, RuntimeError):
        if impl == "cudnn":
            raise
        return None


# ------------------------------------------------------------------------------------------------------------ init
def _normal(rng, shape, fan_in, dtype):
    return init.normal(rng, shape, fan_in, dtype)


def init_expert(rng: jax.Array, cfg: GemmaConfig, lora_rank: int | None, dtype) -> dict[str, Any]:
    """Stacked-over-depth parameters of one expert (+ LoRA factors when ``lora_rank``)."""
    L, D, N, K, H, F = cfg.depth, cfg.width, cfg.num_heads, cfg.num_kv_heads, cfg.head_dim, cfg.mlp_dim
    ks = jax.random.split(rng, 10)
    shapes = {
        "q_einsum": ((N, D, H), D),
        "kv_einsum": ((2, K, D, H), D),
        "attn_vec_einsum": ((N, H, D), N * H),
        "gating_einsum": ((2, D, F), D),
        "linear": ((F, D), F),
    }
    einsums = {}
    for i, (site, (shape, fan_in)) in enumerate(shapes.items()):
        p = {"w": _normal(ks[i], (L, *shape), fan_in, dtype)}
        if lora_rank:
            p.update(lora.init_lora(ks[5 + i], site, shape, lora_rank, dtype, depth=L))
        einsums[site] = p
    layers = {
        "pre_attention_norm": {"scale": init.zeros((L, D), dtype)},
        "attn": {k: einsums[k] for k in ("q_einsum", "kv_einsum", "attn_vec_einsum")},
        "pre_ffw_norm": {"scale": init.zeros((L, D), dtype)},
        "mlp": {k: einsums[k] for k in ("gating_einsum", "linear")},
    }
    return {"layers": layers, "final_norm": {"scale": init.zeros((D,), dtype)}}


def embed_tokens(embedder: dict[str, Array], tokens: Int[Array, "b l"], dtype) -> Float[Array, "b l d"]:
    """Gemma token embedding, scaled by sqrt(width) like openpi's ``embed``."""
    table = embedder["input_embedding"]
    x = jnp.take(table, tokens, axis=0).astype(jnp.float32)
    return (x * jnp.sqrt(float(table.shape[-1]))).astype(dtype)


def mlp(p: dict[str, Any], x: Array, scale: float) -> Array:
    if "gate_up" in p:  # fused inference layout (``fuse_layer``)
        return _geglu(p, x) @ p["linear"]["w"].astype(x.dtype)
    gate_up = lora.einsum("gating_einsum", x, p["gating_einsum"], scale)
    hidden = jax.nn.gelu(gate_up[0], approximate=True) * gate_up[1]
    return lora.einsum("linear", hidden, p["linear"], scale)


def _geglu(p: dict[str, Any], x: Array) -> Array:
    """The GeGLU hidden ``gelu_tanh(x W_gate) * (x W_up)`` of the fused layout's ``gate_up`` ``[D, 2F]``."""
    gate, up = jnp.split(x @ p["gate_up"]["w"].astype(x.dtype), 2, axis=-1)
    return jax.nn.gelu(gate, approximate=True) * up


def _qkv(p: dict[str, Any], h: Array, cfg: GemmaConfig, scale: float) -> tuple[Array, Array, Array]:
    """Q ``[b, t, N, H]``, K and V ``[b, t, K, H]`` of one expert's tokens."""
    if "qkv" in p:
        b, t, _ = h.shape
        n, k, hd = cfg.num_heads, cfg.num_kv_heads, cfg.head_dim
        y = h @ p["qkv"]["w"].astype(h.dtype)
        q, kk, v = jnp.split(y, [n * hd, (n + k) * hd], axis=-1)
        return q.reshape(b, t, n, hd), kk.reshape(b, t, k, hd), v.reshape(b, t, k, hd)
    kv = lora.einsum("kv_einsum", h, p["kv_einsum"], scale)
    return lora.einsum("q_einsum", h, p["q_einsum"], scale), kv[0], kv[1]


def _attn_out(p: dict[str, Any], o: Array, scale: float) -> Array:
    if "out" in p:
        return o.reshape(*o.shape[:2], -1) @ p["out"]["w"].astype(o.dtype)
    return lora.einsum("attn_vec_einsum", o, p["attn_vec_einsum"], scale)


def fuse_layer(lp: dict[str, Any]) -> dict[str, Any]:
    """One layer's weights (LoRA already merged) as plain 2-D matmul operands for inference.

    ``q_einsum`` ``[N, D, H]`` + ``kv_einsum`` ``[2, K, D, H]`` -> ``qkv`` ``[D, (N + 2K) H]``; ``attn_vec_einsum``
    ``[N, H, D]`` -> ``out`` ``[N H, D]``; ``gating_einsum`` ``[2, D, F]`` -> ``gate_up`` ``[D, 2F]``. In openpi's
    layouts the contracted axis D sits between output axes, so every matmul at batch 1 had to read its weight
    through a transpose; contiguous ``[in, out]`` matrices also merge the Q/K/V (and gate/up) products into one
    each: fewer, larger kernels for the bandwidth-bound action expert."""
    a, m = lp["attn"], lp["mlp"]
    if any("lora_a" in s for s in (*a.values(), *m.values())):
        raise ValueError("fuse_layer: merge LoRA first (lora.merge)")
    q, kv = a["q_einsum"]["w"], a["kv_einsum"]["w"]
    d = q.shape[1]
    qkv = jnp.concatenate([
        jnp.transpose(q, (1, 0, 2)).reshape(d, -1),
        jnp.transpose(kv[0], (1, 0, 2)).reshape(d, -1),
        jnp.transpose(kv[1], (1, 0, 2)).reshape(d, -1),
    ], axis=1)
    g = m["gating_einsum"]["w"]
    return {
        "pre_attention_norm": lp["pre_attention_norm"],
        "attn": {"qkv": {"w": qkv}, "out": {"w": a["attn_vec_einsum"]["w"].reshape(-1, d)}},
        "pre_ffw_norm": lp["pre_ffw_norm"],
        "mlp": {"gate_up": {"w": jnp.concatenate([g[0], g[1]], axis=1)}, "linear": m["linear"]},
    }


# --------------------------------------------------------------------------------------------------------- forward
def _layer_slice(tree: Any, l: int) -> Any:
    """Layer ``l`` of a per-layer list or of a pytree stacked over depth."""
    if isinstance(tree, list):
        return tree[l]
    return jax.tree.map(lambda a: a[l], tree)


LayerHook = Callable[[Any, Array], Array]


def forward(
    experts: Sequence[dict[str, Any] | None],
    cfgs: Sequence[GemmaConfig],
    lora_scales: Sequence[float],
    embeds: Sequence[Array | None],
    mask: Bool[Array, "b t s"],
    positions: Int[Array, "b t"],
    *,
    kv_cache: tuple[Array, Array] | None = None,
    hook: LayerHook | None = None,
    hook_xs: Any = None,
    collect_index: int | None = None,
    remat: bool = False,
    attn_impl: str = "xla",
    attn_kernel: Mapping[str, int] | None = None,
    joint_attention: str = "xla",
    expert_tiles: Mapping[str, Any] | None = None,
) -> tuple[list[Array | None], tuple[Array, Array], Array | None]:
    """Run the shared-attention decoder over the tokens of the experts that are present.

    Args:
      experts: per-expert params (``init_expert``); entries whose ``embeds`` is None may be None.
      embeds: per-expert token embeddings ``[b, t_i, d_i]`` (None = expert has no tokens in this call); the sequence is
        their concatenation in expert order.
      mask: ``[b, t, s]`` with ``t = sum t_i`` queries and ``s = cache_len + t`` keys (cache keys first).
      positions: ``[b, t]`` RoPE positions of the new tokens.
      kv_cache: stacked ``(k, v)`` of shape ``[depth, b, cache_len, kv_heads, head_dim]`` to prepend at every layer.
      hook: ``hook(hook_xs_layer, x_last_expert) -> x_last_expert`` applied after the attention residual of the last
        present expert at every layer (the force adapter); ``hook_xs`` is scanned over depth with the layers.
      experts[i]["layers"] may also be a python list of per-layer dicts (``model.prepare_inference_params``); the
        layers then run as straight-line code.
      collect_index: if set, also return expert 0's hidden state at that sequence index after every layer,
        ``[depth, b, d_0]`` (the variance token's read-out).
      attn_impl: ``"pallas"`` runs the attention over ``kv_cache`` as one :mod:`cached_attention` kernel (cache read
        in place, no concatenation) when the layers are per-layer lists and the shapes suit the kernel
        (:func:`cached_attention.supported`); otherwise, and with ``"xla"``, XLA's ops. Same math either way.
      attn_kernel: the kernel's options (``cached_attention.cached_attention``'s ``num_splits``, ``block_k``,
        ``num_warps``, ``num_stages``; its defaults where absent).
      joint_attention: :func:`attention`'s ``impl`` for the calls without ``kv_cache`` (prefill, training):
        ``"xla"``, ``"cudnn"`` or ``"auto"``.
      expert_tiles: each product's :class:`favla.kernels.expert_kernels.Tile` (``expert_kernels.KINDS``) to run a layer's four
        weight products as :mod:`expert_kernels` kernels: taken where one expert runs against ``kv_cache`` with the
        fused per-layer layout (``fuse_layer``) and every product divides into its tile, else XLA's ops. Same math.

    Returns:
      (final-normed outputs per expert (None where absent), (k, v) of the new tokens stacked over depth, collected).
    """
    if attn_impl not in KERNEL_IMPLS:
        raise ValueError(f"forward: attn_impl={attn_impl!r}; expected one of {KERNEL_IMPLS}")
    present = [i for i, e in enumerate(embeds) if e is not None]
    lens = [embeds[i].shape[1] for i in present]
    last = present[-1]
    depth = cfgs[present[0]].depth
    head_dim = cfgs[present[0]].head_dim
    layer_params = tuple(experts[i]["layers"] for i in present)
    unrolled = isinstance(layer_params[0], list)
    attn_kernel = dict(attn_kernel or {})
    if attn_impl == "pallas" or expert_tiles is not None:  # opt-in kernels (favla.kernels), imported on use
        from favla.kernels import cached_attention, expert_kernels
    kernel = (attn_impl == "pallas" and unrolled and kv_cache is not None
              and cached_attention.supported(sum(lens), head_dim, kv_cache[0].shape[2],
                                             attn_kernel.get("block_k", cached_attention.BLOCK_K)))
    if kernel:  # one bias for all layers; the kernel reads each layer's cache slice in place
        s_cache = kv_cache[0].shape[2]
        bias_cache = mask_to_bias(mask[..., :s_cache])
        bias_new = mask_to_bias(mask[..., s_cache:])

    tiles = None
    if (expert_tiles is not None and unrolled and kv_cache is not None and len(present) == 1
            and "qkv" in layer_params[0][0]["attn"]
            and expert_kernels.layer_supported(embeds[last].shape[0] * lens[0], cfgs[last], expert_tiles)):
        tiles = expert_tiles
        radians = rope_radians(positions, head_dim).reshape(-1, head_dim // 2)
        rope = (jnp.cos(radians), jnp.sin(radians))  # the same angles at every layer

    def attend(q, k, v, cache_l):
        if isinstance(cache_l, int):  # the kernel path: cache_l is the layer index into the stacked cache
            return cached_attention.cached_attention(q, k, v, kv_cache[0], kv_cache[1], bias_cache, bias_new,
                                                     layer=cache_l, **attn_kernel)
        if cache_l is None:
            return attention(q, k, v, mask, impl=joint_attention)
        k = jnp.concatenate([cache_l[0].astype(k.dtype), k], axis=1)
        v = jnp.concatenate([cache_l[1].astype(v.dtype), v], axis=1)
        return attention(q, k, v, mask)

    def kernel_layer(xs, lps, cache_l, hook_l):
        """``layer`` for one expert as four :mod:`expert_kernels` products around the attention."""
        (lp,), c, x = lps, cfgs[last], xs[last]
        b, t, _ = x.shape
        dt = x.dtype
        h = rms_norm(x, lp["pre_attention_norm"]["scale"])
        if tiles["qkv"] is None:
            q, k, v = _qkv(lp["attn"], h, c, 1.0)
            q = apply_rope(q, positions) * jnp.asarray(head_dim**-0.5, dt)
            k = apply_rope(k, positions)
        else:
            qkv = expert_kernels.qkv_rope(h, lp["attn"]["qkv"]["w"].astype(dt), *rope, num_heads=c.num_heads,
                                          num_kv_heads=c.num_kv_heads, tile=tiles["qkv"])
            q, k, v = jnp.split(qkv, [c.num_heads, c.num_heads + c.num_kv_heads], axis=2)
        out = attend(q, k, v, cache_l).reshape(b, t, -1)
        w_out = lp["attn"]["out"]["w"].astype(dt)
        x = x + out @ w_out if tiles["out"] is None else expert_kernels.matmul_residual(out, w_out, x,
                                                                                      tile=tiles["out"])
        if hook is not None:
            x = hook(hook_l, x)
        h = rms_norm(x, lp["pre_ffw_norm"]["scale"])
        hidden = (_geglu(lp["mlp"], h) if tiles["gate"] is None
                  else expert_kernels.geglu(h, lp["mlp"]["gate_up"]["w"].astype(dt), tile=tiles["gate"]))
        w_down = lp["mlp"]["linear"]["w"].astype(dt)
        x = x + hidden @ w_down if tiles["down"] is None else expert_kernels.matmul_residual(hidden, w_down, x,
                                                                                           tile=tiles["down"])
        new_xs = list(xs)
        new_xs[last] = x
        return new_xs, ((k, v), None)

    def layer(xs, scanned):
        lps, cache_l, hook_l = scanned
        if tiles is not None:
            return kernel_layer(xs, lps, cache_l, hook_l)
        qs, ks, vs = [], [], []
        for i, lp in zip(present, lps):
            h = rms_norm(xs[i], lp["pre_attention_norm"]["scale"])
            q_i, k_i, v_i = _qkv(lp["attn"], h, cfgs[i], lora_scales[i])
            qs.append(q_i)
            ks.append(k_i)
            vs.append(v_i)
        q = apply_rope(jnp.concatenate(qs, axis=1), positions)
        k = apply_rope(jnp.concatenate(ks, axis=1), positions)
        v = jnp.concatenate(vs, axis=1)
        q = q * jnp.asarray(head_dim**-0.5, q.dtype)
        new_kv = (k, v)
        out = attend(q, k, v, cache_l)
        splits = [sum(lens[: j + 1]) for j in range(len(lens) - 1)]
        outs = jnp.split(out, splits, axis=1) if splits else [out]
        new_xs = list(xs)
        for i, lp, o in zip(present, lps, outs):
            x = xs[i] + _attn_out(lp["attn"], o, lora_scales[i])
            if hook is not None and i == last:
                x = hook(hook_l, x)
            h = rms_norm(x, lp["pre_ffw_norm"]["scale"])
            new_xs[i] = x + mlp(lp["mlp"], h, lora_scales[i])
        collected = new_xs[0][:, collect_index] if collect_index is not None and 0 in present else None
        return new_xs, (new_kv, collected)

    if remat:
        layer = jax.checkpoint(layer)
    xs0 = [e for e in embeds]
    if unrolled:
        # Per-layer params (``model.prepare_inference_params``): straight-line layers, each reading its own weight
        # buffers. With the stacked form XLA copies every layer's weight slice out of the stack before its matmuls
        # (H100 profile: 900 copies, ~5 ms of a 32 ms denoise call); unrolling the scan alone does not avoid them
        # (docs/performance.md).
        xs, kvs, cols = xs0, [], []
        for l in range(depth):
            cache_l = l if kernel else None if kv_cache is None else (kv_cache[0][l], kv_cache[1][l])
            hook_l = None if hook_xs is None else tuple(None if t is None else _layer_slice(t, l) for t in hook_xs)
            xs, (new_kv, col) = layer(xs, (tuple(lp[l] for lp in layer_params), cache_l, hook_l))
            kvs.append(new_kv)
            cols.append(col)
        xs_final = xs
        kv = (jnp.stack([k for k, _ in kvs]), jnp.stack([v for _, v in kvs]))
        collected = jnp.stack(cols) if cols[0] is not None else None
    else:
        xs_final, (kv, collected) = jax.lax.scan(layer, xs0, (layer_params, kv_cache, hook_xs), length=depth)
    outs = [None] * len(embeds)
    for i in present:
        outs[i] = rms_norm(xs_final[i], experts[i]["final_norm"]["scale"])
    return outs, kv, collected
