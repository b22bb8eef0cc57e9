"""Probe (not used by the model): the action expert's four weight products over every layer of one Euler step as ONE
persistent Pallas (Triton) kernel, its programs meeting at a grid-wide barrier between products.

Why: ``denoise`` at batch 1 streams ~33 MB of weights per layer-step; XLA runs a layer-step as ~21 kernels of 1.5-10
us each (3828 per call, 10.3 ms GPU busy on an H200, experiments/results/gpu_full.md), while the weight-streaming floor is ~13 us per
layer-step on an H100. Per-product kernels did not help (``favla.kernels.expert_kernels``). Reaching the
issue's 4 ms needs fewer launches: one kernel whose programs stay resident, stream each product's weight tiles and
wait for each other between products. This module measures whether that pays before it is built into the model:

- the chain: per layer ``qkv = x @ Wqkv``; ``x += qkv[:, :A] @ Wo`` (the attention output replaced by the first
  ``A`` columns, as ``kernels.bench``' layer sweep replaces it by the queries); ``h = gelu_tanh(x @ Wg) * (x @ Wu)``;
  ``x += h @ Wd``; with the full model's shapes, distinct weights per layer (so they stream from HBM), no norms,
  no RoPE, no adapter;
- :func:`persistent_chain`: one launch of ``programs`` programs (at most one wave, so every program is resident:
  the barrier would deadlock otherwise). Each product's output columns are cut into ``block_n`` tiles dealt out
  round robin; after a product every program adds one to an arrival counter (``atomic_add``, acquire-release at GPU
  scope, after a CTA barrier so all its threads' stores are done), spins until all have arrived, then a CTA
  barrier again: the acquire by the spinning thread and the CTA barrier order every thread's later plain loads
  after the other programs' stores (PTX's memory model; how CUDA's grid sync works). A spin that runs past
  ``spin_cap`` gives up and counts a timeout (second counter), so a broken barrier gives wrong numbers and a count,
  not a hung device. Activations are plain loads: JAX's Triton lowering rejects ``cache_modifier=".cg"``;
- ``mode``: ``"full"``; ``"no_barrier"`` (the products without waiting: wrong values, the streaming alone);
  ``"barriers"`` (the waits alone): together they split the time into streaming and synchronisation. ``_atomic``
  (``full_atomic``, ``barriers_atomic``): the spin reads the counter by atomics instead of volatile loads.

In Pallas' interpreter (off CUDA) programs run one after another, so a barrier among several would never open;
there it runs with one program, which does every tile (the tests check the tiling and the math that way).
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl
from jaxtyping import Array, Float

from favla.kernels.expert_kernels import _gelu_tanh, _round
from favla.kernels.pallas_common import grid_barrier, pow2, triton_params

MODES = ("full", "full_atomic", "no_barrier", "barriers", "barriers_atomic")


@dataclasses.dataclass(frozen=True)
class PersistentConfig:
    """``block_n`` output columns per tile, ``block_k`` of the contraction per pipelined step, ``programs`` resident
    programs (0: one per SM of the device), Triton's ``num_warps`` / ``num_stages``, and the ``mode``. Written
    ``BN:BK:WARPS:STAGES:PROGRAMS[:MODE]``."""

    block_n: int = 16
    block_k: int = 128
    num_warps: int = 4
    num_stages: int = 3
    programs: int = 0
    mode: str = "full"

    @classmethod
    def parse(cls, spec: str) -> "PersistentConfig":
        parts = spec.split(":")
        mode = parts.pop() if len(parts) == 6 else "full"
        if len(parts) != 5 or not all(p.isdigit() for p in parts) or mode not in MODES:
            raise ValueError(f"persistent config {spec!r}: expected BN:BK:WARPS:STAGES:PROGRAMS[:MODE] (integers, "
                             f"PROGRAMS 0 = one per SM; MODE one of {MODES})")
        c = cls(*map(int, parts), mode=mode)
        if not (pow2(c.block_n) and pow2(c.block_k) and pow2(c.num_warps, 1) and c.num_stages >= 1):
            raise ValueError(f"persistent config {spec!r}: BN, BK powers of two >= 16, WARPS a power of two, "
                             "STAGES >= 1")
        return c

    def __str__(self) -> str:
        return f"{self.block_n}:{self.block_k}:{self.num_warps}:{self.num_stages}:{self.programs}:{self.mode}"


def _kernel(x_in, wqkv_ref, wo_ref, wgu_ref, wd_ref, cnt_in, x_ref, qkv_ref, h_ref, cnt_ref, *, cfg: PersistentConfig,
            attn_cols: int, sync: bool, spin_cap: int):
    del x_in, cnt_in  # aliased to x_ref / cnt_ref
    depth, d, _ = wqkv_ref.shape
    f = wd_ref.shape[1]
    m, dt = x_ref.shape[0], x_ref.dtype
    bn, bk = cfg.block_n, cfg.block_k
    pid, programs = pl.program_id(0), pl.num_programs(0)
    work, wait = not cfg.mode.startswith("barriers"), cfg.mode != "no_barrier"
    atomic_spin = cfg.mode.endswith("_atomic")

    def tiles(n_tiles: int, body):
        if not work:
            return
        mine = jnp.maximum((n_tiles - pid + programs - 1) // programs, 0)
        jax.lax.fori_loop(0, mine, lambda i, c: (body(pl.multiple_of((pid + i * programs) * bn, bn)), c)[1], 0)

    def products(act_ref, w_ref, l, k_len: int, cols):
        """``act[:, :k_len] @ w[l][:, c : c + bn]`` for each column offset ``c``, float32."""
        def body(i, accs):
            k0 = pl.multiple_of(i * bk, bk)
            a = act_ref[:, pl.ds(k0, bk)]
            return tuple(acc + jnp.dot(a, w_ref[l, pl.ds(k0, bk), pl.ds(c, bn)], preferred_element_type=jnp.float32)
                         for acc, c in zip(accs, cols))

        return jax.lax.fori_loop(0, k_len // bk, body, tuple(jnp.zeros((m, bn), jnp.float32) for _ in cols))

    def add_residual(c, acc):
        r = x_ref[:, pl.ds(c, bn)].astype(jnp.float32)
        x_ref[:, pl.ds(c, bn)] = (r + _round(acc, dt)).astype(dt)

    def layer(l, arrivals):
        def qkv_tile(c):
            (a,) = products(x_ref, wqkv_ref, l, d, (c,))
            qkv_ref[:, pl.ds(c, bn)] = a.astype(dt)

        def out_tile(c):
            (a,) = products(qkv_ref, wo_ref, l, attn_cols, (c,))
            add_residual(c, a)

        def gate_tile(c):
            g, u = products(x_ref, wgu_ref, l, d, (c, f + c))
            h_ref[:, pl.ds(c, bn)] = (_round(_gelu_tanh(_round(g, dt)), dt) * _round(u, dt)).astype(dt)

        def down_tile(c):
            (a,) = products(h_ref, wd_ref, l, f, (c,))
            add_residual(c, a)

        for n_cols, body in ((qkv_ref.shape[1], qkv_tile), (d, out_tile), (f, gate_tile), (d, down_tile)):
            tiles(n_cols // bn, body)
            arrivals = arrivals + programs
            if wait:
                grid_barrier(cnt_ref, arrivals, sync=sync, spin_cap=spin_cap, atomic_spin=atomic_spin)
        return arrivals

    jax.lax.fori_loop(0, depth, layer, 0)


def _programs(cfg: PersistentConfig) -> int:
    if cfg.programs:
        return cfg.programs
    return int(getattr(jax.devices()[0], "core_count", 0) or 132)


@functools.partial(jax.jit, static_argnames=("cfg", "interpret", "spin_cap"))
def persistent_chain(
    x: Float[Array, "m d"],
    wqkv: Float[Array, "depth d q"],
    wo: Float[Array, "depth a d"],
    wgu: Float[Array, "depth d f2"],
    wd: Float[Array, "depth f d"],
    *,
    cfg: PersistentConfig = PersistentConfig(),
    interpret: bool | None = None,
    spin_cap: int = 20_000,
) -> tuple[Float[Array, "m d"], Array]:
    """The chain over every layer in one launch -> (``x`` after the last layer, ``[arrivals, timeouts]`` int32).
    ``interpret=None``: Triton when lowered for CUDA, else Pallas' interpreter with one program."""
    m, d = x.shape
    depth, _, q = wqkv.shape
    a, f = wo.shape[1], wd.shape[1]
    want = {"wqkv": (depth, d, q), "wo": (depth, a, d), "wgu": (depth, d, 2 * f), "wd": (depth, f, d)}
    got = {"wqkv": wqkv.shape, "wo": wo.shape, "wgu": wgu.shape, "wd": wd.shape}
    bad = [k for k in want if tuple(got[k]) != want[k]]
    if bad or a > q:
        raise ValueError(f"persistent_chain: {', '.join(f'{k} {got[k]} (expected {want[k]})' for k in bad) or ''}"
                         f"{' and ' if bad and a > q else ''}{f'wo reads {a} > {q} qkv columns' if a > q else ''}")
    bn, bk = cfg.block_n, cfg.block_k
    if any(n % bn for n in (q, d, f)) or any(k % bk for k in (d, a, f)) or m % 16:
        raise ValueError(f"persistent_chain: columns {q}, {d}, {f} must divide by block_n {bn}, contractions {d}, "
                         f"{a}, {f} by block_k {bk}, and rows {m} by 16")
    out_shape = (jax.ShapeDtypeStruct((m, d), x.dtype), jax.ShapeDtypeStruct((m, q), x.dtype),
                 jax.ShapeDtypeStruct((m, f), x.dtype), jax.ShapeDtypeStruct((2,), jnp.float32))

    def call(interp: bool, *args):
        kernel = functools.partial(_kernel, cfg=cfg, attn_cols=a, sync=not interp, spin_cap=spin_cap)
        extra = {} if interp else {"compiler_params": triton_params(cfg.num_warps, cfg.num_stages)}
        outs = pl.pallas_call(kernel, grid=(1 if interp else _programs(cfg),), out_shape=out_shape,
                              input_output_aliases={0: 0, 5: 3}, interpret=interp, name="favla_persistent_chain",
                              **extra)(*args)
        return outs[0], outs[3].astype(jnp.int32)

    operands = (x, wqkv, wo, wgu, wd, jnp.zeros((2,), jnp.float32))
    if interpret is None:
        return jax.lax.platform_dependent(*operands, cuda=lambda *o: call(False, *o),
                                          default=lambda *o: call(True, *o))
    return call(interpret, *operands)


def xla_chain(x: Float[Array, "m d"], layers: list[dict[str, Array]]) -> Float[Array, "m d"]:
    """The same chain as XLA's ops, one layer's weights per list entry (``qkv``, ``out``, ``gate_up``, ``down``)."""
    for lp in layers:
        qkv = x @ lp["qkv"]
        x = x + qkv[:, : lp["out"].shape[0]] @ lp["out"]
        g, u = jnp.split(x @ lp["gate_up"], 2, axis=-1)
        x = x + (jax.nn.gelu(g, approximate=True) * u) @ lp["down"]
    return x


def chain_inputs(m: int, d: int, q: int, a: int, f: int, depth: int, dtype, seed: int = 0) -> dict[str, Any]:
    """Random rows and ``depth`` distinct layers, stacked (the kernel's operands) and as a list (XLA's)."""
    ks = jax.random.split(jax.random.key(seed), 5)
    shapes = {"qkv": (d, q), "out": (a, d), "gate_up": (d, 2 * f), "down": (f, d)}
    # 0.2 / sqrt(fan-in): the residual stream grows ~4x over 18 layers without norms, not ~2**18x
    stacked = {k: (jax.random.normal(kk, (depth, *s)) * (0.2 * s[0] ** -0.5)).astype(dtype)
               for kk, (k, s) in zip(ks[1:], shapes.items())}
    return {"x": jax.random.normal(ks[0], (m, d)).astype(dtype), "stacked": stacked,
            "layers": [{k: v[l] for k, v in stacked.items()} for l in range(depth)]}


def chain_variants(inp: dict[str, Any], configs, interpret: bool | None) -> dict[str, tuple]:
    """name -> (run(x, args) -> x, config dict, args) for ``kernels.bench.sweep``: XLA's chain, then the persistent
    kernel at each config (its barrier counters are checked by :func:`check_counters`)."""
    out = {"xla": (lambda x, a: xla_chain(x, a["layers"]), {}, {"layers": inp["layers"]})}
    for c in configs:
        def kern(x, a, c=c):
            s = a["stacked"]
            return persistent_chain(x, s["qkv"], s["out"], s["gate_up"], s["down"], cfg=c, interpret=interpret)[0]

        out[f"persistent {c}"] = (kern, {"persistent": str(c)}, {"stacked": inp["stacked"]})
    return out


def check_counters(inp: dict[str, Any], c: PersistentConfig, interpret: bool | None) -> dict[str, int]:
    """One launch's ``{"arrivals", "timeouts", "expected_arrivals"}``: arrivals = programs x 4 x depth where every
    barrier was passed, timeouts 0 where no program gave up waiting."""
    s = inp["stacked"]
    _, cnt = persistent_chain(inp["x"], s["qkv"], s["out"], s["gate_up"], s["down"], cfg=c, interpret=interpret)
    progs = 1 if (interpret or jax.devices()[0].platform != "gpu") else _programs(c)
    depth = s["qkv"].shape[0]
    cnt = [int(v) for v in jax.device_get(cnt)]
    return {"arrivals": cnt[0], "timeouts": cnt[1],
            "expected_arrivals": 0 if c.mode == "no_barrier" else progs * 4 * depth}
