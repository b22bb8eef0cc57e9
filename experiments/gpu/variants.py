"""Candidate speed changes to the model's inference path, applied by patching favla.models at run time.

Used by the device scripts in this folder to time each change against the unchanged model in ONE device call, before
the change is made in favla/models (owned by the model workstream until its final commit). Every variant computes the
same function as the model (checked on CPU by ``check_variants`` and on the GPU against the baseline output).

Options (``Variant``):
- ``unroll``: decoder/ViT layers unrolled (``lax.scan(..., unroll=True)``) and the K Euler steps unrolled: one
  straight-line program instead of nested while loops (each loop iteration on GPU costs a device->host predicate
  copy unless XLA captures it in a CUDA graph, and hides cross-layer fusion).
- ``unstack``: per-layer parameter lists prepared once outside jit (no dynamic-slice of stacked weights per layer).
- ``merge_lora``: W + (alpha/r) A B merged once (inference only): 10 small products per layer fewer.
- ``attn``: "einsum" (the model's own), "cudnn" or "xla" (``jax.nn.dot_product_attention``).
"""

from __future__ import annotations

import contextlib
import dataclasses
from typing import Any

import jax
import jax.numpy as jnp

from favla.models import lora as lora_mod
from favla.models import model as fmodel
from favla.models import transformer as tfm
from favla.models import vision as vis


@dataclasses.dataclass(frozen=True)
class Variant:
    name: str
    unroll: bool = False
    unstack: bool = False
    merge_lora: bool = False
    attn: str = "einsum"


# --------------------------------------------------------------------------------------------- params transforms
MERGE_EQ = {
    "q_einsum": "lndr,lnrh->lndh",
    "kv_einsum": "lckdr,lckrh->lckdh",
    "attn_vec_einsum": "lnhr,lrd->lnhd",
    "gating_einsum": "lcdr,lcrf->lcdf",
    "linear": "lfr,lrd->lfd",
}


def merge_lora(params: dict, cfg) -> dict:
    """Fold every LoRA update into its base weight (float32 sum, cast back): the same function, fewer products."""
    if cfg.lora is None:
        return params
    scales = {"vlm": cfg.lora.vlm_alpha / cfg.lora.vlm_rank, "expert": cfg.lora.expert_alpha / cfg.lora.expert_rank}
    out = dict(params)
    for top, s in scales.items():
        layers = params[top]["layers"]
        new_layers = {}
        for group, sub in layers.items():
            if group in ("attn", "mlp"):
                new_layers[group] = {}
                for site, p in sub.items():
                    if "lora_a" in p:
                        delta = jnp.einsum(MERGE_EQ[site], p["lora_a"].astype(jnp.float32),
                                           p["lora_b"].astype(jnp.float32))
                        w = (p["w"].astype(jnp.float32) + s * delta).astype(p["w"].dtype)
                        new_layers[group][site] = {"w": w}
                    else:
                        new_layers[group][site] = p
            else:
                new_layers[group] = sub
        out[top] = {**params[top], "layers": new_layers}
    return out


def _split(tree, n):
    return [jax.tree.map(lambda a, i=i: a[i], tree) for i in range(n)]


def unstack(params: dict, cfg) -> dict:
    """Stacked-over-depth layer params -> python lists of per-layer dicts (done once, outside jit)."""
    out = dict(params)
    out["vlm"] = {**params["vlm"], "layers": _split(params["vlm"]["layers"], cfg.vlm.depth)}
    out["expert"] = {**params["expert"], "layers": _split(params["expert"]["layers"], cfg.expert.depth)}
    enc = params["vision"]["encoder"]
    out["vision"] = {**params["vision"], "encoder": {**enc, "layers": _split(enc["layers"], cfg.vision.depth)}}
    if "force_adapter" in params and len(cfg.adapter_layer_indices) == cfg.expert.depth:
        out["force_adapter"] = _split(params["force_adapter"], cfg.expert.depth)
    return out


# ---------------------------------------------------------------------------------------------------- attention
def make_attention(impl: str):
    if impl == "einsum":
        return tfm.attention

    def attention(q, k, v, mask):
        # q already scaled by head_dim**-0.5; jax.nn.dot_product_attention takes [b, t, n, h] / [b, s, kv, h].
        m = None if mask is None else mask[:, None, :, :]
        return jax.nn.dot_product_attention(q, k, v, mask=m, scale=1.0, implementation=impl)

    return attention


# ------------------------------------------------------------------------------------------------------ forward
def make_forward(var: Variant):
    attention = make_attention(var.attn)

    def forward(experts, cfgs, lora_scales, embeds, mask, positions, *, kv_cache=None, hook=None, hook_xs=None,
                collect_index=None, remat=False):
        present = [i for i, e in enumerate(embeds) if e is not None]
        lens = [embeds[i].shape[1] for i in present]
        last = present[-1]
        depth = cfgs[present[0]].depth
        head_dim = cfgs[present[0]].head_dim

        def layer(xs, scanned):
            lps, cache_l, hook_l = scanned
            qs, ks, vs = [], [], []
            for i, lp in zip(present, lps):
                h = tfm.rms_norm(xs[i], lp["pre_attention_norm"]["scale"])
                qs.append(lora_mod.einsum("q_einsum", h, lp["attn"]["q_einsum"], lora_scales[i]))
                kv = lora_mod.einsum("kv_einsum", h, lp["attn"]["kv_einsum"], lora_scales[i])
                ks.append(kv[0])
                vs.append(kv[1])
            q = tfm.apply_rope(jnp.concatenate(qs, axis=1), positions)
            k = tfm.apply_rope(jnp.concatenate(ks, axis=1), positions)
            v = jnp.concatenate(vs, axis=1)
            q = q * jnp.asarray(head_dim**-0.5, q.dtype)
            new_kv = (k, v)
            if cache_l is not None:
                k = jnp.concatenate([cache_l[0].astype(k.dtype), k], axis=1)
                v = jnp.concatenate([cache_l[1].astype(v.dtype), v], axis=1)
            out = attention(q, k, v, mask)
            splits = [sum(lens[: j + 1]) for j in range(len(lens) - 1)]
            outs = jnp.split(out, splits, axis=1) if splits else [out]
            new_xs = list(xs)
            for i, lp, o in zip(present, lps, outs):
                x = xs[i] + lora_mod.einsum("attn_vec_einsum", o, lp["attn"]["attn_vec_einsum"], lora_scales[i])
                if hook is not None and i == last:
                    x = hook(hook_l, x)
                h = tfm.rms_norm(x, lp["pre_ffw_norm"]["scale"])
                new_xs[i] = x + tfm.mlp(lp["mlp"], h, lora_scales[i])
            collected = new_xs[0][:, collect_index] if collect_index is not None and 0 in present else None
            return new_xs, (new_kv, collected)

        if remat:
            layer = jax.checkpoint(layer)
        layer_params = tuple(experts[i]["layers"] for i in present)
        xs = list(embeds)
        if isinstance(layer_params[0], list):  # unstacked: python loop over depth
            hp = None
            if hook_xs is not None:
                hp_p, gate = hook_xs
                hp = [(hp_p[l] if isinstance(hp_p, list) else jax.tree.map(lambda a, l=l: a[l], hp_p),
                       None if gate is None else gate[l]) for l in range(depth)]
            kvs, cols = [], []
            for l in range(depth):
                cache_l = None if kv_cache is None else (kv_cache[0][l], kv_cache[1][l])
                xs, (nkv, col) = layer(xs, (tuple(lp[l] for lp in layer_params), cache_l,
                                            None if hp is None else hp[l]))
                kvs.append(nkv)
                cols.append(col)
            kv = (jnp.stack([a for a, _ in kvs]), jnp.stack([b for _, b in kvs]))
            collected = jnp.stack(cols) if cols[0] is not None else None
        else:
            xs, (kv, collected) = jax.lax.scan(layer, xs, (layer_params, kv_cache, hook_xs), length=depth,
                                               unroll=bool(var.unroll))
        outs = [None] * len(embeds)
        for i in present:
            outs[i] = tfm.rms_norm(xs[i], experts[i]["final_norm"]["scale"])
        return outs, kv, collected

    return forward


def make_encode(var: Variant):
    vattn = make_attention(var.attn)

    def encode(params, cfg, images, dtype):
        b, hh, ww, c = images.shape
        p = cfg.patch_size
        x = images.astype(dtype).reshape(b, hh // p, p, ww // p, p, c).transpose(0, 1, 3, 2, 4, 5)
        x = x.reshape(b, (hh // p) * (ww // p), p * p * c)
        kernel = params["embedding"]["kernel"].reshape(p * p * c, -1).astype(dtype)
        x = x @ kernel + params["embedding"]["bias"].astype(dtype)
        x = x + params["pos_embedding"].astype(dtype)
        n = cfg.num_heads
        scale = (cfg.width // n) ** -0.5

        def block(x, lp):
            y = vis.layer_norm(x, lp["ln_1"])
            a = lp["attn"]
            q = jnp.einsum("btd,dnh->btnh", y, a["query"]["kernel"].astype(dtype)) + a["query"]["bias"].astype(dtype)
            k = jnp.einsum("btd,dnh->btnh", y, a["key"]["kernel"].astype(dtype)) + a["key"]["bias"].astype(dtype)
            v = jnp.einsum("btd,dnh->btnh", y, a["value"]["kernel"].astype(dtype)) + a["value"]["bias"].astype(dtype)
            if var.attn == "einsum":
                logits = jnp.einsum("btnh,bsnh->bnts", q * jnp.asarray(scale, dtype), k,
                                    preferred_element_type=jnp.float32)
                probs = jax.nn.softmax(logits, axis=-1).astype(dtype)
                o = jnp.einsum("bnts,bsnh->btnh", probs, v)
            else:
                o = vattn(q * jnp.asarray(scale, dtype), k, v, None)
            x = x + jnp.einsum("btnh,nhd->btd", o, a["out"]["kernel"].astype(dtype)) + a["out"]["bias"].astype(dtype)
            y = vis.layer_norm(x, lp["ln_2"])
            y = jax.nn.gelu(vis.dense(lp["mlp"]["fc1"], y), approximate=True)
            return x + vis.dense(lp["mlp"]["fc2"], y), None

        layers = params["encoder"]["layers"]
        if isinstance(layers, list):
            for lp in layers:
                x, _ = block(x, lp)
        else:
            x, _ = jax.lax.scan(block, x, layers, unroll=bool(var.unroll))
        x = vis.layer_norm(x, params["encoder"]["encoder_norm"])
        return vis.dense(params["head"], x)

    return encode


def make_euler(var: Variant):
    def euler_integrate(velocity_fn, x1, cfg):
        k = cfg.num_denoise_steps
        dt = -1.0 / k
        cmask = fmodel._channel_mask(cfg)
        b = x1.shape[0]
        x = x1
        for i in range(k):  # static unroll
            t = jnp.full((b,), 1.0 + i * dt, jnp.float32)
            x = (x + dt * velocity_fn(x, t)) * cmask
        return x

    return euler_integrate


ORIG = {"forward": tfm.forward, "encode": vis.encode, "euler": fmodel.euler_integrate}


@contextlib.contextmanager
def patched(var: Variant):
    """Model functions replaced for ``var`` while tracing (jit traces at the first call / at ``.lower``)."""
    if var.name.startswith("base"):
        yield
        return
    tfm.forward = make_forward(var)
    vis.encode = make_encode(var)
    if var.unroll:
        fmodel.euler_integrate = make_euler(var)
    try:
        yield
    finally:
        tfm.forward, vis.encode, fmodel.euler_integrate = ORIG["forward"], ORIG["encode"], ORIG["euler"]


def prepare_params(params: dict, cfg, var: Variant) -> dict:
    if var.merge_lora:
        params = merge_lora(params, cfg)
    if var.unstack:
        params = unstack(params, cfg)
    return params


def check_variants(cfg, variants: list[Variant], b: int = 2, tol: float = 2e-2) -> dict[str, float]:
    """Relative error of each variant's (prefill variance, K/V, denoise actions) against the unpatched model."""
    from favla.models import testing

    params = fmodel.init_params(cfg, jax.random.key(0))
    # Non-zero LoRA B so that merging is actually exercised.
    params = jax.tree_util.tree_map_with_path(
        lambda p, x: (x + 0.05 * jax.random.normal(jax.random.key(3), x.shape, x.dtype))
        if lora_mod.is_lora_path(p) else x, params)
    obs = testing.make_obs(cfg, b)
    noise = fmodel.make_noise(cfg, jax.random.key(1), b)
    ref_c = fmodel.prefill(params, cfg, obs)
    ref_a = fmodel.denoise(params, cfg, ref_c, obs, noise)
    errs = {}
    for var in variants:
        p = prepare_params(params, cfg, var)
        with patched(var):
            c = jax.jit(fmodel.prefill, static_argnums=1)(p, cfg, obs)
            a = jax.jit(fmodel.denoise, static_argnums=1)(p, cfg, c, obs, noise)
        e = float(jnp.linalg.norm(a - ref_a) / jnp.linalg.norm(ref_a))
        ek = float(jnp.linalg.norm((c.k - ref_c.k).astype(jnp.float32)) / jnp.linalg.norm(ref_c.k.astype(jnp.float32)))
        errs[var.name] = max(e, ek)
        if ref_c.variance is not None:
            errs[var.name] = max(errs[var.name], float(jnp.max(jnp.abs(c.variance - ref_c.variance))))
        assert errs[var.name] < tol, (var.name, errs[var.name])
    return errs


VARIANTS = [
    Variant("base"),
    Variant("unroll", unroll=True),
    Variant("unroll_unstack", unroll=True, unstack=True),
    Variant("unroll_unstack_merge", unroll=True, unstack=True, merge_lora=True),
    Variant("all_cudnn", unroll=True, unstack=True, merge_lora=True, attn="cudnn"),
]
