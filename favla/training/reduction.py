"""Ordered cross-device reductions: the same sums, bit for bit, on any process layout (``ordered_reduction``).

Under plain GSPMD the train step's sums over the batch (the loss's numerator and mask count, every gradient, the
grad-norm and param-norm sums over FSDP shards) become all-reduces that XLA inserts, and the collective library
picks their summation order. XLA's in-process CPU all-reduce adds the devices' partial sums in rank order
(0 + 1 + ... + 7); gloo's ring all-reduce, which carries them once the devices span several processes, splits the
buffer into one chunk per rank and accumulates chunk ``c`` around the ring from rank ``c - 1`` down to rank ``c``
(measured: ``docs/training.md``). Float addition is not associative, so 2 processes x 4 devices and 1 x 8 round
differently (about one float32 ulp per step) although every device computes the same partial sums.

Here the collectives only copy: inside a ``shard_map`` over the mesh's data axes every device computes the
partial sums of its rows, an all-to-all hands each device one chunk of everybody's partial gradient (a
reduce-scatter's traffic, no arithmetic), the device adds the chunks in a fixed pairwise order of the mesh
positions (:func:`fixed_sum`), and an all-gather copies the sums back to every device. Scalars (loss terms,
counts) are all-gathered and added the same way. The arithmetic is then a function of the mesh shape alone: N
processes of M devices give what one process of N * M devices gives, whatever the collective library's algorithm.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp
from jaxtyping import Array

from favla.training.sharding import DATA_AXES

AxisName = str | tuple[str, ...]


def fixed_sum(rows: Sequence[Array]) -> Array:
    """``rows[0] + rows[1] + ...`` added pairwise in a fixed tree (neighbours first: ``(r0 + r1) + (r2 + r3)``):
    the same order, hence the same rounding, whatever produced the rows."""
    rows = list(rows)
    if not rows:
        raise ValueError("fixed_sum: nothing to add")
    while len(rows) > 1:
        paired = [rows[i] + rows[i + 1] for i in range(0, len(rows) - 1, 2)]
        rows = paired + ([rows[-1]] if len(rows) % 2 else [])
    return rows[0]


def axis_size(axis_name: AxisName) -> int:
    """Devices along ``axis_name`` (a name or a tuple of names) inside a ``shard_map``."""
    return int(jax.lax.axis_size(axis_name))


def ordered_scalars(values: Sequence[Array], axis_name: AxisName = DATA_AXES) -> list[Array]:
    """Inside a ``shard_map``: each of ``values`` (float32 scalars, this device's part) summed over the devices of
    ``axis_name`` in mesh order (one all-gather of all of them, then :func:`fixed_sum`); the same on every
    device."""
    if not values:
        return []
    v = jnp.stack([jnp.asarray(x, jnp.float32) for x in values])
    g = jax.lax.all_gather(v, axis_name)  # [n_devices, k] in mesh order, an exact copy
    total = fixed_sum([g[i] for i in range(g.shape[0])])
    return [total[i] for i in range(len(values))]


def ordered_psum(tree: Any, axis_name: AxisName = DATA_AXES) -> Any:
    """Inside a ``shard_map``: the sum over the devices of ``axis_name`` of every leaf of ``tree`` (this device's
    partial sums), added in mesh order; the same array on every device.

    The leaves of one dtype travel as one flat buffer: padded to a multiple of the device count ``n`` and cut
    into ``n`` chunks, an all-to-all gives device ``k`` chunk ``k`` of every device's buffer, it adds them with
    :func:`fixed_sum`, and an all-gather assembles the summed chunks. Traffic and memory are an all-reduce's
    (reduce-scatter + all-gather); only copies cross devices."""
    leaves, treedef = jax.tree.flatten(tree)
    n = axis_size(axis_name)
    out: list[Array | None] = [None] * len(leaves)
    by_dtype: dict[Any, list[int]] = {}
    for i, x in enumerate(leaves):
        by_dtype.setdefault(jnp.dtype(x.dtype), []).append(i)
    for idx in by_dtype.values():
        flat = jnp.concatenate([jnp.ravel(leaves[i]) for i in idx])
        size = flat.shape[0]
        pad = -size % n
        if pad:
            flat = jnp.concatenate([flat, jnp.zeros((pad,), flat.dtype)])
        chunks = jax.lax.all_to_all(flat.reshape(n, -1), axis_name, 0, 0, tiled=True)  # row j: device j's chunk
        mine = fixed_sum([chunks[j] for j in range(n)])
        summed = jax.lax.all_gather(mine, axis_name, tiled=True)[:size]
        offset = 0
        for i in idx:
            x = leaves[i]
            out[i] = summed[offset:offset + x.size].reshape(x.shape)
            offset += x.size
    return jax.tree.unflatten(treedef, out)


def sum_of_squares(leaves: Sequence[Array]) -> Array:
    """``sum(x ** 2)`` over all of ``leaves`` (float32), leaf by leaf in order: on arrays every device holds whole
    (after :func:`ordered_psum`, or all-gathered) it is the same everywhere and needs no collective."""
    if not leaves:
        return jnp.zeros((), jnp.float32)
    return fixed_sum([jnp.sum(jnp.square(x.astype(jnp.float32))) for x in leaves])


__all__ = ["AxisName", "axis_size", "fixed_sum", "ordered_psum", "ordered_scalars", "sum_of_squares"]
