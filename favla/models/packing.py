"""Fewer argument buffers per inference call: small normalisation parameters travel in one flat buffer.

A jitted call pays on the host for every argument buffer it is handed (pytree flattening, PJRT argument parsing and
buffer bookkeeping): about a microsecond each. The prepared ``favla_full`` tree has 667 buffers, and an H100
profile shows ``ParseArguments`` alone at 0.7 ms of a 9.4 ms prefill (docs/performance.md). About
half of those buffers are 1-D normalisation gains and biases. Their consumers are element-wise fusions, where a
static slice of a larger buffer costs nothing, so :func:`pack` moves them into one flat buffer per dtype and
:func:`unpack` (traced inside the jitted function) slices them back out. Matmul weights stay separate buffers:
XLA materialises a slice that feeds a GEMM as a copy (900 ``memcpy`` kernels per denoise with stacked weights).
"""

from __future__ import annotations

import math
from typing import Any, Callable

import jax
import jax.numpy as jnp

PyTree = Any


def is_norm_param(path: tuple, leaf: Any) -> bool:
    """The default selection: 1-D leaves under a normalisation layer (``*norm*`` or ``ln_*`` keys)."""
    if getattr(leaf, "ndim", None) != 1:
        return False
    keys = [str(getattr(k, "key", "")) for k in path]
    return any("norm" in k or k.startswith("ln_") for k in keys)


@jax.tree_util.register_pytree_node_class
class PackedParams:
    """A params tree with the selected leaves concatenated into one 1-D buffer per dtype.

    Children: ``kept`` (the other leaves, in tree order) and ``flat`` (dtype name -> buffer). The layout (the
    original tree structure and where each leaf lives) is static, so jit specialises on it like on a treedef."""

    def __init__(self, kept: tuple, flat: dict[str, Any], treedef: Any, layout: tuple) -> None:
        self.kept, self.flat, self.treedef, self.layout = kept, flat, treedef, layout

    def tree_flatten(self):
        return (self.kept, self.flat), (self.treedef, self.layout)

    @classmethod
    def tree_unflatten(cls, aux, children):
        return cls(*children, *aux)


def pack(tree: PyTree, select: Callable[[tuple, Any], bool] = is_norm_param) -> PackedParams:
    """Move the leaves for which ``select(path, leaf)`` holds into one flat buffer per dtype (a copy, made once)."""
    if isinstance(tree, PackedParams):
        return tree
    with_path, treedef = jax.tree_util.tree_flatten_with_path(tree)
    kept, layout = [], []
    parts: dict[str, list] = {}
    offsets: dict[str, int] = {}
    for path, leaf in with_path:
        if select(path, leaf):
            name = jnp.dtype(leaf.dtype).name
            off = offsets.get(name, 0)
            parts.setdefault(name, []).append(jnp.ravel(leaf))
            offsets[name] = off + math.prod(leaf.shape)
            layout.append((name, off, tuple(leaf.shape)))
        else:
            layout.append(len(kept))
            kept.append(leaf)
    flat = {name: jnp.concatenate(p) for name, p in parts.items()}
    return PackedParams(tuple(kept), flat, treedef, tuple(layout))


def unpack(params: PyTree | PackedParams) -> PyTree:
    """The original tree (static slices of the flat buffers: free inside a jitted function). A plain tree passes
    through unchanged."""
    if not isinstance(params, PackedParams):
        return params
    leaves = []
    for entry in params.layout:
        if isinstance(entry, int):
            leaves.append(params.kept[entry])
        else:
            name, off, shape = entry
            leaves.append(jax.lax.slice_in_dim(params.flat[name], off, off + math.prod(shape)).reshape(shape))
    return jax.tree_util.tree_unflatten(params.treedef, leaves)


def num_buffers(params: PyTree | PackedParams) -> int:
    """How many argument buffers a jitted call receives for ``params``."""
    return len(jax.tree_util.tree_leaves(params))
