"""The action expert at an Euler step of ``denoise``, every layer, as ONE persistent Pallas (Triton) kernel.

Why: at batch 1 a later Euler step is 32 action tokens against ~33 MB of expert weights per layer, so it is bound by
streaming the weights (floor ~13 us per layer-step on an H100). XLA runs a layer-step as ~21 kernels of 1.5-10 us
(11.2 ms per ``denoise`` call against a 2.75 ms floor, experiments/results/gpu_full.md), and per-product kernels
did not help (:mod:`expert_kernels`): the launches and their ramp-up and tail are the cost, not the math. Here one launch runs all
layers: ``programs`` resident programs (one per SM) deal each phase's work out round robin and meet at a grid-wide
barrier (:func:`pallas_common.grid_barrier`) after each phase, so the activations move through L2 between phases and
no kernel boundary remains. Phases per layer, with ``x`` the step's tokens' residual stream ``[b t, D]`` (the
action tokens; at the first Euler step also the context tokens, rows padded to a power of two):

1. ``qkv``: the merged Q/K/V product, RMSNorm folded in (below), RoPE on the query and key heads, the query scale;
   a tile is ``qkv_block_n`` columns of both halves of a rotated head, or as many value columns;
2. attention over ``[cached keys ; the tokens' own keys]``, each set under its mask bias (a token sees every
   valid cached key; among the step's tokens the suffix's block mask): one item per (batch row, query head, key
   split), flash attention's online softmax over ``attn_block_k``-key blocks (with splits, split 0 takes the
   tokens' own keys and the others the cached blocks); 3. (``attn_splits`` > 1) the splits' merge;
4. ``out``: ``x += o W_o``, ``block_n`` columns per tile;
5. (with the force adapter, on the action tokens' rows) ``x' = x + softmax(norm(x) qk) vo`` from
   ``force.adapter_precompute``'s folded projections: each tile forms all heads' logits and writes its columns of
   ``x'`` into the other half of a ping-pong buffer (the logits read whole rows of ``x``, which other tiles would
   be overwriting);
6. ``gate``: the merged GeGLU product, ``gelu_tanh(gate) * up``; 7. ``down``: ``x += h W_down``.

RMSNorm before a product is folded into it: ``norm(x) W = diag(r) x (diag(1 + g) W)`` with ``r`` the rows'
``rsqrt(mean(x^2) + eps)``, so ``(1 + g)`` goes into the weight's rows once (:func:`stack_weights`, and per call
the adapter's query norm into ``qk``: :func:`adapter_operands`) and each tile scales its float32 sums by ``r``. The
phases that write ``x`` (out, adapter, down) also write each column tile's sum of squares per row, so a reader
forms ``r`` from ``[D / block_n, rows]`` float32 (8 KB at batch 1) instead of reading the rows (64 KB) once more;
a fixed order of sums, so the result does not depend on the programs' timing. The same function as
``transformer.forward``'s layers with the fused layout up to rounding: the layers round the normed rows to ``x``'s
dtype before the product, the kernel rounds the folded weight; every product's output, the rotated heads, the
probabilities, the GeGLU hidden and each residual add are rounded to ``x``'s dtype as the layers round them.
Float32: equal to ~1e-6.

As the other kernels, it is Triton when lowered for CUDA and Pallas' interpreter elsewhere (:mod:`pallas_common`);
interpreted, one program does every tile and the barriers open at once. ``ModelConfig.expert_step = "pallas"``
runs it in ``denoise``; its block sizes: :class:`StepKernel`.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, Sequence

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl
from jaxtyping import Array, Float

from favla.kernels.cached_attention import BIG_NEG
from favla.kernels.expert_kernels import _gelu_tanh, _round
from favla.kernels.pallas_common import grid_barrier, pow2, triton_params

F32 = jnp.float32
WEIGHTS = ("qkv", "out", "gate_up", "down")
"""The stacked weights :func:`stack_weights` makes: ``[depth, D, (N + 2K) H]``, ``[depth, N H, D]``,
``[depth, D, 2F]``, ``[depth, F, D]``, each matrix transposed in the ``nk`` layout."""
PHASES = ("qkv", "attn", "merge", "out", "adapter", "gate", "down")
"""A layer's phases, in order (merge only with key splits, adapter only with force tokens): the names
:func:`expert_step`'s ``skip`` takes."""


@dataclasses.dataclass(frozen=True)
class StepKernel:
    """How the kernel cuts its work: ``block_n`` output columns per product tile and ``block_k`` of the contraction
    per pipelined step; ``attn_block_k`` keys per attention step and the cached keys split over ``attn_splits``
    items per (batch row, head); Triton's ``num_warps`` / ``num_stages``; ``programs`` resident programs (0: one
    per SM); ``split_k``: the attention output and down projections' contraction split over that many programs per
    column tile (their ``D / block_n`` tiles alone would leave half of an H100's 132 SMs idle), the split that
    completes a tile adding the partials in a fixed order; ``weights_nk``: the stacked weights stored ``[out, in]``
    (1, the default: a weight tile is ``block_n`` rows of ``block_k`` contiguous elements, as a GEMV reads its
    matrix) or ``[in, out]`` (0: ``block_k`` rows of ``block_n``, 32 bytes each at ``block_n`` 16 in bf16, as
    :mod:`expert_kernels` reads them); ``qkv_block_n``: the Q/K/V product's columns per tile (0: ``block_n``; its
    tiles are pairs of half-head columns that do not split their contraction, so a wide ``block_n`` leaves SMs idle
    there). Written ``BN:BK:ABK:SPLITS:WARPS:STAGES:PROGRAMS[:SPLITK[:NK[:QBN]]]``."""

    block_n: int = 16
    block_k: int = 128
    attn_block_k: int = 32
    attn_splits: int = 16
    num_warps: int = 4
    num_stages: int = 3
    programs: int = 0
    split_k: int = 1
    weights_nk: int = 1
    qkv_block_n: int = 0

    @property
    def qkv_cols(self) -> int:
        """The Q/K/V product's columns per tile."""
        return self.qkv_block_n or self.block_n

    @classmethod
    def parse(cls, spec: str) -> "StepKernel":
        """``""`` -> the defaults; ``"BN:BK:ABK:SPLITS:WARPS:STAGES:PROGRAMS[:SPLITK[:NK[:QBN]]]"`` -> a
        StepKernel."""
        if not spec:
            return cls()
        parts = spec.split(":")
        if not 7 <= len(parts) <= 10 or not all(p.isdigit() for p in parts):
            raise ValueError(f"step kernel {spec!r}: expected BN:BK:ABK:SPLITS:WARPS:STAGES:PROGRAMS[:SPLITK[:NK"
                             "[:QBN]]] (seven to ten integers, PROGRAMS 0 = one per SM, QBN 0 = BN)")
        k = cls(*map(int, parts))
        bad = [n for n in ("block_n", "block_k", "attn_block_k") if not pow2(getattr(k, n))]
        bad += [] if k.qkv_block_n == 0 or pow2(k.qkv_block_n) else ["qkv_block_n"]
        bad += [n for n in ("attn_splits", "num_stages", "split_k") if getattr(k, n) < 1]
        bad += [] if pow2(k.num_warps, 1) else ["num_warps"]
        bad += [] if k.weights_nk in (0, 1) else ["weights_nk"]
        if bad:
            raise ValueError(f"step kernel {spec!r}: {', '.join(bad)} out of range (block sizes powers of two "
                             ">= 16, warps a power of two, splits and stages >= 1)")
        return k

    def __str__(self) -> str:
        fields = [getattr(self, f.name) for f in dataclasses.fields(self)]
        defaults = [f.default for f in dataclasses.fields(self)]
        while len(fields) > 7 and fields[-1] == defaults[len(fields) - 1]:  # the optional fields, where default
            fields.pop()
        return ":".join(map(str, fields))


@dataclasses.dataclass(frozen=True)
class _Dims:
    batch: int
    num_heads: int
    num_kv_heads: int
    head_dim: int
    force_tokens: int  # per head of the adapter's folded logits; 0 = no adapter
    splits: int  # attention key splits actually used (<= the cached key blocks)


MERGE_COLS = 32
"""Head columns per item of the splits' merge."""


# ---------------------------------------------------------------------------------------------------- operands
def stack_weights(layers: Sequence[dict[str, Any]], layout: str = "nk") -> dict[str, Array]:
    """The expert's per-layer weights in the fused layout (``transformer.fuse_layer``, LoRA merged) stacked over
    depth (:data:`WEIGHTS`), each RMSNorm's ``1 + scale`` folded into the rows of the product after it (float32
    product, stored in the weight's dtype); ``layout`` (:func:`layout`) ``"nk"``: each matrix transposed to
    ``[out, in]``. Made once by ``model.prepare_inference_params``."""

    def fold(w, scale):
        return (w.astype(F32) * (1.0 + scale.astype(F32))[:, None]).astype(w.dtype)

    if layout not in ("nk", "kn"):
        raise ValueError(f"stack_weights: layout {layout!r}, expected 'nk' or 'kn'")

    def stack(ws):
        return jnp.stack([w.T for w in ws] if layout == "nk" else ws)

    return {
        "qkv": stack([fold(lp["attn"]["qkv"]["w"], lp["pre_attention_norm"]["scale"]) for lp in layers]),
        "out": stack([lp["attn"]["out"]["w"] for lp in layers]),
        "gate_up": stack([fold(lp["mlp"]["gate_up"]["w"], lp["pre_ffw_norm"]["scale"]) for lp in layers]),
        "down": stack([lp["mlp"]["linear"]["w"] for lp in layers]),
    }


def layout(kernel: StepKernel) -> str:
    """The key of a stacked-weights layout in ``params["expert_step"]`` (``"nk"`` or ``"kn"``)."""
    return "nk" if kernel.weights_nk else "kn"


def adapter_operands(query_scales: Sequence[Array], pre: Sequence[dict[str, Array]], gate: Array | None
                     ) -> tuple[Array, Array]:
    """The force adapter's per-call operands: ``qk`` ``[b, depth, D, M]`` with each layer's query-norm gain folded
    into its rows, and ``vo`` ``[b, depth, M, D]`` times the layer's gate (0 where a layer has no adapter), from
    ``force.adapter_precompute``'s ``qk`` ``[b, D, M]`` / ``vo`` ``[b, M, D]`` per layer."""
    qk = jnp.stack([(p["qk"].astype(F32) * (1.0 + s.astype(F32))[None, :, None]).astype(p["qk"].dtype)
                    for s, p in zip(query_scales, pre)], axis=1)
    vo = jnp.stack([p["vo"] for p in pre], axis=1)
    if gate is not None:
        vo = vo * gate.astype(vo.dtype)[None, :, None, None]
    return qk, vo


# ------------------------------------------------------------------------------------------------------ kernel
def _kernel(*refs, cfg: StepKernel, dims: _Dims, with_kv: bool, sync: bool, spin_cap: int, skip: tuple):
    adapter = dims.force_tokens > 0
    n_in = 15 + 2 * adapter
    x_in, wqkv, wo, wgu, wd, kc, vc, bias, new_bias, cos, sin, row_gate, ss_in, fix_in, cnt_in = refs[:15]
    qk, vo = refs[15:n_in] if adapter else (None, None)
    x_ref, qkv_ref, acc_ref, ml_ref, o_ref, h_ref, ss_ref, part_ref, fix_ref, kv_ref, cnt_ref = refs[n_in:]
    del x_in, ss_in, fix_in, cnt_in  # aliased to x_ref / ss_ref / fix_ref / cnt_ref
    depth, d, f, nh = wqkv.shape[0], x_ref.shape[2], h_ref.shape[1], o_ref.shape[1]
    m, dt = x_ref.shape[1], x_ref.dtype
    b, n, kvh, hd = dims.batch, dims.num_heads, dims.num_kv_heads, dims.head_dim
    t, half, group, splits = m // b, hd // 2, n // kvh, dims.splits
    bn, bk, abk, sk, qbn = cfg.block_n, cfg.block_k, cfg.attn_block_k, cfg.split_k, cfg.qkv_cols
    chunks = kc.shape[2] // abk
    mcw = min(hd, MERGE_COLS)
    pair_tiles = (n + kvh) * (half // qbn)  # rotated heads: qkv_cols columns of each half per tile
    qkv_tiles = pair_tiles + kvh * hd // qbn
    rot_cols = (n + kvh) * hd
    pid, programs = pl.program_id(0), pl.num_programs(0)
    everyone = pl.ds(0, m)

    def div(a, k: int):
        """``(a // k, a % k)`` of a non-negative index. Not jnp's ``%``: its guard against a zero divisor (a
        ``where`` on the divisor) lowers to an i1 operand of Triton's ``rem`` (jax 0.10.2), which fails."""
        return (a, 0) if k == 1 else (jax.lax.div(a, k), jax.lax.rem(a, k))

    def tiles(count: int, body):
        mine = jnp.maximum((count - pid + programs - 1) // programs, 0)
        jax.lax.fori_loop(0, mine, lambda i, c: (body(pid + i * programs), c)[1], 0)

    def cols(c, width):  # multiple_of hints traced offsets only: on a constant Triton's lowering fails
        return pl.ds(c if isinstance(c, int) else pl.multiple_of(c, width), width)

    def matmul(load_a, k_len: int, loads, rows: int, width: int = bn, k_start=0, nk: bool = bool(cfg.weights_nk)):
        """``a @ w_i`` (float32) for each weight tile loader (``[block_k, width]``, or ``[width, block_k]`` with
        ``nk``), over ``k_len`` of the contraction from ``k_start`` in ``block_k`` steps."""
        def dot(a, w):
            if nk:
                return jax.lax.dot_general(a, w, (((1,), (1,)), ((), ())), preferred_element_type=F32)
            return jnp.dot(a, w, preferred_element_type=F32)

        def body(i, accs):
            k0 = pl.multiple_of(k_start + i * bk, bk)
            a = load_a(k0)
            return tuple(acc + dot(a, ld(k0)) for acc, ld in zip(accs, loads))

        return jax.lax.fori_loop(0, k_len // bk, body, tuple(jnp.zeros((rows, width), F32) for _ in loads))

    def inv_rms(slot, at, rows):
        """RMSNorm's ``rsqrt(mean(x^2) + 1e-6)`` of ``rows`` of the residual stream, ``[rows, 1]``, from the
        per-tile sums of squares its writers left in ``ss_ref[slot, at]`` (one ``[tiles, rows]`` read instead of
        the rows themselves: 8 KB instead of 64 KB per tile at batch 1)."""
        return jax.lax.rsqrt(jnp.sum(ss_ref[slot, at, :, rows], axis=0) / d + 1e-6)[:, None]

    def add_residual(dst, src, rows, cs, upd, slot, at, tile):
        """``x[dst] = x[src] + upd`` on one column tile, and the new rows' sum of squares over the tile."""
        new = (x_ref[src, rows, cs].astype(F32) + _round(upd, dt)).astype(dt)
        x_ref[dst, rows, cs] = new
        new = new.astype(F32)
        ss_ref[slot, at, tile, rows] = jnp.sum(new * new, axis=1)

    def layer(l, arrivals):
        cur = div(l, 2)[1] if adapter else 0  # the adapter writes the other buffer; later phases read that one
        nxt = 1 - cur if adapter else 0

        def x_rows(buf):
            return lambda k0: x_ref[buf, :, pl.ds(k0, bk)]

        def w_cols(w_ref, c, width=bn):
            if cfg.weights_nk:
                return lambda k0: w_ref[l, pl.ds(c, width), pl.ds(k0, bk)]
            return lambda k0: w_ref[l, pl.ds(k0, bk), pl.ds(c, width)]

        def qkv_tile(i):
            r = inv_rms(2, l, everyone)

            @pl.when(i < pair_tiles)
            def _():
                head, j = div(i, half // qbn)
                c = pl.multiple_of(head * hd + j * qbn, qbn)
                a1, a2 = matmul(x_rows(cur), d, (w_cols(wqkv, c, qbn), w_cols(wqkv, c + half, qbn)), m, qbn)
                a1, a2 = _round(a1 * r, dt), _round(a2 * r, dt)
                cs = cols(j * qbn, qbn)
                co, si = cos[:, cs], sin[:, cs]
                # q *= head_dim**-0.5 in x's dtype after RoPE, as the layer does; a float32 factor, not a bf16
                # scalar times a bf16 tile, which Triton got wrong (expert_kernels._qkv_kernel)
                scale = 1.0 + (head < n).astype(F32) * (hd**-0.5 - 1.0)
                y1 = (_round(a1 * co - a2 * si, dt) * scale).astype(dt)
                y2 = (_round(a2 * co + a1 * si, dt) * scale).astype(dt)
                qkv_ref[:, cols(c, qbn)] = y1
                qkv_ref[:, cols(c + half, qbn)] = y2
                if with_kv:
                    @pl.when(head >= n)
                    def _():
                        kv_ref[l, :, cols(c - n * hd, qbn)] = y1
                        kv_ref[l, :, cols(c + half - n * hd, qbn)] = y2

            @pl.when(i >= pair_tiles)
            def _():
                c = pl.multiple_of(rot_cols + (i - pair_tiles) * qbn, qbn)
                (a,) = matmul(x_rows(cur), d, (w_cols(wqkv, c, qbn),), m, qbn)
                y = (a * r).astype(dt)
                qkv_ref[:, cols(c, qbn)] = y
                if with_kv:
                    kv_ref[l, :, cols(c - n * hd, qbn)] = y

        def attn_item(w):
            rest, sp = div(w, splits)
            bi, head = div(rest, n)
            kh = div(head, group)[0]
            rows = cols(bi * t, t)
            q = qkv_ref[rows, cols(head * hd, hd)]

            def update(carry, k, v, key_bias):
                mx, den, acc = carry
                s = jax.lax.dot_general(q, k, (((1,), (1,)), ((), ())), preferred_element_type=F32) + key_bias
                mx_new = jnp.maximum(mx, jnp.max(s, axis=1))
                alpha = jnp.exp(mx - mx_new)
                p = jnp.exp(s - mx_new[:, None])
                den = alpha * den + jnp.sum(p, axis=1)
                acc = alpha[:, None] * acc + jnp.dot(p.astype(dt), v, preferred_element_type=F32)
                return mx_new, den, acc

            carry = (jnp.full((t,), BIG_NEG, F32), jnp.zeros((t,), F32), jnp.zeros((t, hd), F32))

            def own(_, carry):
                return update(carry, qkv_ref[rows, cols((n + kh) * hd, hd)],
                              qkv_ref[rows, cols((n + kvh + kh) * hd, hd)], new_bias[bi])

            def block(i, carry):
                ks = cols(i * abk, abk)
                return update(carry, kc[l, bi, ks, kh, :], vc[l, bi, ks, kh, :], bias[bi, ks][None, :])

            if splits == 1:
                carry = own(0, carry)
                lo, hi = 0, chunks
            else:
                # split 0 takes the step's own keys alone and the others the cached blocks, so no item runs more
                # than one key set's chain (the items' latency is the phase's time: ~10 us per layer
                # when split 0 did both, experiments/results/gpu_full.md). A split whose keys are all masked gets weight 0 in the merge, and every
                # query sees valid cached keys (the prefix) in some split
                carry = jax.lax.fori_loop(0, (sp == 0).astype(jnp.int32), own, carry)
                cached = splits - 1  # the splits over the cached blocks; split 0's range is empty
                lo, hi = jnp.maximum(sp - 1, 0) * chunks // cached, sp * chunks // cached
            mx, den, acc = jax.lax.fori_loop(lo, hi, block, carry)
            if splits == 1:
                o_ref[rows, cols(head * hd, hd)] = (acc / den[:, None]).astype(dt)
            else:
                acc_ref[bi, head, sp] = acc
                ml_ref[bi, head, sp, 0] = mx
                ml_ref[bi, head, sp, 1] = den

        def merge_item(w):
            # one item per (batch row, head, MERGE_COLS columns), the splits unrolled: with one item per head,
            # b x heads programs (8 of 132) read every split's partials in turn (24 us per layer at 16 splits,
            # experiments/results/gpu_full.md)
            rest, cc = div(w, hd // mcw)
            bi, head = div(rest, n)
            cs = cols(cc * mcw, mcw)
            mx = [ml_ref[bi, head, s, 0] for s in range(splits)]
            top = functools.reduce(jnp.maximum, mx)
            num, den = jnp.zeros((t, mcw), F32), jnp.zeros((t,), F32)
            for s in range(splits):  # the order of the sums is fixed: the result does not depend on timing
                wgt = jnp.exp(mx[s] - top)
                num, den = num + wgt[:, None] * acc_ref[bi, head, s, :, cs], den + wgt * ml_ref[bi, head, s, 1]
            o_ref[cols(bi * t, t), cols(head * hd + cc * mcw, mcw)] = (num / den[:, None]).astype(dt)

        def residual_tile(i, phase: int, a_ref, w_ref, k_len: int, dst, src, slot: int, at):
            """Column tile ``i // split_k``, contraction split ``i % split_k`` of ``x[dst] = x[src] + a @ w``."""
            ct, ks = div(i, sk)
            c = pl.multiple_of(ct * bn, bn)
            kl = k_len // sk
            (a,) = matmul(lambda k0: a_ref[:, pl.ds(k0, bk)], kl, (w_cols(w_ref, c),), m, k_start=ks * kl)
            if sk == 1:
                add_residual(dst, src, everyone, cols(c, bn), a, slot, at, ct)
                return
            part_ref[ks, :, cols(c, bn)] = a
            from jax.experimental.pallas import triton as plgpu

            if sync:
                plgpu.debug_barrier()  # every thread's partial stored before the arrival is published
            # acq_rel, as the grid barrier's: the split that brings the count to split_k sees every partial
            seen = plgpu.atomic_add(fix_ref, pl.ds((l * 2 + phase) * (d // bn) + ct, 1), jnp.ones((1,), F32))

            @pl.when(seen[0] == sk - 1)  # the same for every thread of the program: the barrier below is safe
            def _():
                if sync:
                    plgpu.debug_barrier()  # the other threads' partial loads after the acquire, as the grid barrier
                total = jax.lax.fori_loop(0, sk, lambda s, acc: acc + part_ref[s, :, cols(c, bn)],
                                          jnp.zeros((m, bn), F32))
                add_residual(dst, src, everyone, cols(c, bn), total, slot, at, ct)

        def out_tile(i):
            residual_tile(i, 0, o_ref, wo, nh, cur, cur, 0, l)

        def adapter_tile(i):
            c = pl.multiple_of(i * bn, bn)
            mm = qk.shape[3]
            for bi in range(b):  # each batch row has its own force tokens, so its own qk / vo
                rows = cols(bi * t, t)
                r = inv_rms(0, l, rows)
                (lg,) = matmul(lambda k0: x_ref[cur, rows, pl.ds(k0, bk)], d,
                               (lambda k0: qk[bi, l, pl.ds(k0, bk), :],), t, width=mm, nk=False)
                z = (lg * r).reshape(t, n, dims.force_tokens)
                p = jnp.exp(z - jnp.max(z, axis=2, keepdims=True))
                p = (p / jnp.sum(p, axis=2, keepdims=True)).reshape(t, mm).astype(dt)
                upd = jnp.dot(p, vo[bi, l, :, cols(c, bn)], preferred_element_type=F32) * row_gate[rows][:, None]
                add_residual(nxt, cur, rows, cols(c, bn), upd, 1, l, i)

        def gate_tile(i):
            c = pl.multiple_of(i * bn, bn)
            r = inv_rms(1 if adapter else 0, l, everyone)
            g, u = matmul(x_rows(nxt), d, (w_cols(wgu, c), w_cols(wgu, c + f)), m)
            h_ref[:, cols(c, bn)] = (_round(_gelu_tanh(_round(g * r, dt)), dt) * _round(u * r, dt)).astype(dt)

        def down_tile(i):
            residual_tile(i, 1, h_ref, wd, f, nxt, nxt, 2, l + 1)

        phases = [("qkv", qkv_tiles, qkv_tile), ("attn", b * n * splits, attn_item)]
        phases += [("merge", b * n * (hd // mcw), merge_item)] if splits > 1 else []
        phases += [("out", d // bn * sk, out_tile)] + ([("adapter", d // bn, adapter_tile)] if adapter else [])
        phases += [("gate", f // bn, gate_tile), ("down", d // bn * sk, down_tile)]
        for name, count, body in phases:
            if name not in skip:
                tiles(count, body)
            arrivals = arrivals + programs
            grid_barrier(cnt_ref, arrivals, sync=sync, spin_cap=spin_cap, atomic_spin=False)
        return arrivals

    jax.lax.fori_loop(0, depth, layer, 0)


def phases_per_layer(splits: int, adapter: bool) -> int:
    """Grid barriers per layer: qkv, attention, [merge], out, [adapter], gate, down."""
    return 5 + (splits > 1) + adapter


def splits_used(kernel: StepKernel, cache_len: int) -> int:
    """The attention's key splits: ``attn_splits``, at most one for the step's own keys plus one per cached key
    block."""
    return max(1, min(kernel.attn_splits, cache_len // kernel.attn_block_k + 1))


def supported(batch: int, rows: int, width: int, mlp_dim: int, num_heads: int, num_kv_heads: int, head_dim: int,
              cache_len: int, force_tokens: int, kernel: StepKernel) -> bool:
    """Whether the kernel takes these shapes (else ``denoise`` keeps XLA's layers): every product divides into
    ``block_n`` columns and ``block_k`` contraction steps, the cached keys into ``attn_block_k`` blocks, and Triton's
    powers of two hold (tokens per batch row ``rows`` and in all, the head size, the width's column tiles, the
    adapter's heads x force tokens)."""
    bn, bk, bks = kernel.block_n, kernel.block_k, kernel.block_k * kernel.split_k  # bks: each split's BK steps
    m = num_heads * force_tokens
    return (pow2(rows) and pow2(batch * rows) and pow2(head_dim) and width % bn == 0 and pow2(width // bn, 1)
            and num_heads % num_kv_heads == 0 and (head_dim // 2) % kernel.qkv_cols == 0
            and width % bn == 0 and mlp_dim % bn == 0 and width % bk == 0 and mlp_dim % bks == 0
            and (num_heads * head_dim) % bks == 0 and cache_len % kernel.attn_block_k == 0 and cache_len > 0
            and (force_tokens == 0 or (pow2(m) and pow2(force_tokens, 1))))


def check_skip(names: Sequence[str]) -> tuple[str, ...]:
    """``names`` as ``expert_step``'s ``skip`` tuple, or a ValueError naming the phases it takes."""
    if not names or set(names) - set(PHASES):
        raise ValueError(f"skip {tuple(names)}: expected phase names from {'/'.join(PHASES)}")
    return tuple(names)


def _programs(kernel: StepKernel) -> int:
    if kernel.programs:
        return kernel.programs
    return int(getattr(jax.devices()[0], "core_count", 0) or 132)


@functools.partial(jax.jit, static_argnames=("num_heads", "kernel", "with_kv", "interpret", "spin_cap", "skip"))
def expert_step(
    x: Float[Array, "b t d"],
    weights: dict[str, Array],
    k_cache: Float[Array, "depth b s kv h"],
    v_cache: Float[Array, "depth b s kv h"],
    key_bias: Float[Array, "b s"],
    cos: Float[Array, "bt half"],
    sin: Float[Array, "bt half"],
    qk: Float[Array, "b depth d m"] | None = None,
    vo: Float[Array, "b depth m d"] | None = None,
    *,
    num_heads: int,
    new_bias: Float[Array, "b t t"] | None = None,
    adapter_rows: Float[Array, "b t"] | None = None,
    kernel: StepKernel = StepKernel(),
    with_kv: bool = False,
    interpret: bool | None = None,
    spin_cap: int = 20_000,
    skip: tuple[str, ...] = (),
) -> tuple[Array, ...]:
    """Every expert layer on the step's tokens ``x`` in one launch -> (``x`` after the last layer, before the
    final norm; ``[arrivals, timeouts]`` of the grid barriers, int32; with ``with_kv`` also the tokens' keys and
    values at every layer, ``[depth, b, t, kv, h]`` each).

    ``weights``: :func:`stack_weights` in ``kernel``'s layout; ``k_cache`` / ``v_cache``: the cached keys (RoPE'd)
    every token sees where ``key_bias`` is 0 (:data:`BIG_NEG` where masked); ``new_bias``: the same for the tokens'
    own keys (None: all visible, the later Euler steps' action tokens); ``cos`` / ``sin``: RoPE at the tokens'
    positions, rows ``b t``;
    ``qk`` / ``vo``: :func:`adapter_operands` (None: no force adapter), whose update goes to the rows where
    ``adapter_rows`` is 1 (None: every row). ``interpret=None``: Triton when lowered for CUDA, else Pallas'
    interpreter with one program. A broken barrier shows as timeouts > 0 (a spin gave up after ``spin_cap``
    reads) and arrivals below ``programs x phases_per_layer x depth``. ``skip``: names from :data:`PHASES` whose
    tiles are left out (their barriers kept), for timing the phases apart; the output is then meaningless."""
    if skip:
        check_skip(skip)
    b, t, d = x.shape
    depth, _, s, kvh, hd = k_cache.shape
    dd = weights["down"].shape[-2:]
    f = dd[1] if dd[0] == d else dd[0]  # the MLP width whichever way the down projection is stored
    want = {"qkv": (d, (num_heads + 2 * kvh) * hd), "out": (num_heads * hd, d), "gate_up": (d, 2 * f), "down": (f, d)}
    want = {k: (depth, *(v[::-1] if kernel.weights_nk else v)) for k, v in want.items()}
    shapes = {f"weights[{k!r}]": (weights[k].shape, want[k]) for k in WEIGHTS}
    shapes.update({"k_cache": (k_cache.shape, (depth, b, s, kvh, hd)), "v_cache": (v_cache.shape, k_cache.shape),
                   "key_bias": (key_bias.shape, (b, s)), "cos": (cos.shape, (b * t, hd // 2)),
                   "sin": (sin.shape, (b * t, hd // 2))})
    new_bias = jnp.zeros((b, t, t), F32) if new_bias is None else new_bias
    adapter_rows = jnp.ones((b, t), F32) if adapter_rows is None else adapter_rows
    shapes.update({"new_bias": (new_bias.shape, (b, t, t)), "adapter_rows": (adapter_rows.shape, (b, t))})
    if (qk is None) != (vo is None):
        raise ValueError("expert_step: qk and vo go together (both None: no force adapter)")
    nf = 0
    if qk is not None:
        mm = qk.shape[-1]
        nf = mm // num_heads
        shapes.update({"qk": (qk.shape, (b, depth, d, mm)), "vo": (vo.shape, (b, depth, mm, d))})
    bad = [f"{k} {tuple(g)} (expected {tuple(w)})" for k, (g, w) in shapes.items() if tuple(g) != tuple(w)]
    if bad or num_heads % kvh or (qk is not None and qk.shape[-1] % num_heads):
        raise ValueError(f"expert_step: {'; '.join(bad) or f'{num_heads} heads over {kvh} kv heads / qk columns'}")
    if not supported(b, t, d, f, num_heads, kvh, hd, s, nf, kernel):
        raise ValueError(f"expert_step: b={b}, t={t}, width={d}, mlp={f}, heads {num_heads}x{hd}, {s} cached keys, "
                         f"{nf} force tokens per head do not fit kernel {kernel} "
                         "(BN:BK:ABK:SPLITS:WARPS:STAGES:PROGRAMS[:SPLITK[:NK[:QBN]]]): need powers of two for t, "
                         "b x t, width / BN, the head size and heads x force tokens, half a head a multiple of QBN "
                         "(0: BN), the width / mlp a multiple of BN, the width of BK, mlp and heads x head size of "
                         "BK x SPLITK, the keys of ABK")
    splits = splits_used(kernel, s)
    dims = _Dims(b, num_heads, kvh, hd, nf, splits)
    m, dt = b * t, x.dtype
    out_shape = (jax.ShapeDtypeStruct((2, m, d), dt), jax.ShapeDtypeStruct((m, (num_heads + 2 * kvh) * hd), dt),
                 jax.ShapeDtypeStruct((b, num_heads, splits, t, hd), F32),
                 jax.ShapeDtypeStruct((b, num_heads, splits, 2, t), F32),
                 jax.ShapeDtypeStruct((m, num_heads * hd), dt), jax.ShapeDtypeStruct((m, f), dt),
                 jax.ShapeDtypeStruct((3, depth + 1, d // kernel.block_n, m), F32),
                 jax.ShapeDtypeStruct((kernel.split_k, m, d), F32),  # the split products' partials
                 jax.ShapeDtypeStruct((depth * 2 * (d // kernel.block_n),), F32),  # their arrivals per tile
                 jax.ShapeDtypeStruct((depth, m, 2 * kvh * hd) if with_kv else (1, 1, 1), dt),
                 jax.ShapeDtypeStruct((2,), F32))
    xs = jnp.zeros((2, m, d), dt).at[0].set(x.reshape(m, d))
    # the rows' sums of squares per column tile, [after out / after adapter / after down (the next layer's
    # input), layer, tile, row]: the input's go where the first layer's Q/K/V product reads them
    x_tiles = x.reshape(m, d // kernel.block_n, kernel.block_n).astype(F32)
    ss = jnp.zeros(out_shape[6].shape, F32).at[2, 0].set(jnp.sum(x_tiles * x_tiles, axis=2).T)
    operands = [xs, *(weights[k].astype(dt) for k in WEIGHTS), k_cache.astype(dt), v_cache.astype(dt),
                key_bias.astype(F32), new_bias.astype(F32), cos.astype(F32), sin.astype(F32),
                adapter_rows.reshape(m).astype(F32), ss, jnp.zeros(out_shape[8].shape, F32), jnp.zeros((2,), F32)]
    if qk is not None:
        operands += [qk.astype(dt), vo.astype(dt)]

    def call(interp: bool, *args):
        body = functools.partial(_kernel, cfg=kernel, dims=dims, with_kv=with_kv, sync=not interp, spin_cap=spin_cap,
                                 skip=skip)
        extra = {} if interp else {"compiler_params": triton_params(kernel.num_warps, kernel.num_stages)}
        # the rows in the name: a profile of denoise tells the first Euler step's launch from the later ones
        outs = pl.pallas_call(body, grid=(1 if interp else _programs(kernel),), out_shape=out_shape,
                              input_output_aliases={0: 0, 12: 6, 13: 8, 14: 10}, interpret=interp,
                              name=f"favla_expert_step_r{m}", **extra)(*args)
        return outs[0][depth % 2 if nf else 0], outs[10].astype(jnp.int32), outs[9]

    if interpret is None:
        y, cnt, kv = jax.lax.platform_dependent(*operands, cuda=lambda *o: call(False, *o),
                                                default=lambda *o: call(True, *o))
    else:
        y, cnt, kv = call(interpret, *operands)
    if not with_kv:
        return y.reshape(b, t, d), cnt
    kv = kv.reshape(depth, b, t, 2, kvh, hd)
    return y.reshape(b, t, d), cnt, kv[:, :, :, 0], kv[:, :, :, 1]
