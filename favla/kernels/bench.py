"""Kernel sweep (not a test): the ``denoise`` Pallas kernels alone, against XLA's ops, at a config's real shapes.

    python -m favla.kernels.bench --config favla_full --dtype bfloat16
    python -m favla.kernels.bench --config favla_full --dtype bfloat16 --attention 64:3:4:2 32:6:8:2 --adapter 64:128:4:2

Why: a ``denoise`` compile at full size takes ~40 s on an H100 host, one kernel compiles in about a second. So the
kernels' block sizes, key splits and Triton warps/stages are chosen here, in one short device call, and only the
winners go through ``favla.bench.model``. Why (experiments/results/gpu_full.md): both kernels lost to
XLA's ops end to end, the attention kernel at 11.9 us and the adapter kernel at 10.7 us per layer-step.

Each variant runs ``--repeat`` times back to back in one jitted program (the output of one call is the next call's
input, as consecutive layer-steps are), so the time per call includes the launch gaps a ``denoise`` layer-step sees
inside XLA's command buffers; it is the wall time of the program over ``--repeat``, median over ``--runs``.

- attention: the action tokens' attention over one layer's slice of the stacked KV cache plus the new tokens'
  keys (:mod:`favla.kernels.cached_attention`) against XLA's concatenation + :func:`transformer.attention`;
  configs ``BLOCK_K:SPLITS:WARPS:STAGES[:HEADS]`` (splits are rounded down to a divisor of the key blocks; HEADS
  query heads of one kv group per program).
- adapter: the force adapter's residual update (:mod:`favla.kernels.adapter_kernel`) against XLA's
  ``x + adapter_apply_precomputed``; configs ``BLOCK_D:CHUNK:WARPS:STAGES``.

- products: each of the action expert's four weight products (:mod:`favla.kernels.expert_kernels`) alone, over
  ``depth`` distinct weights, against XLA's ops; configs ``KIND=BM:BN:BK:SPLIT:WARPS:STAGES``.
- layer: the four products of every layer in a row (the attention replaced by the queries, no adapter), configs
  ``QKV/OUT/GATE/DOWN`` tiles.
- persistent: the same four products over every layer (no norms, no RoPE) as one persistent kernel with grid-wide
  barriers (:mod:`favla.kernels.persistent`) against XLA's ops; configs ``BN:BK:WARPS:STAGES:PROGRAMS[:MODE]``. Each
  config's barrier counters are checked first (arrivals and timeouts); one whose barrier failed is not timed.
- step: one later Euler step of the action expert, every layer with norms, RoPE, the attention over the cached
  keys and the force adapter, as :mod:`favla.kernels.expert_step`'s persistent kernel against the layers in XLA's
  ops (:mod:`favla.kernels.step_kernel`); configs ``BN:BK:ABK:SPLITS:WARPS:STAGES:PROGRAMS[:SPLITK[:NK[:QBN]]]``, counters
  checked as for persistent; times per Euler step. ``--step-skip attn+merge ...`` also times each config with those
  phases' tiles left out (barriers kept): a phase's cost by difference (those rows' outputs are meaningless).

    python -m favla.kernels.bench --kernels products layer --profile --check-interpreter

``--profile`` adds each variant's GPU busy time per layer (what the products' best tiles are picked by: their wall
time is mostly host dispatch), ``--check-interpreter`` each product kernel's difference from itself in Pallas'
interpreter on the same device (a Triton-only error shows there). A product that wins here
need not win in ``denoise``: time the winners with ``favla.bench.model --profile``.

Every variant records its output's max |diff| from XLA's. Prints a table and writes JSON (atomic) and Markdown.
Off CUDA the kernels run in Pallas' interpreter: numbers there check the command, not the speed.
"""

from __future__ import annotations

import argparse
import datetime
import json
import pathlib
import sys
import time
import types
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from favla.bench import REPO, git_commit
from favla.kernels import persistent
from favla.kernels import step_kernel
from favla.bench.model import time_fn
from favla.io import write_text_atomic
from favla.kernels import adapter_kernel, cached_attention, expert_kernels, expert_step
from favla.models import config as mcfg
from favla.models import force as force_mod
from favla.models import model
from favla.models import transformer as tfm
from favla.models.testing import make_obs

DEFAULT_ATTENTION = ("64:1:4:2", "64:3:4:2", "64:9:4:2", "64:3:8:2", "64:9:8:2", "32:6:4:2", "32:18:4:2",
                     "32:9:8:2", "64:3:4:3", "16:18:4:2", "64:9:4:2:2", "64:9:8:2:4", "32:18:8:2:2", "64:3:8:2:8")
DEFAULT_PERSISTENT = ("16:128:4:3:0", "16:128:4:3:0:no_barrier", "16:128:4:3:0:barriers",
                      "16:128:4:3:0:barriers_atomic", "16:128:4:3:0:full_atomic", "32:128:4:3:0", "16:256:4:3:0",
                      "16:64:4:4:0", "16:128:8:3:0", "16:128:4:5:0", "32:64:4:4:0")
DEFAULT_STEP = ("16:128:32:16:4:3:0", "16:128:32:16:4:3:0:1:0", "16:128:32:16:4:3:0:2", "16:128:32:16:4:3:0:4",
                "16:128:32:16:4:3:66", "16:128:32:8:4:3:0", "16:128:32:1:4:3:0", "16:256:32:16:4:3:0",
                "16:64:32:16:4:4:0", "32:128:32:16:4:3:0:4", "16:128:32:16:8:3:0", "16:128:64:8:4:3:0",
                "16:128:32:16:4:5:0")
DEFAULT_ADAPTER = ("128:128:4:2", "64:128:4:2", "32:128:4:2", "64:256:4:2", "64:64:4:2", "64:128:8:2",
                   "32:128:2:2", "128:256:8:2")


def _config(value: str, what: str) -> tuple[int, ...]:
    """``A:B:WARPS:STAGES`` (attention: an optional fifth field, query heads per program, default 1)."""
    parts = value.split(":")
    n_ok = (4, 5) if what == "attention" else (4,)
    if len(parts) not in n_ok or not all(p.isdigit() and int(p) > 0 for p in parts):
        extra = "[:HEADS]" if what == "attention" else ""
        raise argparse.ArgumentTypeError(f"--{what}: {value!r}; expected positive integers A:B:WARPS:STAGES{extra}")
    vals = tuple(int(p) for p in parts)
    return vals + (1,) if what == "attention" and len(vals) == 4 else vals


def _shapes(cfg: mcfg.ModelConfig, b: int) -> dict[str, int]:
    """Batch, action tokens, heads, kv heads, head dim, width, force tokens, depth and the prefix cache length that
    ``model.prefill`` gives this config (from shapes alone: nothing is computed)."""
    params = jax.eval_shape(lambda k: model.init_params(cfg, k), jax.random.key(0))
    obs = jax.eval_shape(lambda: make_obs(cfg, b))
    cache = jax.eval_shape(lambda p, o: model.prefill(p, cfg, o), params, obs)
    (cache_len,) = {x.shape[2] for x in jax.tree.leaves(cache) if x.ndim == 5}  # [depth, b, s, kv, h]
    e = cfg.expert
    return {"b": b, "t": cfg.action_horizon, "n": e.num_heads, "kv": e.num_kv_heads, "h": e.head_dim,
            "d": e.width, "force_tokens": cfg.force.num_tokens, "depth": e.depth, "cache_len": cache_len}


def _time(fn: Callable[..., Any], args: tuple, runs: int, profile: bool = False
          ) -> tuple[float, float, dict[str, Any] | None]:
    """(median wall ms over ``runs`` calls after one warm call, compile s, and with ``profile`` the GPU kernels of
    two calls: ``{"busy_us": per call, "top": [(kernel, us per call), ...]}``)."""
    t0 = time.perf_counter()
    compiled = jax.jit(fn).lower(*args).compile()
    compile_s = time.perf_counter() - t0
    ms = time_fn(lambda: compiled(*args), runs, warmup=1)["median_ms"]
    if not profile:
        return ms, compile_s, None
    from favla.bench.profile import profile_calls

    prof = profile_calls(lambda: compiled(*args), "kernels", calls=2, top=6)
    gpu = next((v for k, v in prof.items() if "GPU" in k and isinstance(v, dict)), None)
    if gpu is None:
        return ms, compile_s, None
    return ms, compile_s, {"busy_us": gpu["total_us"] / 2, "top": [(r["name"][:60], r["us"] / 2) for r in gpu["top"]]}


def _chain(step: Callable[[jax.Array, dict], jax.Array], repeat: int) -> Callable[[jax.Array, dict], jax.Array]:
    """``step`` applied ``repeat`` times, each call's output the next one's input (unrolled: one program). The
    other operands are arguments, not closed-over constants, so XLA cannot fold work on them at compile time."""

    def run(x, args):
        for _ in range(repeat):
            x = step(x, args)
        return x

    return run


def attention_inputs(s: dict[str, int], dtype, seed: int = 0) -> dict[str, jax.Array]:
    """Random q / new-token K, V / stacked cache at ``s``'s shapes; the last 3% of cache keys are padding."""
    ks = jax.random.split(jax.random.key(seed), 5)
    b, t, n, kv, h, depth, cl = (s[k] for k in ("b", "t", "n", "kv", "h", "depth", "cache_len"))
    q = (jax.random.normal(ks[0], (b, t, n, h)) * h ** -0.5).astype(dtype)
    k_new = jax.random.normal(ks[1], (b, t, kv, h)).astype(dtype)
    v_new = jax.random.normal(ks[2], (b, t, kv, h)).astype(dtype)
    k_cache = jax.random.normal(ks[3], (depth, b, cl, kv, h)).astype(dtype)
    v_cache = jax.random.normal(ks[4], (depth, b, cl, kv, h)).astype(dtype)
    valid = jnp.broadcast_to(jnp.arange(cl) < cl - max(1, cl // 32), (b, cl))
    return {"q": q, "k_new": k_new, "v_new": v_new, "k_cache": k_cache, "v_cache": v_cache, "valid": valid}


def _mask(valid: jax.Array, t: int) -> jax.Array:
    b, cl = valid.shape
    return jnp.concatenate([jnp.broadcast_to(valid[:, None, :], (b, t, cl)), jnp.ones((b, t, t), bool)], axis=2)


def attention_variants(inp: dict[str, jax.Array], configs, layer: int, interpret: bool | None):
    """name -> (step(q, args) -> out, config dict, args): XLA's path and one kernel per config."""
    t = inp["q"].shape[1]

    def xla(q, a):
        k = jnp.concatenate([a["k_cache"][layer], a["k_new"]], axis=1)
        v = jnp.concatenate([a["v_cache"][layer], a["v_new"]], axis=1)
        return tfm.attention(q, k, v, _mask(a["valid"], t))

    out = {"xla": (xla, {}, {k: inp[k] for k in ("k_new", "v_new", "k_cache", "v_cache", "valid")})}
    g = inp["q"].shape[2] // inp["k_new"].shape[2]
    for bk, splits, warps, stages, heads in configs:
        if g % heads:
            continue
        kc, vc, valid = cached_attention.pad_cache(inp["k_cache"], inp["v_cache"], inp["valid"], bk)
        mask = _mask(valid, t)
        cl = kc.shape[2]
        if not cached_attention.supported(t, inp["q"].shape[3], cl, bk):
            continue
        args = {"k_new": inp["k_new"], "v_new": inp["v_new"], "k_cache": kc, "v_cache": vc,
                "bias_cache": cached_attention.mask_to_bias(mask[..., :cl]),
                "bias_new": cached_attention.mask_to_bias(mask[..., cl:])}
        eff = cached_attention._splits(cl // bk, splits)

        def kern(q, a, bk=bk, eff=eff, warps=warps, stages=stages, heads=heads):
            return cached_attention.cached_attention(q, a["k_new"], a["v_new"], a["k_cache"], a["v_cache"],
                                                     a["bias_cache"], a["bias_new"], layer=layer, block_k=bk,
                                                     num_splits=eff, heads_per_program=heads, num_warps=warps,
                                                     num_stages=stages, interpret=interpret)

        name = f"pallas bk{bk} s{eff} w{warps} st{stages}" + (f" hp{heads}" if heads > 1 else "")
        out.setdefault(name, (kern, {"block_k": bk, "splits": eff, "num_warps": warps, "num_stages": stages,
                                     "heads_per_program": heads}, args))
    return out


def adapter_inputs(s: dict[str, int], dtype, seed: int = 0) -> dict[str, jax.Array]:
    """Random action-token activations, query-norm scale and folded ``qk`` / ``vo`` at ``s``'s shapes."""
    ks = jax.random.split(jax.random.key(seed), 4)
    b, t, d, m = s["b"], s["t"], s["d"], s["n"] * s["force_tokens"]
    return {"x": jax.random.normal(ks[0], (b, t, d)).astype(dtype),
            "scale": (0.1 * jax.random.normal(ks[1], (d,))).astype(dtype),
            "qk": (jax.random.normal(ks[2], (b, d, m)) * d ** -0.5).astype(dtype),
            "vo": (0.02 * jax.random.normal(ks[3], (b, m, d))).astype(dtype)}


def adapter_variants(inp: dict[str, jax.Array], configs, num_heads: int, interpret: bool | None):
    """name -> (step(x, args) -> x + update, config dict, args): XLA's path and one kernel per config."""
    e = types.SimpleNamespace(num_heads=num_heads)  # the one expert-config field adapter_apply_precomputed reads
    args = {k: inp[k] for k in ("scale", "qk", "vo")}

    def xla(x, a):
        return x + force_mod.adapter_apply_precomputed({"query_norm": {"scale": a["scale"]}},
                                                       {"qk": a["qk"], "vo": a["vo"]}, e, x)

    out = {"xla": (xla, {}, args)}
    b, t, d = inp["x"].shape
    m = inp["qk"].shape[2]
    for bd, chunk, warps, stages in configs:
        if not adapter_kernel.supported(t, d, num_heads, m // num_heads, bd, chunk):
            continue

        def kern(x, a, bd=bd, chunk=chunk, warps=warps, stages=stages):
            return adapter_kernel.adapter_residual(x, a["scale"], a["qk"], a["vo"], num_heads=num_heads,
                                                   block_d=bd, chunk=chunk, num_warps=warps, num_stages=stages,
                                                   interpret=interpret)

        out[f"pallas bd{bd} c{chunk} w{warps} st{stages}"] = (kern, {"block_d": bd, "chunk": chunk,
                                                                    "num_warps": warps, "num_stages": stages}, args)
    return out


def layer_inputs(s: dict[str, int], cfg: mcfg.ModelConfig, dtype, seed: int = 0) -> dict[str, Any]:
    """Random action-token activations, RoPE positions and ``depth`` distinct fused layers (``fuse_layer``'s
    layout): distinct, so that each layer's weights stream from HBM as in ``denoise`` (one layer, 33 MB at full
    size, would sit in an H100's 50 MB L2)."""
    e = cfg.expert
    ks = jax.random.split(jax.random.key(seed), 2 + e.depth)
    b, t, d, h = s["b"], s["t"], s["d"], s["h"]
    nh = (e.num_heads + 2 * e.num_kv_heads) * h

    def w(k, shape):
        return (jax.random.normal(k, shape) * shape[0] ** -0.5).astype(dtype)

    layers = []
    for k in ks[2:]:
        k1, k2, k3, k4, k5 = jax.random.split(k, 5)
        layers.append({"pre_attention_norm": {"scale": (0.1 * jax.random.normal(k5, (d,))).astype(dtype)},
                       "attn": {"qkv": {"w": w(k1, (d, nh))}, "out": {"w": w(k2, (e.num_heads * h, d))}},
                       "pre_ffw_norm": {"scale": jnp.zeros((d,), dtype)},
                       "mlp": {"gate_up": {"w": w(k3, (d, 2 * e.mlp_dim))}, "linear": {"w": w(k4, (e.mlp_dim, d))}}})
    positions = jnp.broadcast_to(s["cache_len"] + jnp.arange(t, dtype=jnp.int32), (b, t))
    return {"x": jax.random.normal(ks[0], (b, t, d)).astype(dtype), "positions": positions, "layers": layers}


def layer_variants(inp: dict[str, Any], cfg: mcfg.ModelConfig, configs, interpret: bool | None):
    """name -> (run(x, args) -> x after every layer, config dict, args): the expert's four weight products per layer
    (the attention output replaced by the RoPE'd queries, no adapter) as XLA's ops, and as
    :mod:`favla.kernels.expert_kernels` at each config (a ``{kind: Tile}``)."""
    e = cfg.expert
    n, kv, h = e.num_heads, e.num_kv_heads, e.head_dim

    def xla(x, a):
        for lp in a["layers"]:
            q, _, _ = tfm._qkv(lp["attn"], tfm.rms_norm(x, lp["pre_attention_norm"]["scale"]), e, 1.0)
            q = tfm.apply_rope(q, a["positions"]) * jnp.asarray(h**-0.5, x.dtype)
            x = x + tfm._attn_out(lp["attn"], q, 1.0)
            x = x + tfm.mlp(lp["mlp"], tfm.rms_norm(x, lp["pre_ffw_norm"]["scale"]), 1.0)
        return x

    args = {"positions": inp["positions"], "layers": inp["layers"]}
    out = {"xla": (xla, {}, args)}
    b, t, d = inp["x"].shape
    for tiles in configs:
        if not expert_kernels.layer_supported(b * t, e, tiles):
            continue

        def kern(x, a, tiles=tiles):
            r = tfm.rope_radians(a["positions"], h).reshape(-1, h // 2)
            cos, sin = jnp.cos(r), jnp.sin(r)
            for lp in a["layers"]:
                qkv = expert_kernels.qkv_rope(tfm.rms_norm(x, lp["pre_attention_norm"]["scale"]),
                                              lp["attn"]["qkv"]["w"], cos, sin, num_heads=n, num_kv_heads=kv,
                                              tile=tiles["qkv"], interpret=interpret)
                x = expert_kernels.matmul_residual(qkv[:, :, :n].reshape(b, t, -1), lp["attn"]["out"]["w"], x,
                                                   tile=tiles["out"], interpret=interpret)
                hid = expert_kernels.geglu(tfm.rms_norm(x, lp["pre_ffw_norm"]["scale"]), lp["mlp"]["gate_up"]["w"],
                                           tile=tiles["gate"], interpret=interpret)
                x = expert_kernels.matmul_residual(hid, lp["mlp"]["linear"]["w"], x, tile=tiles["down"],
                                                   interpret=interpret)
            return x

        name = "pallas " + " ".join(f"{k}={tiles[k]}" for k in expert_kernels.KINDS)
        out.setdefault(name, (kern, {f"{k}_tile": str(tiles[k]) for k in expert_kernels.KINDS}, args))
    return out


def default_layer_configs() -> list[dict[str, Any]]:
    """``expert_kernels.DEFAULT_TILES``, then each product's tile varied alone around it."""
    base = dict(expert_kernels.DEFAULT_TILES)
    T = expert_kernels.Tile.parse
    alts = {"qkv": ("32:16:128:1:4:3", "32:64:128:1:4:3", "32:32:64:1:4:4", "32:32:256:1:4:3", "32:32:128:1:8:3",
                    "32:16:256:1:4:4"),
            "out": ("32:32:128:1:4:3", "32:16:128:2:4:3", "32:32:128:4:4:3", "32:64:128:4:4:3", "32:16:128:4:4:3",
                    "32:32:256:2:4:3"),
            "gate": ("32:16:128:1:4:3", "32:64:128:1:4:3", "32:32:64:1:4:4", "32:32:256:1:4:3", "32:16:256:1:4:4",
                     "32:32:128:1:8:3"),
            "down": ("32:32:128:2:4:3", "32:16:128:4:4:3", "32:32:128:8:4:3", "32:64:128:8:4:3", "32:16:256:8:4:3",
                     "32:32:256:4:4:3")}
    out = [base]
    for kind, specs in alts.items():
        out += [{**base, kind: T(v)} for v in specs]
    return out


def _layer_config(value: str) -> dict[str, Any]:
    """``QKV/OUT/GATE/DOWN`` tiles (each ``BM:BN:BK:SPLIT:WARPS:STAGES``, empty = the default)."""
    parts = value.split("/")
    if len(parts) != len(expert_kernels.KINDS):
        raise argparse.ArgumentTypeError(f"--layer: {value!r}; expected four tiles QKV/OUT/GATE/DOWN")
    if "xla" in parts:
        raise argparse.ArgumentTypeError(f"--layer: {value!r}; every product needs a tile here (XLA's whole layer is "
                                         "the sweep's reference row)")
    try:
        return {k: expert_kernels.Tile.parse(p) if p else expert_kernels.DEFAULT_TILES[k]
                for k, p in zip(expert_kernels.KINDS, parts)}
    except ValueError as e:
        raise argparse.ArgumentTypeError(f"--layer: {e}") from e


def products_inputs(s: dict[str, int], cfg: mcfg.ModelConfig, dtype, seed: int = 0) -> dict[str, Any]:
    """Per product (``expert_kernels.KINDS``): its input rows, residual and ``depth`` distinct weights (as
    ``layer_inputs``: each call streams its weight from HBM), plus the RoPE tables and the norm gain."""
    e = cfg.expert
    b, t, d, h = s["b"], s["t"], s["d"], s["h"]
    dims = expert_kernels.product_shapes(e)
    ks = iter(jax.random.split(jax.random.key(seed), 4 * (e.depth + 2) + 2))
    out: dict[str, Any] = {"dims": dims}
    for kind, (k, n) in dims.items():
        out[kind] = {"x": jax.random.normal(next(ks), (b, t, k)).astype(dtype),
                     "w": [(jax.random.normal(next(ks), (k, n)) * k ** -0.5).astype(dtype) for _ in range(e.depth)]}
    out["residual"] = jax.random.normal(next(ks), (b, t, d)).astype(dtype)
    out["scale"] = (0.1 * jax.random.normal(next(ks), (d,))).astype(dtype)
    positions = jnp.broadcast_to(s["cache_len"] + jnp.arange(t, dtype=jnp.int32), (b, t))
    r = tfm.rope_radians(positions, h)
    out["positions"], out["cos"], out["sin"] = positions, jnp.cos(r).reshape(b * t, -1), jnp.sin(r).reshape(b * t, -1)
    return out


def _xla_product(kind: str, cfg: mcfg.ModelConfig):
    """XLA's ops for one product, as ``transformer.forward``'s layer runs them (fused layout)."""
    e = cfg.expert
    n, kv, h = e.num_heads, e.num_kv_heads, e.head_dim

    def run(x, w, a):
        if kind == "qkv":
            q, k, v = tfm._qkv({"qkv": {"w": w}}, tfm.rms_norm(x, a["scale"]), e, 1.0)
            q = tfm.apply_rope(q, a["positions"]) * jnp.asarray(h**-0.5, x.dtype)
            return jnp.concatenate([q, tfm.apply_rope(k, a["positions"]), v], axis=2)
        if kind == "gate":
            return tfm._geglu({"gate_up": {"w": w}}, tfm.rms_norm(x, a["scale"]))
        return a["residual"] + x @ w

    return run


def products_variants(inp: dict[str, Any], cfg: mcfg.ModelConfig, configs, interpret: bool | None):
    """kind -> {name -> (run(x, args) -> every layer's output, config dict, args)}: each product over the ``depth``
    distinct weights, as XLA's ops and as its kernel at each ``(kind, Tile)`` of ``configs``."""
    e = cfg.expert
    out: dict[str, dict] = {}
    for kind in expert_kernels.KINDS:
        args = {k: inp[k] for k in ("residual", "scale", "positions", "cos", "sin")} | {"w": inp[kind]["w"]}
        ref = _xla_product(kind, cfg)
        variants = {"xla": (lambda x, a, ref=ref: tuple(ref(x, w, a) for w in a["w"]), {}, args)}
        b, t, k = inp[kind]["x"].shape
        for ck, tile in configs:
            if ck != kind or not expert_kernels.supported(kind, b * t, *inp["dims"][kind], tile, e.head_dim):
                continue

            def kern(x, a, kind=kind, tile=tile):
                kw = {"tile": tile, "interpret": interpret}
                if kind == "qkv":  # the norm as the layer runs it: XLA's, once, before the products
                    h = tfm.rms_norm(x, a["scale"])
                    return tuple(expert_kernels.qkv_rope(h, w, a["cos"], a["sin"], num_heads=e.num_heads,
                                                         num_kv_heads=e.num_kv_heads, **kw) for w in a["w"])
                if kind == "gate":
                    h = tfm.rms_norm(x, a["scale"])
                    return tuple(expert_kernels.geglu(h, w, **kw) for w in a["w"])
                return tuple(expert_kernels.matmul_residual(x, w, a["residual"], **kw) for w in a["w"])

            variants.setdefault(f"pallas {tile}", (kern, {"tile": str(tile)}, args))
        out[kind] = variants
    return out


DEFAULT_PRODUCTS = (
    "qkv=32:32:128:1:4:3", "qkv=32:16:64:1:4:4", "qkv=32:16:128:1:4:4", "qkv=32:32:64:1:4:6", "qkv=32:64:64:1:4:4",
    "out=32:16:64:4:4:6", "out=32:16:128:4:4:4", "out=32:32:64:8:4:4", "out=32:32:128:2:4:3",
    "gate=32:32:128:1:4:3", "gate=32:16:64:1:4:4", "gate=32:16:128:1:4:4", "gate=32:32:64:1:4:6",
    "gate=32:64:64:1:4:4", "gate=32:64:128:1:8:3",
    "down=32:32:64:8:4:4", "down=32:32:128:8:4:4", "down=32:32:64:8:4:6", "down=32:32:128:4:4:3")


def _product_config(value: str) -> tuple[str, Any]:
    """``KIND=BM:BN:BK:SPLIT:WARPS:STAGES`` -> (kind, Tile)."""
    kind, eq, spec = value.partition("=")
    if kind not in expert_kernels.KINDS or not eq:
        raise argparse.ArgumentTypeError(f"--products: {value!r}; expected KIND=BM:BN:BK:SPLIT:WARPS:STAGES with KIND "
                                         f"one of {expert_kernels.KINDS}")
    try:
        return kind, expert_kernels.Tile.parse(spec)
    except ValueError as e:
        raise argparse.ArgumentTypeError(f"--products: {e}") from e


def _persistent_config(value: str) -> persistent.PersistentConfig:
    try:
        return persistent.PersistentConfig.parse(value)
    except ValueError as e:
        raise argparse.ArgumentTypeError(f"--persistent: {e}") from e


def counted_sweep(kind: str, configs, check: Callable, variants: Callable, x0: jax.Array, *, runs: int,
                  per: int, profile: bool) -> list[dict[str, Any]]:
    """A persistent kernel at each config against XLA's ops: each config's barrier counters are read first
    (``check(config)`` -> arrivals / timeouts / expected arrivals); a config with a timeout or a wrong arrival count
    is recorded with its counts, not timed (a failed barrier spins to its cap at every wait). ``variants(ok
    configs)``: ``sweep``'s variants."""
    rows, ok = [], []
    for c in configs:
        try:
            cnt = check(c)
        except Exception as err:  # Triton rejects the config (shared memory, registers): report it, go on
            cnt = {"error": f"{type(err).__name__}: {str(err)[:300]}"}
        if "error" in cnt or cnt["timeouts"] or cnt["arrivals"] != cnt["expected_arrivals"]:
            rows.append({"kernel": kind, "variant": f"{kind} {c}", kind: str(c),
                         "error": cnt.get("error", f"barrier failed: {cnt}"), "counters": cnt})
            print(f"{kind} {c} FAILED {rows[-1]['error']}", flush=True)
            continue
        ok.append((c, cnt))
    timed = sweep(kind, variants([c for c, _ in ok]), x0, repeat=1, runs=runs, per=per, profile=profile)
    counts = {f"{kind} {c}": cnt for c, cnt in ok}
    for r in timed:
        if r["variant"] in counts:
            r["counters"] = counts[r["variant"]]
    return timed + rows


def persistent_sweep(s: dict[str, int], cfg: mcfg.ModelConfig, dtype, configs, *, runs: int, profile: bool,
                     interpret: bool | None) -> list[dict[str, Any]]:
    """The persistent chain at each config against XLA's chain (times per layer)."""
    e = cfg.expert
    dims = expert_kernels.product_shapes(e)
    ci = persistent.chain_inputs(s["b"] * s["t"], e.width, dims["qkv"][1], dims["out"][0], dims["down"][0], e.depth,
                                 dtype)
    return counted_sweep("persistent", configs, lambda c: persistent.check_counters(ci, c, interpret),
                         lambda ok: persistent.chain_variants(ci, ok, interpret), ci["x"], runs=runs, per=e.depth,
                         profile=profile)


def step_sweep(s: dict[str, int], cfg: mcfg.ModelConfig, dtype, configs, *, runs: int, profile: bool,
               interpret: bool | None, skips=()) -> list[dict[str, Any]]:
    """The whole later Euler step (every expert layer) as the persistent kernel at each config against the
    layers in XLA's ops (times per Euler step); ``skips``: phase sets timed left out of each config."""
    si = step_kernel.step_inputs(s, cfg, dtype, configs)
    rows = counted_sweep("step", configs, lambda c: step_kernel.check_counters(si, cfg, c, interpret),
                         lambda ok: step_kernel.step_variants(si, cfg, ok, interpret, skips), si["x"], runs=runs, per=1,
                         profile=profile)
    # the rate each variant streams the step's weights at (GPU busy time where profiled), against the card's HBM
    # bandwidth: the floor of a weight-bound step is weight_bytes / bandwidth
    weight_bytes = sum(w.size * w.dtype.itemsize for w in jax.tree.leaves(next(iter(si["stacked"].values()))))
    for r in rows:
        r["weight_bytes"] = weight_bytes
        if "us_per_call" in r:
            r["weights_tb_s"] = weight_bytes / (r.get("busy_us_per_call", r["us_per_call"]) * 1e-6) / 1e12
    return rows


def _step_skip(value: str) -> tuple[str, ...]:
    try:
        return expert_step.check_skip([n for n in value.split("+") if n])
    except ValueError as e:
        raise argparse.ArgumentTypeError(f"--step-skip {value!r} (phases joined by '+'): {e}") from e


def _step_config(value: str) -> expert_step.StepKernel:
    try:
        return expert_step.StepKernel.parse(value)
    except ValueError as e:
        raise argparse.ArgumentTypeError(f"--step: {e}") from e


def sweep(kind: str, variants: dict, x0: jax.Array, *, repeat: int, runs: int, per: int = 1, profile: bool = False,
          interpreted: dict | None = None) -> list[dict[str, Any]]:
    """Time each variant (``repeat`` chained calls per program) and compare one call's output with XLA's; ``per``:
    the layers one call runs (times are per layer). ``profile``: also the GPU busy time per layer (no host
    dispatch). ``interpreted``: the same variants with the kernels in Pallas' interpreter, whose outputs each
    kernel's is compared with (on a GPU: a Triton lowering that computes something else shows here)."""
    step, _, args = variants["xla"]
    ref = np.asarray(jax.jit(step)(x0, args), np.float32)
    ref_max = float(np.max(np.abs(ref)))  # the scale the differences compare with
    rows = []
    for name, (step, conf, args) in variants.items():
        row: dict[str, Any] = {"kernel": kind, "variant": name, **conf, "xla_abs_max": ref_max}
        try:
            got = np.asarray(jax.jit(step)(x0, args), np.float32)
            row["max_abs_diff_vs_xla"] = float(np.max(np.abs(got - ref)))
            if interpreted is not None and name != "xla" and name in interpreted:
                istep, _, iargs = interpreted[name]
                row["max_abs_diff_vs_interpreter"] = float(np.max(np.abs(
                    got - np.asarray(jax.jit(istep)(x0, iargs), np.float32))))
            ms, cs, prof = _time(_chain(step, repeat), (x0, args), runs, profile)
            if prof is not None:
                row["busy_us_per_call"] = prof["busy_us"] / (repeat * per)
                row["top_kernels_us"] = prof["top"]
        except Exception as e:  # a config Triton rejects (registers, shared memory): report it, go on
            row["error"] = f"{type(e).__name__}: {str(e)[:300]}"
            print(f"{kind:>9s} {name:<28s} FAILED {row['error']}", flush=True)
            rows.append(row)
            continue
        row.update(us_per_call=ms * 1e3 / (repeat * per), compile_s=cs, repeat=repeat, runs=runs)
        rows.append(row)
        extra = f"   busy {row['busy_us_per_call']:.2f} us" if "busy_us_per_call" in row else ""
        if "max_abs_diff_vs_interpreter" in row:
            extra += f"   vs interpreter {row['max_abs_diff_vs_interpreter']:.3g}"
        print(f"{kind:>9s} {name:<28s} {row['us_per_call']:9.2f} us/call   max|diff| vs xla "
              f"{row['max_abs_diff_vs_xla']:.3g}   compile {cs:.1f} s{extra}", flush=True)
    return rows


_OVERRIDES = {"attention": {"block_k": "suffix_attention_block_k", "splits": "suffix_attention_splits",
                             "num_warps": "suffix_attention_warps", "heads_per_program": "suffix_attention_heads"},
              "adapter": {"block_d": "adapter_block_d", "num_warps": "adapter_warps"},
              "layer": {f"{k}_tile": f"expert_{k}_tile" for k in expert_kernels.KINDS}}


def best_overrides(records: list[dict[str, Any]], tol: float = 0.05) -> dict[str, Any]:
    """Per kernel, the fastest config whose output agrees with XLA's (max |diff| <= ``tol``) and that beats XLA,
    as ``ModelConfig`` overrides (``key=value`` strings for ``favla.bench.model --model-overrides``); ``None`` where
    XLA's ops stay fastest."""
    out: dict[str, Any] = {}
    for kind, fields in _OVERRIDES.items():
        rows = [r for r in records if r["kernel"] == kind and "us_per_call" in r]
        xla = next((r["us_per_call"] for r in rows if r["variant"] == "xla"), None)
        ok = [r for r in rows if r["variant"] != "xla" and r["max_abs_diff_vs_xla"] <= tol]
        top = min(ok, key=lambda r: r["us_per_call"], default=None)
        if top is None or xla is None or top["us_per_call"] >= xla:
            out[kind] = None
            continue
        out[kind] = {"variant": top["variant"], "us_per_call": top["us_per_call"], "xla_us_per_call": xla,
                     "model_overrides": [f"{fields[k]}={top[k]}" for k in fields]}
    att = f"pallas:{out['attention']['model_overrides'][1].split('=')[1]}" if out.get("attention") else "xla"
    # favla.bench.model's --suffix-attention / --variants spelling of the winners
    out["denoise_variant"] = att + ("+adapter" if out.get("adapter") else "")
    if out.get("layer"):  # the expert kernels are a ModelConfig field, not a --suffix-attention spelling
        out["layer"]["model_overrides"].insert(0, "expert_matmul=pallas")
    prods = {}
    for kind in expert_kernels.KINDS:
        # each product's fastest tile (GPU busy time where profiled) whose output is within 2% of XLA's scale, if
        # it beats XLA's ops; else "xla" (that product stays XLA's)
        rows = [r for r in records if r["kernel"] == kind and "us_per_call" in r]
        if not rows:
            continue
        t = lambda r: r.get("busy_us_per_call", r["us_per_call"])  # noqa: E731
        xla = next((t(r) for r in rows if r["variant"] == "xla"), None)
        ok = [r for r in rows if r["variant"] != "xla"
              and r["max_abs_diff_vs_xla"] <= 0.02 * max(r.get("xla_abs_max", 0.0), 1.0)]
        top = min(ok, key=t, default=None)
        won = top is not None and (xla is None or t(top) < xla)
        prods[kind] = {"tile": top["tile"] if won else "xla", "us_per_call": t(top) if won else xla,
                       "xla_us_per_call": xla}
    steps = [r for r in records if r["kernel"] == "step" and "us_per_call" in r]
    if steps:  # the whole-step kernel: the fastest config within 2% of XLA's scale, if it beats XLA's layers
        t = lambda r: r.get("busy_us_per_call", r["us_per_call"])  # noqa: E731
        xla = next((t(r) for r in steps if r["variant"] == "xla"), None)
        ok = [r for r in steps if r["variant"] != "xla" and not r.get("skip")
              and r["max_abs_diff_vs_xla"] <= 0.02 * max(r.get("xla_abs_max", 0.0), 1.0)]
        top = min(ok, key=t, default=None)
        out["step"] = None if top is None or (xla is not None and t(top) >= xla) else {
            "variant": top["variant"], "us_per_call": t(top), "xla_us_per_call": xla,
            "model_overrides": ["expert_step=pallas", f"expert_step_kernel={top['step']}"]}
    if prods and any(v["tile"] != "xla" for v in prods.values()):
        out["products"] = prods
        out["products_model_overrides"] = ["expert_matmul=pallas"] + [f"expert_{k}_tile={v['tile']}"
                                                                       for k, v in prods.items()]
    return out


def markdown(records: list[dict[str, Any]], meta: dict[str, Any]) -> str:
    lines = [f"# Kernel sweep (`python -m favla.kernels.bench`), {meta['device']}, commit `{meta['commit']}`, "
             f"{meta['date']}", "", f"Command: `{meta['command']}`. Shapes: {json.dumps(meta['shapes'])}. "
             f"Time per call = wall of {meta['repeat']} chained calls in one program / {meta['repeat']} (products and "
             f"layer: of one program over every layer's distinct weights / depth), median of {meta['runs']} runs. "
             "The largest |output| of XLA's ops is in the JSON (`xla_abs_max`).", "",
             "| kernel | variant | us / call | vs xla | max abs diff vs xla |",
             "|---|---|---|---|---|"]
    base = {r["kernel"]: r.get("us_per_call") for r in records if r["variant"] == "xla"}
    for r in records:
        if "error" in r:
            lines.append(f"| {r['kernel']} | {r['variant']} | failed: {r['error'][:80]} | | |")
            continue
        ratio = r["us_per_call"] / base[r["kernel"]] if base.get(r["kernel"]) else float("nan")
        lines.append(f"| {r['kernel']} | {r['variant']} | {r['us_per_call']:.2f} | {ratio:.2f}x | "
                     f"{r['max_abs_diff_vs_xla']:.3g} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> dict[str, Any]:
    """Run the sweep; print the table; write ``--out`` (JSON) and its ``.md``."""
    ap = argparse.ArgumentParser(description="denoise kernel sweep against XLA's ops")
    ap.add_argument("--config", default="favla_full")
    ap.add_argument("--dtype", choices=mcfg.DTYPES, default="bfloat16")
    ap.add_argument("--batch-size", type=int, default=1)
    ap.add_argument("--model-overrides", nargs="*", default=(), help="ModelConfig fields as key=value")
    ap.add_argument("--attention", nargs="*", type=lambda v: _config(v, "attention"), default=None,
                    help=f"BLOCK_K:SPLITS:WARPS:STAGES[:HEADS] configs (default {' '.join(DEFAULT_ATTENTION)})")
    ap.add_argument("--adapter", nargs="*", type=lambda v: _config(v, "adapter"), default=None,
                    help=f"BLOCK_D:CHUNK:WARPS:STAGES configs (default {' '.join(DEFAULT_ADAPTER)})")
    ap.add_argument("--layer", nargs="*", type=_layer_config, default=None,
                    help="expert-layer tiles QKV/OUT/GATE/DOWN, each BM:BN:BK:SPLIT:WARPS:STAGES or empty for "
                         "the default (default: expert_kernels.DEFAULT_TILES and each tile varied alone)")
    ap.add_argument("--products", nargs="*", type=_product_config, default=None,
                    help="expert products alone, KIND=BM:BN:BK:SPLIT:WARPS:STAGES (KIND qkv, out, gate or down)")
    ap.add_argument("--persistent", nargs="*", type=_persistent_config, default=None,
                    help=f"persistent-chain configs BN:BK:WARPS:STAGES:PROGRAMS[:MODE] (PROGRAMS 0 = one per SM; "
                         f"MODE {'/'.join(persistent.MODES)}; default {' '.join(DEFAULT_PERSISTENT)})")
    ap.add_argument("--step", nargs="*", type=_step_config, default=None,
                    help=f"whole-step kernel configs BN:BK:ABK:SPLITS:WARPS:STAGES:PROGRAMS[:SPLITK[:NK[:QBN]]] "
                         f"(favla.kernels.expert_step; default {' '.join(DEFAULT_STEP)})")
    ap.add_argument("--step-skip", nargs="*", type=_step_skip, default=[],
                    help="also time each step config with these phases' tiles left out, barriers kept (e.g. "
                         "attn+merge adapter): a phase's time by difference")
    ap.add_argument("--kernels", nargs="+",
                    choices=("attention", "adapter", "products", "layer", "persistent", "step"),
                    default=["attention", "adapter", "products", "layer"],
                    help="which sweeps to run (persistent and step only when named)")
    ap.add_argument("--profile", action="store_true",
                    help="products and layer: also each variant's GPU busy time per layer (profiler, no dispatch)")
    ap.add_argument("--check-interpreter", action="store_true",
                    help="products: compare each kernel's output with the same kernel in Pallas' interpreter")
    ap.add_argument("--repeat", type=int, default=36, help="chained calls per timed program (2 x expert depth)")
    ap.add_argument("--runs", type=int, default=20)
    ap.add_argument("--out", default=None, help="JSON path (default experiments/results/bench_kernels_<platform>.json)")
    a = ap.parse_args(argv)
    if a.repeat < 1 or a.runs < 1 or a.batch_size < 1:
        ap.error("--repeat, --runs and --batch-size must be >= 1")
    from favla.cache import enable_compilation_cache

    enable_compilation_cache()
    from favla.training.config import parse_overrides

    cfg = mcfg.get_model_config(a.config, dtype=a.dtype, param_dtype=a.dtype,
                                **parse_overrides(tuple(a.model_overrides)))
    dtype = jnp.dtype(a.dtype)
    s = _shapes(cfg, a.batch_size)
    dev = jax.devices()[0]
    interpret = None if dev.platform == "gpu" else True
    att = a.attention if a.attention is not None else [_config(v, "attention") for v in DEFAULT_ATTENTION]
    ada = a.adapter if a.adapter is not None else [_config(v, "adapter") for v in DEFAULT_ADAPTER]
    print(f"shapes {s}  device={dev.platform}:{getattr(dev, 'device_kind', '')}", flush=True)
    records = []
    if "attention" in a.kernels:
        ai = attention_inputs(s, dtype)
        records += sweep("attention", attention_variants(ai, att, layer=s["depth"] // 2, interpret=interpret),
                         ai["q"], repeat=a.repeat, runs=a.runs)
    if "adapter" in a.kernels:
        di = adapter_inputs(s, dtype)
        records += sweep("adapter", adapter_variants(di, ada, s["n"], interpret=interpret), di["x"],
                         repeat=a.repeat, runs=a.runs)
    if "products" in a.kernels:  # each product alone, over depth distinct weights: times per product
        pi = products_inputs(s, cfg, dtype)
        pc = a.products if a.products is not None else [_product_config(v) for v in DEFAULT_PRODUCTS]
        interp = products_variants(pi, cfg, pc, interpret=True) if a.check_interpreter else {}
        for kind, variants in products_variants(pi, cfg, pc, interpret=interpret).items():
            records += sweep(kind, variants, pi[kind]["x"], repeat=1, runs=a.runs, per=s["depth"], profile=a.profile,
                             interpreted=interp.get(kind))
    if "layer" in a.kernels:  # one call runs every layer once (distinct weights), so no chaining on top
        li = layer_inputs(s, cfg, dtype)
        lay = a.layer if a.layer is not None else default_layer_configs()
        records += sweep("layer", layer_variants(li, cfg, lay, interpret=interpret), li["x"], repeat=1,
                         runs=a.runs, per=s["depth"], profile=a.profile)
    if "persistent" in a.kernels:
        pcs = a.persistent if a.persistent is not None else [_persistent_config(v) for v in DEFAULT_PERSISTENT]
        records += persistent_sweep(s, cfg, dtype, pcs, runs=a.runs, profile=a.profile, interpret=interpret)
    if "step" in a.kernels:
        scs = a.step if a.step is not None else [_step_config(v) for v in DEFAULT_STEP]
        records += step_sweep(s, cfg, dtype, scs, runs=a.runs, profile=a.profile, interpret=interpret,
                              skips=a.step_skip)
    meta = {"config": a.config, "dtype": a.dtype, "shapes": s,
            "device": f"{dev.platform}:{getattr(dev, 'device_kind', '')}",
            "jax_version": jax.__version__, "commit": git_commit(), "repeat": a.repeat, "runs": a.runs,
            "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
            "command": "python -m favla.kernels.bench " + " ".join(argv if argv is not None else sys.argv[1:])}
    result = {**meta, "records": records, "best": best_overrides(records)}
    out = pathlib.Path(a.out or REPO / "experiments" / "results" / f"bench_kernels_{dev.platform}.json")
    out.parent.mkdir(parents=True, exist_ok=True)
    write_text_atomic(out, json.dumps(result, indent=1) + "\n")
    table = markdown(records, meta)
    write_text_atomic(out.with_suffix(".md"), table)
    print(table)
    return result


if __name__ == "__main__":
    main()
