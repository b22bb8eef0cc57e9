"""Analytical FLOPs and minimum device-memory bytes of the FAVLA model's hot paths, from a ``ModelConfig``.

What is counted (so that a measured time can be put against a floor, see ``favla.bench.roofline``):

- FLOPs: every matrix product (``dot_general``; the TCN's causal convs are written as matmuls) at 2 * m * n * k.
  Element-wise work (norms, softmax, RoPE, GELU) is left out: it is memory traffic, not tensor-core work, and is
  small next to the products at every size except ``tiny``. ``tests/test_bench_flops.py`` checks these counts
  against an independent count (walking the jaxpr of the real functions and summing their dot_general/conv FLOPs).
- Bytes (the fewest the computation must move through HBM): every parameter the path touches read once at the
  params' storage width (``param_bytes``; 2 for bf16), plus the inputs read once, the outputs written once, the
  prefix KV cache (written by prefill, read by EVERY denoising step: each Euler step runs the expert over all its
  layers again, re-reading the expert's weights and the cache), plus one read and one write of the residual stream
  per layer (activations that cannot stay on chip between layers).

Paths:

- ``prefill``: SigLIP over every camera, token embedding (only the rows of the prompt are read), TCN over the force
  history, VLM over the prefix (``cfg.prefix_len`` tokens), variance head / ForceVLA fusion.
- ``denoise``: once per call the state token and the TCN over the latest force window (adapter), then
  ``cfg.num_denoise_steps`` x [action tokens in, action expert over the suffix against the prefix cache (+ adapter),
  action out].
- ``cycle(n)``: one prefill + ``n`` denoise calls (the fast-slow loop's re-plans per slow update).
- ``train_step``: ``compute_loss`` forward (one joint pass over [prefix; suffix]) + the backward, counted per matrix
  product: a product costs one more forward-worth when its input carries a tangent (the gradient must flow through
  it) and one more when its weight is trainable. Under LoRA the base weights are frozen, but the VLM's activations
  still carry tangents (the force tokens, the variance query and the LoRA factors are trainable), so the backward
  through every decoder layer costs about one forward. SigLIP trains in full under LoRA (openpi's choice), a full
  backward; with ``cfg.lora.freeze_vision`` (frozen, no LoRA, no trainable input) it needs none.
  ``impl.remat`` adds one more forward of the decoder layers (recomputed in the backward). The optimizer's work is
  element-wise (bytes only).

CLI::

    python -m favla.bench.flops --config favla_full --batch-sizes 1 8 [--matmul-tflops 750 --hbm-tb-s 3.0] [--json]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
from typing import Any

import jax

from favla.models import config as mcfg
from favla.models.config import GemmaConfig, ModelConfig
from favla.models.impl import ImplConfig


# ----------------------------------------------------------------------------------------------------------- ledger
@dataclasses.dataclass
class _Product:
    """One matrix product (or a group of identical ones) of the forward pass, with what its backward costs."""

    name: str
    flops: float  # forward FLOPs
    lhs_tangent: bool  # the (activation) input carries a tangent in training -> one more forward-worth backward
    rhs_grad: bool  # the weight is trainable, or the rhs is an activation with a tangent (attention)
    remat: bool  # recomputed in the backward (decoder layers under impl.remat)


class _Ledger:
    def __init__(self) -> None:
        self.items: list[_Product] = []

    def mm(self, name: str, m: float, k: float, n: float, *, lhs_t: bool = True, rhs_g: bool = True,
           remat: bool = False) -> None:
        self.items.append(_Product(name, 2.0 * m * k * n, lhs_t, rhs_g, remat))

    def forward(self) -> float:
        return sum(p.flops for p in self.items)

    def backward(self) -> float:
        return sum(p.flops * (int(p.lhs_tangent) + int(p.rhs_grad)) for p in self.items)

    def recompute(self) -> float:
        return sum(p.flops for p in self.items if p.remat)

    def by_name(self) -> dict[str, float]:
        out: dict[str, float] = {}
        for p in self.items:
            key = p.name.split(".")[0]
            out[key] = out.get(key, 0.0) + p.flops
        return out


# ------------------------------------------------------------------------------------------------------ components
def _vision(led: _Ledger, cfg: ModelConfig, n_img: int, train_w: bool) -> None:
    v = cfg.vision
    t, w, p = cfg.tokens_per_image, v.width, v.patch_size
    m = n_img * t
    # A frozen tower with images as inputs has no tangent anywhere (no backward at all).
    led.mm("vision.patch", m, p * p * 3, w, lhs_t=False, rhs_g=train_w)
    for _ in range(v.depth):
        led.mm("vision.qkv", m, w, 3 * w, lhs_t=train_w, rhs_g=train_w)
        led.mm("vision.attn", n_img * t, w, t, lhs_t=train_w, rhs_g=train_w)  # logits: per image t x t over heads
        led.mm("vision.attn", n_img * t, t, w, lhs_t=train_w, rhs_g=train_w)  # probs @ v
        led.mm("vision.out", m, w, w, lhs_t=train_w, rhs_g=train_w)
        led.mm("vision.mlp", m, w, v.mlp_dim, lhs_t=train_w, rhs_g=train_w)
        led.mm("vision.mlp", m, v.mlp_dim, w, lhs_t=train_w, rhs_g=train_w)
    led.mm("vision.head", m, w, cfg.vlm.width, lhs_t=train_w, rhs_g=train_w)


def _tcn(led: _Ledger, cfg: ModelConfig, b: int, steps: int, widths: list[int]) -> None:
    f = cfg.force
    m = b * steps
    led.mm("tcn.input_proj", m, cfg.force_dim, f.d_f, lhs_t=False)
    for _ in f.dilations:
        for _ in range(2):
            led.mm("tcn.conv", m, f.kernel_size * f.d_f, f.d_f)
    for d in widths:
        led.mm("tcn.force_proj", b * f.num_tokens, f.d_f, d)


def _lora_rank(cfg: ModelConfig, expert_index: int) -> int:
    if cfg.lora is None:
        return 0
    return cfg.lora.vlm_rank if expert_index == 0 else cfg.lora.expert_rank


def _decoder_layer(
    led: _Ledger,
    cfg: ModelConfig,
    experts: list[tuple[int, GemmaConfig, int]],  # (expert index, config, tokens incl. batch)
    attn_q: int,
    attn_k: int,
    *,
    base_trainable: bool,
    remat: bool,
    tag: str,
) -> None:
    """One shared-attention layer: per-expert projections/MLP on their tokens, one joint attention
    (``attn_q`` queries x ``attn_k`` keys, batch folded in the query count)."""
    for idx, g, m in experts:
        r = _lora_rank(cfg, idx)
        d, n, kv, h, ff = g.width, g.num_heads, g.num_kv_heads, g.head_dim, g.mlp_dim
        for site, k_in, n_out in (("q", d, n * h), ("kv", d, 2 * kv * h), ("out", n * h, d), ("gating", d, 2 * ff),
                                  ("linear", ff, d)):
            # Under jax.checkpoint the backward recomputes only what the VJP needs: the MLP's output product (and
            # its LoRA B) only feeds the residual add, so it is not recomputed.
            rec = remat and site != "linear"
            led.mm(f"{tag}.{site}", m, k_in, n_out, rhs_g=base_trainable, remat=rec)
            if r:
                # A: per-head for q/kv (x @ A_head for every head: heads x d x r), bottleneck for the rest.
                a_out = {"q": n * r, "kv": 2 * kv * r, "out": r, "gating": 2 * r, "linear": r}[site]
                b_in = {"q": r, "kv": r, "out": r, "gating": r, "linear": r}[site]
                b_out = {"q": n * h, "kv": 2 * kv * h, "out": d, "gating": 2 * ff, "linear": d}[site]
                # The per-head B factors of q/kv/gating contract r per head (n x r x h), not n*r.
                led.mm(f"{tag}.lora", m, k_in, a_out, remat=remat)
                led.mm(f"{tag}.lora", m, b_in, b_out, remat=rec)
    g0 = experts[0][1]
    nh = g0.num_heads * g0.head_dim
    led.mm(f"{tag}.attn", attn_q, nh, attn_k, remat=remat)  # logits over all query heads
    led.mm(f"{tag}.attn", attn_q, attn_k, nh, remat=remat)  # probs @ v


def _adapter(led: _Ledger, cfg: ModelConfig, b: int, remat: bool) -> None:
    g = cfg.expert
    h_a, nf = cfg.action_horizon, cfg.force.num_tokens
    nh = g.num_heads * g.head_dim
    led.mm("adapter.q", b * h_a, g.width, nh, remat=remat)
    led.mm("adapter.kv", b * nf, g.width, 2 * g.num_kv_heads * g.head_dim, remat=remat)
    led.mm("adapter.attn", b * h_a, nh, nf, remat=remat)
    led.mm("adapter.attn", b * h_a, nf, nh, remat=remat)
    led.mm("adapter.out", b * h_a, nh, g.width, remat=remat)


def _adapter_precompute(led: _Ledger, cfg: ModelConfig, b: int) -> None:
    """``force.adapter_precompute``, once per ``denoise`` call and layer: K/V, W_q K^T and V W_o."""
    g = cfg.expert
    nf, nh = cfg.force.num_tokens, g.num_heads * g.head_dim
    led.mm("adapter.kv", b * nf, g.width, 2 * g.num_kv_heads * g.head_dim, lhs_t=False)
    led.mm("adapter.qk", g.width, nh, b * nf, lhs_t=False)
    led.mm("adapter.vo", b * nf, nh, g.width, lhs_t=False)


def _adapter_cached(led: _Ledger, cfg: ModelConfig, b: int) -> None:
    """``force.adapter_apply_precomputed``, every Euler step and layer: two thin products."""
    g = cfg.expert
    h_a, m = cfg.action_horizon, g.num_heads * cfg.force.num_tokens
    led.mm("adapter.attn", b * h_a, g.width, m, lhs_t=False)
    led.mm("adapter.attn", b * h_a, m, g.width, lhs_t=False)


def _action_in(led: _Ledger, cfg: ModelConfig, b: int) -> None:
    d1, h = cfg.expert.width, cfg.action_horizon
    led.mm("action_io.in", b * h, cfg.flow_dim, d1, lhs_t=False)
    led.mm("action_io.posemb", b, 1, d1 // 2, lhs_t=False, rhs_g=False)  # sincos outer product (a dot_general)
    led.mm("action_io.time_mlp", b * h, 2 * d1, d1)
    led.mm("action_io.time_mlp", b * h, d1, d1)


def _action_out(led: _Ledger, cfg: ModelConfig, b: int) -> None:
    led.mm("action_io.out", b * cfg.action_horizon, cfg.expert.width, cfg.flow_dim)


def _suffix_context(led: _Ledger, cfg: ModelConfig, b: int) -> None:
    d1 = cfg.expert.width
    if cfg.use_ta_force_token:
        hid = cfg.ta_hidden or d1
        led.mm("ta_vla.fc1", b, cfg.force_history_len * cfg.force_dim, hid, lhs_t=False)
        led.mm("ta_vla.fc2", b, hid, d1)
    led.mm("action_io.state", b, cfg.padded_action_dim, d1, lhs_t=False)
    if cfg.use_force_adapter:
        _tcn(led, cfg, b, cfg.force_latest_len, [d1])


def _prefix_extras(led: _Ledger, cfg: ModelConfig, b: int, s: int) -> None:
    """Variance head and ForceVLA fusion (run on the VLM's ``s`` outputs in prefill and in the training forward)."""
    if cfg.use_variance_head:
        dims = (cfg.variance_readout_layers * cfg.vlm.width, *cfg.variance_hidden, 1)
        for i in range(len(dims) - 1):
            led.mm("variance_head", b, dims[i], dims[i + 1])
    if cfg.use_forcevla:
        from favla.models import heads

        g = heads.forcevla_block_config(cfg)
        s = s + 1
        e, w, m = cfg.forcevla_num_experts, cfg.vlm.width, cfg.forcevla_mlp_dim
        led.mm("forcevla.force_in", b, cfg.force_dim, w, lhs_t=False)
        # ForceVLA's block is a fresh module: trainable, no LoRA.
        _decoder_layer(led, dataclasses.replace(cfg, lora=None), [(0, g, b * s)], b * s, s, base_trainable=True,
                       remat=False, tag="forcevla")
        led.mm("forcevla.moe", b * s, w, e)  # router
        led.mm("forcevla.moe", e * b * s, w, m)  # every expert on every token (dense top-1 via one-hot)
        led.mm("forcevla.moe", e * b * s, m, w)
        led.mm("forcevla.moe", b * s, e, w)  # one-hot combine einsum
        led.mm("forcevla.out", b * cfg.action_horizon, w, cfg.expert.width)


# ---------------------------------------------------------------------------------------------------------- bytes
def _param_bytes_by_group(cfg: ModelConfig, param_bytes: float) -> dict[str, float]:
    """Bytes of each parameter group (exact leaf shapes from ``jax.eval_shape(init_params)``)."""
    from favla.models import model

    shapes = jax.eval_shape(lambda: model.init_params(cfg, jax.random.key(0)))

    def size(tree: Any) -> float:
        return float(sum(math.prod(x.shape) for x in jax.tree.leaves(tree))) * param_bytes

    io = dict(shapes["action_io"])
    out = {
        "vision": size(shapes["vision"]),
        "vlm_layers": size(shapes["vlm"]["layers"]) + size(shapes["vlm"]["final_norm"]),
        "embedding_row": cfg.vlm.width * param_bytes,
        "expert_layers": size(shapes["expert"]),
        "force_tokenizer": size(shapes.get("force_tokenizer", {})),
        "force_proj_vlm": size(shapes.get("force_proj", {}).get("vlm", {})),
        "force_proj_expert": size(shapes.get("force_proj", {}).get("expert", {})),
        "force_adapter": size(shapes.get("force_adapter", {})),
        "variance_head": size(shapes.get("variance_head", {})),
        "forcevla": size(shapes.get("forcevla", {})),
        "ta_vla": size(shapes.get("ta_vla", {})),
        "state_proj": size(io.pop("state_proj")),
        "action_io_step": size(io),
        "total": size(shapes),
    }
    return out


def _kv_cache_bytes(cfg: ModelConfig, b: int, act_bytes: float, impl: ImplConfig = ImplConfig()) -> float:
    g = cfg.vlm
    return g.depth * b * impl.prefill_len(cfg) * 2 * g.num_kv_heads * g.head_dim * act_bytes


# --------------------------------------------------------------------------------------- independent jaxpr count
def _conv_flops(eqn) -> float:
    lhs, rhs = (v.aval for v in eqn.invars[:2])
    out = eqn.outvars[0].aval
    dn = eqn.params["dimension_numbers"]
    rhs_spec = dn.rhs_spec  # (out feature dim, in feature dim, spatial...)
    window = math.prod(rhs.shape[i] for i in rhs_spec[2:])
    in_feat = rhs.shape[rhs_spec[1]]
    return 2.0 * math.prod(out.shape) * in_feat * window


def jaxpr_flops(jaxpr) -> float:
    """Matrix-product FLOPs of a (closed) jaxpr: 2 * prod(out) * prod(contracted) per dot_general, the same for
    convolutions, recursing into sub-jaxprs (pjit, remat, custom_jvp/vjp; scan bodies times their length; cond: the
    most expensive branch). An independent count to check the analytical ledgers against."""
    jaxpr = getattr(jaxpr, "jaxpr", jaxpr)
    total = 0.0
    for eqn in jaxpr.eqns:
        name = eqn.primitive.name
        if name == "dot_general":
            (lc, _rc), _ = eqn.params["dimension_numbers"]
            lhs = eqn.invars[0].aval
            total += 2.0 * math.prod(eqn.outvars[0].aval.shape) * math.prod(lhs.shape[i] for i in lc)
        elif name == "conv_general_dilated":
            total += _conv_flops(eqn)
        elif name == "scan":
            total += eqn.params["length"] * jaxpr_flops(eqn.params["jaxpr"])
        elif name == "cond":
            total += max(jaxpr_flops(br) for br in eqn.params["branches"])
        elif name == "while":
            body = jaxpr_flops(eqn.params["body_jaxpr"])
            if body:
                raise ValueError("jaxpr_flops: a while loop with matrix products has no static trip count")
        else:
            for key in ("jaxpr", "call_jaxpr", "fun_jaxpr"):
                sub = eqn.params.get(key)
                if sub is not None:
                    total += jaxpr_flops(sub)
                    break
    return total


# ------------------------------------------------------------------------------------------------------- public
@dataclasses.dataclass(frozen=True)
class Cost:
    """FLOPs and minimum bytes of one path; ``parts`` breaks the FLOPs down by module."""

    flops: float
    bytes: float
    parts: dict[str, float] = dataclasses.field(default_factory=dict)
    bytes_parts: dict[str, float] = dataclasses.field(default_factory=dict)

    def floor_ms(self, matmul_tflops: float, hbm_tb_s: float) -> dict[str, Any]:
        """Time floors: FLOPs / matmul rate, bytes / bandwidth, and the larger of the two (the bound)."""
        t_c = self.flops / (matmul_tflops * 1e12) * 1e3
        t_m = self.bytes / (hbm_tb_s * 1e12) * 1e3
        return {"compute_ms": t_c, "memory_ms": t_m, "floor_ms": max(t_c, t_m),
                "bound": "compute" if t_c >= t_m else "memory"}

    def to_dict(self) -> dict[str, Any]:
        return {"flops": self.flops, "bytes": self.bytes, "flops_parts": dict(self.parts),
                "bytes_parts": dict(self.bytes_parts)}


def _act_bytes(cfg: ModelConfig) -> float:
    return 2.0 if cfg.dtype == "bfloat16" else 4.0


def prefill_ledger(cfg: ModelConfig, b: int, impl: ImplConfig = ImplConfig()) -> _Ledger:
    led = _Ledger()
    _vision(led, cfg, b * len(cfg.camera_names), train_w=False)
    if cfg.use_prefix_force:
        _tcn(led, cfg, b, cfg.force_history_len, [cfg.vlm.width])
    s = impl.prefill_len(cfg)
    for _ in range(cfg.vlm.depth):
        _decoder_layer(led, cfg, [(0, cfg.vlm, b * s)], b * s, s, base_trainable=False, remat=False, tag="vlm")
    _prefix_extras(led, cfg, b, s)
    return led


def prefill_cost(cfg: ModelConfig, b: int, param_bytes: float = 2.0, impl: ImplConfig = ImplConfig()) -> Cost:
    """``model.prefill`` at batch ``b``."""
    led = prefill_ledger(cfg, b, impl)
    pb = _param_bytes_by_group(cfg, param_bytes)
    ab = _act_bytes(cfg)
    s = impl.prefill_len(cfg)
    weights = pb["vision"] + pb["vlm_layers"] + b * cfg.max_token_len * pb["embedding_row"] + pb["variance_head"]
    weights += pb["forcevla"]
    if cfg.use_prefix_force:
        weights += pb["force_tokenizer"] + pb["force_proj_vlm"]
    inputs = b * len(cfg.camera_names) * cfg.image_size**2 * 3 * 4.0 + b * cfg.max_token_len * 5.0
    inputs += b * cfg.force_history_len * cfg.force_dim * 4.0
    kv = _kv_cache_bytes(cfg, b, ab, impl)
    resid = 2 * ab * b * (cfg.vision.depth * len(cfg.camera_names) * cfg.tokens_per_image * cfg.vision.width
                          + cfg.vlm.depth * s * cfg.vlm.width)
    bp = {"weights": weights, "inputs": inputs, "kv_cache_write": kv, "residual": resid}
    return Cost(led.forward(), sum(bp.values()), led.by_name(), bp)


def _denoise_step_tokens(cfg: ModelConfig, k: int, impl: ImplConfig = ImplConfig()) -> list[int]:
    """Suffix tokens each Euler step runs: all of them, or (``cache_context_tokens``) only the H action tokens
    after step 1."""
    if impl.cache_context_tokens and k > 1:
        return [cfg.suffix_len] + [cfg.action_horizon] * (k - 1)
    return [cfg.suffix_len] * k


def denoise_ledger(cfg: ModelConfig, b: int, steps: int | None = None, impl: ImplConfig = ImplConfig()) -> _Ledger:
    k = cfg.num_denoise_steps if steps is None else steps
    led = _Ledger()
    _suffix_context(led, cfg, b)
    ts, s = cfg.suffix_len, impl.prefill_len(cfg)
    # Partial adapter_layers still run the adapter in every layer with a 0 gate (see model._adapter_hook).
    if cfg.use_force_adapter:
        for _ in range(cfg.expert.depth):
            _adapter_precompute(led, cfg, b)
    from favla.models.model import context_keys_padded

    for t in _denoise_step_tokens(cfg, k, impl):
        _action_in(led, cfg, b)
        # the keys are prefix + whole suffix: after step 1 the context tokens' K/V sit in the cache, which is padded
        # with masked keys (computed like any other key)
        keys = s + ts if t == ts else context_keys_padded(cfg, s + ts - t, impl) + t
        for _ in range(cfg.expert.depth):
            _decoder_layer(led, cfg, [(1, cfg.expert, b * t)], b * t, keys, base_trainable=False, remat=False,
                           tag="expert")
        if cfg.use_force_adapter:
            for _ in range(cfg.expert.depth):
                _adapter_cached(led, cfg, b)
        _action_out(led, cfg, b)
    return led


def denoise_cost(cfg: ModelConfig, b: int, param_bytes: float = 2.0, steps: int | None = None,
                 impl: ImplConfig = ImplConfig()) -> Cost:
    """``model.denoise`` at batch ``b`` (``cfg.num_denoise_steps`` Euler steps unless ``steps``)."""
    k = cfg.num_denoise_steps if steps is None else steps
    led = denoise_ledger(cfg, b, k, impl)
    pb = _param_bytes_by_group(cfg, param_bytes)
    ab = _act_bytes(cfg)
    once = pb["state_proj"] + pb["ta_vla"]
    per_step = pb["expert_layers"] + pb["action_io_step"]
    if cfg.use_force_adapter:
        # The adapter's projections are read once per call (adapter_precompute); each step reads the folded
        # W_q K^T and V W_o instead, [D, N n_f] each per layer.
        once += pb["force_tokenizer"] + pb["force_proj_expert"] + pb["force_adapter"]
        per_step += 2 * ab * b * cfg.expert.depth * cfg.expert.width * cfg.expert.num_heads * cfg.force.num_tokens
    kv = _kv_cache_bytes(cfg, b, ab, impl) * k  # every step reads the whole prefix cache again
    io = b * (cfg.state_dim + cfg.force_latest_len * cfg.force_dim + 2 * cfg.action_horizon * cfg.action_dim) * 4.0
    resid = 2 * ab * b * cfg.expert.depth * sum(_denoise_step_tokens(cfg, k, impl)) * cfg.expert.width
    bp = {"weights_once": once, "weights_per_step_x_k": per_step * k, "kv_cache_reads": kv, "io": io,
          "residual": resid}
    return Cost(led.forward(), sum(bp.values()), led.by_name(), bp)


def cycle_cost(cfg: ModelConfig, b: int, n: int, param_bytes: float = 2.0, impl: ImplConfig = ImplConfig()) -> Cost:
    """One fast-slow cycle: one prefill + ``n`` denoise calls."""
    p, d = prefill_cost(cfg, b, param_bytes, impl), denoise_cost(cfg, b, param_bytes, impl=impl)
    parts = {"prefill": p.flops, "denoise_x_n": n * d.flops}
    return Cost(p.flops + n * d.flops, p.bytes + n * d.bytes, parts,
                {"prefill": p.bytes, "denoise_x_n": n * d.bytes})


def train_ledger(cfg: ModelConfig, b: int, impl: ImplConfig = ImplConfig()) -> _Ledger:
    """The forward of ``compute_loss`` with tangent/trainability flags for the backward."""
    led = _Ledger()
    lora = cfg.lora is not None
    _vision(led, cfg, b * len(cfg.camera_names), train_w=not (lora and cfg.lora.freeze_vision))
    if cfg.use_prefix_force:
        _tcn(led, cfg, b, cfg.force_history_len, [cfg.vlm.width])
    _suffix_context(led, cfg, b)
    _action_in(led, cfg, b)
    s, ts = cfg.prefix_len, cfg.suffix_len
    remat = impl.remat
    for _ in range(cfg.vlm.depth):
        # Joint pass: both experts' projections on their own tokens, one attention over (s + ts)^2.
        # Every decoder activation carries a tangent (trainable LoRA factors / force tokens / action_io upstream;
        # inside lax.scan the carry's tangent is a fixed point over all layers).
        _decoder_layer(led, cfg, [(0, cfg.vlm, b * s), (1, cfg.expert, b * ts)], b * (s + ts), s + ts,
                       base_trainable=not lora, remat=remat, tag="decoder")
    if cfg.use_force_adapter:
        for _ in range(cfg.expert.depth):
            _adapter(led, cfg, b, remat=remat)
    _prefix_extras(led, cfg, b, s)
    _action_out(led, cfg, b)
    return led


def _frozen_cast_count(cfg: ModelConfig) -> tuple[float, float]:
    """(number of weights ``model.cast_frozen_weights`` stores in the compute dtype, that dtype's bytes)."""
    from favla.models import model

    shapes = jax.eval_shape(lambda: model.init_params(cfg, jax.random.key(0)))
    cast = jax.eval_shape(lambda p: model.cast_frozen_weights(p, cfg), shapes)
    n = sum(math.prod(a.shape) for a, c in zip(jax.tree.leaves(shapes), jax.tree.leaves(cast)) if a.dtype != c.dtype)
    return float(n), float(jax.numpy.dtype(cfg.dtype).itemsize)


def train_step_cost(cfg: ModelConfig, b: int, param_bytes: float = 4.0, act_bytes_saved: float | None = None,
                    frozen_in_compute_dtype: bool = True, impl: ImplConfig = ImplConfig()) -> Cost:
    """One optimizer step on a batch of ``b`` (forward + backward (+ remat recompute) FLOPs).

    Bytes: every parameter read in the forward, again in the backward (and once more under remat), plus the
    optimizer's read-modify-write of the trainable leaves (param, grad, Adam m and v in float32), plus the residual
    stream written in the forward and read in the backward. Parameters are stored at ``param_bytes``, except, with
    ``frozen_in_compute_dtype`` (the trainer's default), the LoRA-frozen matmul weights at the compute dtype's size."""
    led = train_ledger(cfg, b, impl)
    pb = _param_bytes_by_group(cfg, param_bytes)
    from favla.models import summary

    counts = summary.param_counts(cfg)
    reads = 2 + (1 if impl.remat else 0)
    stored = pb["total"] - (cfg.vocab_size - b * cfg.max_token_len) * pb["embedding_row"]
    if frozen_in_compute_dtype:
        n_cast, cast_bytes = _frozen_cast_count(cfg)
        stored -= n_cast * max(param_bytes - cast_bytes, 0.0)
    weights = stored * reads
    opt = counts["trainable"] * 4.0 * 7  # read p, g, m, v; write p, m, v
    ab = _act_bytes(cfg) if act_bytes_saved is None else act_bytes_saved
    resid = 2 * ab * b * cfg.vlm.depth * ((cfg.prefix_len) * cfg.vlm.width + cfg.suffix_len * cfg.expert.width)
    bp = {"weights": weights, "optimizer": opt, "residual": resid}
    parts = led.by_name()
    parts["backward"] = led.backward()
    parts["remat"] = led.recompute()
    return Cost(led.forward() + led.backward() + led.recompute(), sum(bp.values()), parts, bp)


def report(cfg: ModelConfig, batch_sizes: list[int], matmul_tflops: float | None = None,
           hbm_tb_s: float | None = None, param_bytes: float = 2.0) -> dict[str, Any]:
    """All paths at every batch size (plus floors when both ceilings are given), as plain data."""
    out: dict[str, Any] = {"config": cfg.name, "dtype": cfg.dtype, "param_bytes": param_bytes, "paths": {}}
    for b in batch_sizes:
        paths = {
            "prefill": prefill_cost(cfg, b, param_bytes),
            "denoise": denoise_cost(cfg, b, param_bytes),
            "denoise_step": denoise_cost(cfg, b, param_bytes, steps=1),
            **{f"cycle_n{n}": cycle_cost(cfg, b, n, param_bytes) for n in (1, 4, 8)},
            "train_step": train_step_cost(cfg, b),
        }
        row = {}
        for name, c in paths.items():
            d = c.to_dict()
            if matmul_tflops and hbm_tb_s:
                d.update(c.floor_ms(matmul_tflops, hbm_tb_s))
            row[name] = d
        if matmul_tflops and hbm_tb_s:
            # A cycle's parts run one after the other: its floor is the sum of their floors (tighter than the
            # floor of the summed counts, which would let prefill's compute overlap denoise's memory traffic).
            for n in (1, 4, 8):
                pre, den = row["prefill"], row["denoise"]
                row[f"cycle_n{n}"].update(
                    compute_ms=pre["compute_ms"] + n * den["compute_ms"],
                    memory_ms=pre["memory_ms"] + n * den["memory_ms"],
                    floor_ms=pre["floor_ms"] + n * den["floor_ms"],
                    bound=f"prefill {pre['bound']}, denoise {den['bound']}",
                )
        out["paths"][str(b)] = row
    return out


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description="Analytical FLOPs / bytes / floors of the model's hot paths")
    parser.add_argument("--config", default="favla_full")
    parser.add_argument("--batch-sizes", type=int, nargs="+", default=[1, 8])
    parser.add_argument("--dtype", default="bfloat16", choices=mcfg.DTYPES)
    parser.add_argument("--matmul-tflops", type=float, default=None, help="measured bf16 matmul rate (TFLOP/s)")
    parser.add_argument("--hbm-tb-s", type=float, default=None, help="measured copy bandwidth (TB/s, read+write)")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    cfg = mcfg.get_model_config(args.config, dtype=args.dtype, param_dtype=args.dtype)
    rep = report(cfg, args.batch_sizes, args.matmul_tflops, args.hbm_tb_s,
                 param_bytes=2.0 if args.dtype == "bfloat16" else 4.0)
    if args.json:
        print(json.dumps(rep, indent=1))
        return
    for b, row in rep["paths"].items():
        for name, d in row.items():
            line = f"b={b:>3} {name:>13}: {d['flops'] / 1e12:8.3f} TFLOP {d['bytes'] / 1e9:8.3f} GB"
            if "floor_ms" in d:
                line += f"  floor {d['floor_ms']:8.3f} ms ({d['bound']})"
            print(line)


if __name__ == "__main__":
    main()
