"""The action expert's weight products at a ``denoise`` layer-step as Pallas (Triton) kernels, each with the
elementwise work around it fused in.

Why: after the first Euler step a layer-step of the action expert is 32 rows (batch 1) against ~33 MB of weights,
so it is bound by streaming the weights. XLA ran it as 21 kernels per layer-step on an H100 (10.8 ms GPU busy per ``denoise`` call): split-K GEMMs with float32 partials and their reductions, RMSNorm's
reduce and scale, RoPE, the GeGLU product and the residual adds, each a launch of 1.5-3 us. Here each product is
one kernel that streams its weight once and does its neighbours in registers:

- :func:`qkv_rope`: the merged Q/K/V product, RoPE on the query and key heads, the query scale;
- :func:`geglu`: the merged gate/up product, ``gelu_tanh(gate) * up``;
- :func:`matmul_residual`: ``residual + x @ w`` (the attention output and the MLP's down projection), with an
  optional split of the contraction over programs (``Tile.split_k``; partial sums in float32, added by XLA).

The RMSNorms before ``qkv_rope`` and ``geglu`` stay XLA's (``transformer.rms_norm``, fused by XLA with the sum of
the previous product's partials and the residual add): inside the kernels they kept the loads from pipelining.

Measured (experiments/results/gpu_full.md): alone, ``qkv_rope`` and the split-K ``matmul_residual``
take less GPU time than XLA's ops for the same product, but in the model XLA's GEMMs are faster than alone and the
split-K partials still need XLA's reduction, so ``denoise`` does not get faster (10.63 -> 10.97 ms on an H200 with
qkv / out / down as kernels). ``ModelConfig.expert_matmul`` therefore defaults to XLA's ops.

Math: what ``transformer.forward``'s layer gives with the fused inference layout (``transformer.fuse_layer``), with
the same roundings (the normed rows and every product's output in ``x``'s dtype, products accumulated in float32),
up to the order of the float32 sums. As in :mod:`cached_attention`, each kernel is Triton when lowered for CUDA and
Pallas' interpreter elsewhere (:mod:`pallas_common`). Block sizes: :class:`Tile`, swept by ``favla.kernels.bench``.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental import pallas as pl
from jaxtyping import Array, Float

from favla.kernels.pallas_common import SQUEEZED as _SQ
from favla.kernels.pallas_common import pallas_run, pow2

KINDS = ("qkv", "out", "gate", "down")
"""The four products of an expert layer, in the order they run."""


@dataclasses.dataclass(frozen=True)
class Tile:
    """How one product is cut into programs: ``block_m`` rows x ``block_n`` output columns per program (for
    ``qkv`` and ``gate``, ``block_n`` columns of each of the two halves the epilogue pairs), ``block_k`` of the
    contraction per pipelined step, the contraction split over ``split_k`` programs (``matmul_residual`` only), and
    Triton's ``num_warps`` / ``num_stages``. Written ``BM:BN:BK:SPLIT:WARPS:STAGES``."""

    block_m: int = 32
    block_n: int = 32
    block_k: int = 128
    split_k: int = 1
    num_warps: int = 4
    num_stages: int = 3

    @classmethod
    def parse(cls, spec: str) -> "Tile | None":
        """``"BM:BN:BK:SPLIT:WARPS:STAGES"`` -> Tile: block sizes powers of two >= 16 (Triton's), warps a power of
        two, split and stages >= 1. ``"xla"`` -> None: that product stays XLA's ops."""
        if spec == "xla":
            return None
        parts = spec.split(":")
        if len(parts) != 6 or not all(p.isdigit() and int(p) > 0 for p in parts):
            raise ValueError(f"tile {spec!r}: expected BM:BN:BK:SPLIT:WARPS:STAGES (six positive integers) or xla")
        tile = cls(*map(int, parts))
        bad = [f.name for f in dataclasses.fields(tile)
               if f.name.startswith("block") and not pow2(getattr(tile, f.name))]
        if bad or not pow2(tile.num_warps, 1):
            raise ValueError(f"tile {spec!r}: {', '.join(bad) or 'num_warps'} must be powers of two (block sizes "
                             ">= 16)")
        return tile

    def __str__(self) -> str:
        return ":".join(str(getattr(self, f.name)) for f in dataclasses.fields(self))


DEFAULT_TILES = {
    "qkv": Tile(32, 16, 128, 1, 4, 4),
    "out": Tile(32, 32, 64, 8, 4, 4),
    "gate": Tile(32, 32, 64, 1, 4, 6),
    "down": Tile(32, 32, 64, 8, 4, 6),
}
"""Each product's tile where the config names none (``ImplConfig.expert_tiles``): the fastest of the
products sweeps at favla_full, batch 1, on an H200 (experiments/results/gpu_full.md)."""


# --------------------------------------------------------------------------------------------------------- kernels
def _cols(i, bk: int):
    return pl.ds(pl.multiple_of(i * bk, bk), bk)


def _accumulate(x_ref, loads: Sequence[Callable], width: int, bk: int):
    """``x @ w_i`` for each ``loads[i](cols)`` (a ``[bk, width]`` weight tile), float32, over the contraction in
    ``bk`` steps. Nothing but the loads feeds the products: an elementwise op on an operand inside the loop (an
    RMSNorm inside the loop) kept Triton from pipelining the loads, ~15 us per call whatever the
    tile (H200, experiments/results/gpu_full.md)."""
    m, k = x_ref.shape

    def body(i, accs):
        c = _cols(i, bk)
        h = x_ref[:, c]
        return tuple(a + jnp.dot(h, load(c).astype(h.dtype), preferred_element_type=jnp.float32)
                     for a, load in zip(accs, loads))

    return jax.lax.fori_loop(0, k // bk, body, tuple(jnp.zeros((m, width), jnp.float32) for _ in loads))


def _round(a, dtype):
    """A product's float32 sum as its output dtype would hold it, back in float32 for the epilogue."""
    return a.astype(dtype).astype(jnp.float32)


def _qkv_kernel(x_ref, w_ref, cos_ref, sin_ref, o_ref, *, bk: int, n_rope: int, n_q: int, q_scale: float):
    head = pl.program_id(1)
    a1, a2 = _accumulate(x_ref, (lambda c: w_ref[c, 0, :], lambda c: w_ref[c, 1, :]), o_ref.shape[-1], bk)
    dt = o_ref.dtype
    a1, a2 = _round(a1, dt), _round(a2, dt)
    rope = head < n_rope  # value heads are not rotated: cos 1, sin 0 leaves them as they are
    cos = jnp.where(rope, cos_ref[...], 1.0)
    sin = jnp.where(rope, sin_ref[...], 0.0)
    # q *= head_dim**-0.5 after RoPE, as the layer does in x's dtype: the rotated value rounded, times the rounded
    # scale (exact in float32), rounded. A bf16 scalar times a bf16 tile came out wrong from Triton (on the device:
    # every query head off by about its own size, the key and value heads right), and a `where` between two
    # scalars does not lower. 1 + (s - 1) is s exactly for a bf16 s >= 2**-16.
    scale = 1.0 + (head < n_q).astype(jnp.float32) * (q_scale - 1.0)
    o_ref[:, 0, :] = (_round(a1 * cos - a2 * sin, dt) * scale).astype(dt)
    o_ref[:, 1, :] = (_round(a2 * cos + a1 * sin, dt) * scale).astype(dt)


def _gelu_tanh(x):
    """``jax.nn.gelu(x, approximate=True)``'s formula."""
    return x * (0.5 * (1.0 + jnp.tanh(math.sqrt(2.0 / math.pi) * (x + 0.044715 * (x * x * x)))))


def _gate_kernel(x_ref, w_ref, o_ref, *, bk: int):
    g, u = _accumulate(x_ref, (lambda c: w_ref[c, 0, :], lambda c: w_ref[c, 1, :]), o_ref.shape[-1], bk)
    dt = o_ref.dtype
    o_ref[...] = (_round(_gelu_tanh(_round(g, dt)), dt) * _round(u, dt)).astype(dt)


def _residual_kernel(x_ref, w_ref, r_ref, o_ref, *, bk: int):
    (a,) = _accumulate(x_ref, (lambda c: w_ref[c, :],), o_ref.shape[-1], bk)
    dt = o_ref.dtype
    o_ref[...] = (r_ref[...].astype(jnp.float32) + _round(a, dt)).astype(dt)


def _partial_kernel(x_ref, w_ref, o_ref, *, bk: int):
    (a,) = _accumulate(x_ref, (lambda c: w_ref[c, :],), o_ref.shape[-1], bk)
    o_ref[...] = a


# ------------------------------------------------------------------------------------------------------ wrappers
def supported(kind: str, m: int, k: int, n: int, tile: Tile | None, head_dim: int | None = None) -> bool:
    """Whether ``kind``'s kernel takes ``[m, k] x [k, n]`` with ``tile`` (else the caller uses XLA's ops): the
    blocks divide the product (for ``qkv`` the half heads, for ``gate`` each half), rows and contraction split
    evenly, and Triton's powers of two. ``tile=None`` (XLA's ops by choice) is always supported."""
    if kind not in KINDS:
        raise ValueError(f"expert_kernels.supported: kind {kind!r}, expected one of {KINDS}")
    if tile is None:
        return True
    if not (pow2(tile.block_m) and pow2(tile.block_n) and pow2(tile.block_k) and m % tile.block_m == 0):
        return False
    if kind == "qkv":
        half = (head_dim or 0) // 2
        return (head_dim is not None and n % head_dim == 0 and pow2(half) and half % tile.block_n == 0
                and k % tile.block_k == 0)
    if kind == "gate":
        return n % 2 == 0 and (n // 2) % tile.block_n == 0 and k % tile.block_k == 0
    return n % tile.block_n == 0 and k % tile.split_k == 0 and (k // tile.split_k) % tile.block_k == 0


def product_shapes(expert) -> dict[str, tuple[int, int]]:
    """Each product's ``(contraction, output columns)`` for an expert's ``GemmaConfig`` in the fused layout."""
    e = expert
    return {"qkv": (e.width, (e.num_heads + 2 * e.num_kv_heads) * e.head_dim),
            "out": (e.num_heads * e.head_dim, e.width), "gate": (e.width, 2 * e.mlp_dim), "down": (e.mlp_dim, e.width)}


def layer_supported(rows: int, expert, tiles) -> bool:
    """Whether every product of a layer of ``rows`` tokens divides into its tile (``tiles``: ``{kind: Tile|None}``)."""
    return all(supported(k, rows, *kn, tiles[k], expert.head_dim) for k, kn in product_shapes(expert).items())


def _rows(x: Array) -> Array:
    return x.reshape(-1, x.shape[-1])


def _check(name: str, kind: str, m: int, k: int, n: int, tile: Tile, head_dim: int | None = None) -> None:
    if not supported(kind, m, k, n, tile, head_dim):
        extra = f" and head_dim={head_dim}" if kind == "qkv" else ""
        raise ValueError(f"{name}: [{m}, {k}] x [{k}, {n}]{extra} does not divide into tile {tile} "
                         "(BM:BN:BK:SPLIT:WARPS:STAGES): need the rows a multiple of BM, the output (or its halves) "
                         "a multiple of BN and the contraction of SPLIT x BK")


@functools.partial(jax.jit, static_argnames=("num_heads", "num_kv_heads", "tile", "interpret"))
def qkv_rope(
    h: Float[Array, "b t d"],
    w: Float[Array, "d nh"],
    cos: Float[Array, "bt half"],
    sin: Float[Array, "bt half"],
    *,
    num_heads: int,
    num_kv_heads: int,
    tile: Tile = DEFAULT_TILES["qkv"],
    interpret: bool | None = None,
) -> Float[Array, "b t heads hd"]:
    """``h @ w`` (``h`` the normed rows, ``w`` the fused ``qkv`` ``[D, (N + 2K) H]``) as ``[b, t, N + 2K, H]``
    heads, the query and key heads RoPE'd with ``cos``/``sin`` (of ``transformer.rope_radians``' angles,
    ``[b t, H / 2]`` float32) and the query heads scaled by ``H**-0.5``."""
    b, t, d = h.shape
    heads = num_heads + 2 * num_kv_heads
    if w.ndim != 2 or w.shape[0] != d or w.shape[1] % heads:
        raise ValueError(f"qkv_rope: h {h.shape}, w {w.shape}: expected [b, t, d] and [d, {heads} x head_dim]")
    hd = w.shape[1] // heads
    m = b * t
    if cos.shape != (m, hd // 2) or sin.shape != cos.shape:
        raise ValueError(f"qkv_rope: cos {cos.shape}, sin {sin.shape}: expected [{m}, {hd // 2}] (float32 cos / sin "
                         "of the RoPE angles)")
    _check("qkv_rope", "qkv", m, d, w.shape[1], tile, hd)
    bm, bn = tile.block_m, tile.block_n
    q_scale = float(np.asarray(hd**-0.5, h.dtype).astype(np.float32))  # the scale as x's dtype holds it
    kernel = functools.partial(_qkv_kernel, bk=tile.block_k, n_rope=num_heads + num_kv_heads, n_q=num_heads,
                               q_scale=q_scale)
    out = pallas_run(
        kernel, (_rows(h), w.reshape(d, heads, 2, hd // 2), cos, sin),
        grid=(m // bm, heads, hd // 2 // bn),
        in_specs=[pl.BlockSpec((bm, d), lambda i, j, c: (i, 0)),
                  pl.BlockSpec((d, _SQ, 2, bn), lambda i, j, c: (0, j, 0, c)),
                  pl.BlockSpec((bm, bn), lambda i, j, c: (i, c)),
                  pl.BlockSpec((bm, bn), lambda i, j, c: (i, c))],
        out_specs=pl.BlockSpec((bm, _SQ, 2, bn), lambda i, j, c: (i, j, 0, c)),
        out_shape=jax.ShapeDtypeStruct((m, heads, 2, hd // 2), h.dtype), name="favla_qkv_rope",
        interpret=interpret, num_warps=tile.num_warps, num_stages=tile.num_stages)
    return out.reshape(b, t, heads, hd)


@functools.partial(jax.jit, static_argnames=("tile", "interpret"))
def geglu(
    h: Float[Array, "b t d"],
    w: Float[Array, "d f2"],
    *,
    tile: Tile = DEFAULT_TILES["gate"],
    interpret: bool | None = None,
) -> Float[Array, "b t f"]:
    """``gelu_tanh(h @ w_gate) * (h @ w_up)`` with ``w = [w_gate | w_up]`` ``[D, 2F]`` (``h`` the normed rows)."""
    b, t, d = h.shape
    if w.ndim != 2 or w.shape[0] != d:
        raise ValueError(f"geglu: h {h.shape}, w {w.shape}: expected [b, t, d] and [d, 2 x mlp_dim]")
    m, f = b * t, w.shape[1] // 2
    _check("geglu", "gate", m, d, w.shape[1], tile)
    bm, bn = tile.block_m, tile.block_n
    out = pallas_run(
        functools.partial(_gate_kernel, bk=tile.block_k), (_rows(h), w.reshape(d, 2, f)),
        grid=(m // bm, f // bn),
        in_specs=[pl.BlockSpec((bm, d), lambda i, j: (i, 0)),
                  pl.BlockSpec((d, 2, bn), lambda i, j: (0, 0, j))],
        out_specs=pl.BlockSpec((bm, bn), lambda i, j: (i, j)),
        out_shape=jax.ShapeDtypeStruct((m, f), h.dtype), name="favla_geglu",
        interpret=interpret, num_warps=tile.num_warps, num_stages=tile.num_stages)
    return out.reshape(b, t, f)


@functools.partial(jax.jit, static_argnames=("tile", "interpret"))
def matmul_residual(
    x: Float[Array, "b t k"],
    w: Float[Array, "k n"],
    residual: Float[Array, "b t n"],
    *,
    tile: Tile = DEFAULT_TILES["down"],
    interpret: bool | None = None,
) -> Float[Array, "b t n"]:
    """``residual + x @ w`` (the product rounded to the residual's dtype first, as the layer adds it). With
    ``tile.split_k > 1`` each program sums one slice of the contraction into float32 partials, which one XLA
    fusion adds up with the residual."""
    b, t, k = x.shape
    n = w.shape[-1]
    if w.shape != (k, n) or residual.shape != (b, t, n):
        raise ValueError(f"matmul_residual: x {x.shape}, w {w.shape}, residual {residual.shape}: expected "
                         "[b, t, k], [k, n] and [b, t, n]")
    m = b * t
    _check("matmul_residual", "out", m, k, n, tile)
    bm, bn, s = tile.block_m, tile.block_n, tile.split_k
    common = dict(interpret=interpret, num_warps=tile.num_warps, num_stages=tile.num_stages)
    if s == 1:
        out = pallas_run(
            functools.partial(_residual_kernel, bk=tile.block_k), (_rows(x), w, _rows(residual)),
            grid=(m // bm, n // bn),
            in_specs=[pl.BlockSpec((bm, k), lambda i, j: (i, 0)),
                      pl.BlockSpec((k, bn), lambda i, j: (0, j)),
                      pl.BlockSpec((bm, bn), lambda i, j: (i, j))],
            out_specs=pl.BlockSpec((bm, bn), lambda i, j: (i, j)),
            out_shape=jax.ShapeDtypeStruct((m, n), residual.dtype), name="favla_matmul_residual", **common)
        return out.reshape(b, t, n)
    ks = k // s
    parts = pallas_run(
        functools.partial(_partial_kernel, bk=tile.block_k), (_rows(x), w),
        grid=(m // bm, n // bn, s),
        in_specs=[pl.BlockSpec((bm, ks), lambda i, j, c: (i, c)),
                  pl.BlockSpec((ks, bn), lambda i, j, c: (c, j))],
        out_specs=pl.BlockSpec((_SQ, bm, bn), lambda i, j, c: (c, i, j)),
        out_shape=jax.ShapeDtypeStruct((s, m, n), jnp.float32), name="favla_matmul_partials", **common)
    dt = residual.dtype
    out = (_rows(residual).astype(jnp.float32) + _round(jnp.sum(parts, axis=0), dt)).astype(dt)
    return out.reshape(b, t, n)
