"""``favla.kernels.bench --kernels step``'s operands and variants: one later Euler step of the action expert (every
layer) as :mod:`favla.kernels.expert_step`'s persistent kernel against the layers as ``denoise`` runs them with XLA's
ops (``transformer.forward`` on the fused per-layer weights, the force adapter from its folded projections, the
attention over the cached keys), at a config's full shapes with random weights (norm gains and the adapter's
output projection non-zero, so every phase's math shows in the comparison)."""

from __future__ import annotations

import itertools
from typing import Any, Sequence

import jax
import jax.numpy as jnp

from favla.models import model

from favla.kernels import cached_attention, expert_step
from favla.models import config as mcfg
from favla.models import force as force_mod
from favla.models import transformer as tfm


def step_inputs(s: dict[str, int], cfg: mcfg.ModelConfig, dtype, kernels=(expert_step.StepKernel(),),
                seed: int = 0) -> dict[str, Any]:
    """Random operands at ``s``'s shapes (``kernels.bench._shapes``) for ``kernels``: the weights stacked in each
    layout they name; the later steps' cache is the prefix cache plus the state token, padded as ``denoise`` pads
    it and to every kernel's key block (masked keys), its last 3% of prefix keys masked."""
    e = cfg.expert
    b, t, depth, d, f, n, kvh, hd = s["b"], s["t"], e.depth, e.width, e.mlp_dim, e.num_heads, e.num_kv_heads, e.head_dim
    nf = cfg.force.num_tokens
    root, count = jax.random.key(seed), itertools.count()  # a key per operand, however many the layers take

    def w(shape, scale):
        return (jax.random.normal(jax.random.fold_in(root, next(count)), shape) * scale).astype(dtype)

    layers = [{"pre_attention_norm": {"scale": w((d,), 0.2)},
               "attn": {"qkv": {"w": w((d, (n + 2 * kvh) * hd), d**-0.5)},
                        "out": {"w": w((n * hd, d), (n * hd)**-0.5)}},
               "pre_ffw_norm": {"scale": w((d,), 0.2)},
               "mlp": {"gate_up": {"w": w((d, 2 * f), d**-0.5)}, "linear": {"w": w((f, d), f**-0.5)}}}
              for _ in range(depth)]
    cached = s["cache_len"] + 1
    length = model.context_keys_padded(cfg, cached)
    length += -length % max(k.attn_block_k for k in kernels)  # powers of two: the largest is a multiple of all
    valid = jnp.broadcast_to(jnp.arange(length) < cached - max(1, s["cache_len"] // 32), (b, length))
    k_cache, v_cache = w((depth, b, length, kvh, hd), 1.0), w((depth, b, length, kvh, hd), 1.0)
    positions = jnp.broadcast_to(jnp.sum(valid, axis=1, keepdims=True) + jnp.arange(t), (b, t)).astype(jnp.int32)
    adapter = None
    if cfg.use_force_adapter:
        adapter = {"query_scales": [w((d,), 0.2) for _ in range(depth)],
                   "pre": [{"qk": w((b, d, n * nf), d**-0.5), "vo": w((b, n * nf, d), 0.3)} for _ in range(depth)]}
    rad = tfm.rope_radians(positions, hd).reshape(b * t, -1)
    return {"x": w((b, t, d), 1.0), "layers": layers, "final_scale": w((d,), 0.2), "k_cache": k_cache,
            "v_cache": v_cache, "valid": valid, "positions": positions, "adapter": adapter,
            "stacked": {lay: expert_step.stack_weights(layers, lay) for lay in map(expert_step.layout, kernels)},
            "cos": jnp.cos(rad), "sin": jnp.sin(rad),
            "bias": cached_attention.mask_to_bias(valid[:, None])[:, 0]}


def xla_step(x, a, cfg: mcfg.ModelConfig):
    """The expert's layers on the action tokens as ``denoise``'s later steps run them with XLA's ops (final norm)."""
    e = cfg.expert
    b, t = x.shape[:2]
    mask = jnp.concatenate([jnp.broadcast_to(a["valid"][:, None], (b, t, a["valid"].shape[1])),
                            jnp.ones((b, t, t), bool)], axis=-1)
    hook = hook_xs = None
    if a["adapter"] is not None:
        def hook(xs_l, xx):
            scale, pre = xs_l
            upd = force_mod.adapter_apply_precomputed({"query_norm": {"scale": scale}}, pre, e, xx)
            return xx + upd.astype(xx.dtype)

        hook_xs = (a["adapter"]["query_scales"], a["adapter"]["pre"])
    (_, out), _, _ = tfm.forward([None, {"layers": a["layers"], "final_norm": {"scale": a["final_scale"]}}], [e, e],
                                 [1.0, 1.0], [None, x], mask, a["positions"], kv_cache=(a["k_cache"], a["v_cache"]),
                                 hook=hook, hook_xs=hook_xs)
    return out


def kernel_step(x, a, cfg: mcfg.ModelConfig, kernel: expert_step.StepKernel, interpret: bool | None,
                skip: tuple[str, ...] = ()):
    """The same through the persistent kernel -> (output after the final norm, barrier counters); ``skip``: phases
    left out (``expert_step.PHASES``), for their time by difference."""
    qk = vo = None
    if a["adapter"] is not None:
        qk, vo = expert_step.adapter_operands(a["adapter"]["query_scales"], a["adapter"]["pre"], None)
    y, cnt = expert_step.expert_step(x, a["stacked"][expert_step.layout(kernel)], a["k_cache"], a["v_cache"],
                                     a["bias"], a["cos"], a["sin"], qk, vo, num_heads=cfg.expert.num_heads,
                                     kernel=kernel, interpret=interpret, skip=skip)
    return tfm.rms_norm(y, a["final_scale"]), cnt


def step_variants(inp: dict[str, Any], cfg: mcfg.ModelConfig, kernels, interpret: bool | None,
                  skips: Sequence[tuple[str, ...]] = ()) -> dict[str, tuple]:
    """name -> (run(x, args) -> output, config dict, args) for ``kernels.bench.sweep``: XLA's layers, then the
    kernel at each :class:`expert_step.StepKernel`, and at each with each of ``skips``' phase sets left out
    (``"step CONFIG -attn+merge"``; their outputs are meaningless, their config dicts carry ``skip``)."""
    args = {k: v for k, v in inp.items() if k != "x"}
    out = {"xla": (lambda x, a: xla_step(x, a, cfg), {}, args)}
    for k in kernels:
        for sk in ((), *skips):
            tag = {"skip": "+".join(sk)} if sk else {}
            out[f"step {k}" + (f" -{tag['skip']}" if sk else "")] = (
                lambda x, a, k=k, sk=sk: kernel_step(x, a, cfg, k, interpret, sk)[0], {"step": str(k), **tag}, args)
    return out


def check_counters(inp: dict[str, Any], cfg: mcfg.ModelConfig, kernel: expert_step.StepKernel,
                   interpret: bool | None) -> dict[str, int]:
    """One launch's ``{"arrivals", "timeouts", "expected_arrivals"}`` (arrivals = programs x phases x depth)."""
    _, cnt = jax.jit(lambda x, a: kernel_step(x, a, cfg, kernel, interpret))(inp["x"], {k: v for k, v in inp.items()
                                                                                       if k != "x"})
    progs = 1 if (interpret or jax.devices()[0].platform != "gpu") else expert_step._programs(kernel)
    splits = expert_step.splits_used(kernel, inp["k_cache"].shape[2])
    per_layer = expert_step.phases_per_layer(splits, inp["adapter"] is not None)
    cnt = [int(v) for v in jax.device_get(cnt)]
    return {"arrivals": cnt[0], "timeouts": cnt[1], "expected_arrivals": progs * per_layer * cfg.expert.depth}
