"""Data-parallel and FSDP sharding through ``jax.sharding`` for any number of devices.

Mesh axes ``("batch", "fsdp")`` of shape ``(n_devices // fsdp_devices, fsdp_devices)``. The batch dimension of every
input is split over BOTH axes (every device gets ``batch_size / n_devices`` samples). Parameters (and the Adam
moments, which have the same shapes) are split along their largest dimension divisible by ``fsdp_devices`` over the
``fsdp`` axis and replicated over ``batch``; small arrays (< ``min_fsdp_size`` elements) stay replicated because
sharding them saves nothing and costs a collective each. With ``fsdp_devices == 1`` this is plain data parallelism.
XLA inserts the all-gathers / reduce-scatters from these annotations.

Several processes (``favla.training.distributed``): the mesh holds every process's devices, ordered by process, so
each process's devices take one contiguous block of the batch, rows :func:`process_rows`; each process loads only
those rows and :func:`shard_batch` assembles the global batch from them
(``jax.make_array_from_process_local_data``). N processes of M devices thus run the same sharded program, on the
same global batch, as one process of N * M devices.
"""

from __future__ import annotations

from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P
from jaxtyping import PyTree

BATCH_AXIS = "batch"
FSDP_AXIS = "fsdp"
DATA_AXES = (BATCH_AXIS, FSDP_AXIS)


def make_mesh(fsdp_devices: int = 1, devices: list[jax.Device] | None = None) -> Mesh:
    """Mesh ``(batch, fsdp)`` over ``devices`` (default: all, of every process), ordered by (process, id): an
    FSDP group of at most one process's device count stays within that process, and each process's share of the
    batch is one contiguous block of rows (:func:`process_rows`)."""
    devices = list(jax.devices()) if devices is None else list(devices)
    devices.sort(key=lambda d: (d.process_index, d.id))
    n = len(devices)
    if fsdp_devices <= 0 or n % fsdp_devices != 0:
        raise ValueError(f"fsdp_devices: must divide the number of devices ({n}), got {fsdp_devices}")
    return Mesh(np.asarray(devices).reshape(n // fsdp_devices, fsdp_devices), DATA_AXES)


def replicated(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, P())


def fsdp_spec(shape: tuple[int, ...], fsdp_size: int, min_fsdp_size: int = 4096) -> P:
    """Partition spec for one parameter: its largest axis divisible by ``fsdp_size`` goes to the fsdp axis."""
    if fsdp_size == 1 or len(shape) == 0 or int(np.prod(shape)) < min_fsdp_size:
        return P()
    order = sorted(range(len(shape)), key=lambda i: shape[i], reverse=True)
    for i in order:
        if shape[i] % fsdp_size == 0:
            spec = [None] * len(shape)
            spec[i] = FSDP_AXIS
            return P(*spec)
    return P()


def state_shardings(abstract_tree: Any, mesh: Mesh, min_fsdp_size: int = 4096) -> Any:
    """NamedShardings for a pytree of arrays / ShapeDtypeStructs (params, optimizer state, train state)."""
    fsdp = mesh.shape[FSDP_AXIS]
    return jax.tree.map(
        lambda x: NamedSharding(mesh, fsdp_spec(tuple(x.shape), fsdp, min_fsdp_size)), abstract_tree
    )


def batch_sharding(mesh: Mesh, ndim: int) -> NamedSharding:
    """Leading (batch) dimension over all devices, the rest replicated."""
    return NamedSharding(mesh, P(DATA_AXES, *([None] * (ndim - 1))))


def batch_shardings(abstract_batch: Any, mesh: Mesh) -> Any:
    return jax.tree.map(lambda x: batch_sharding(mesh, len(x.shape)), abstract_batch)


def process_rows(mesh: Mesh, global_batch_size: int) -> tuple[int, int]:
    """``(start, stop)``: the rows of a global batch of ``global_batch_size`` that this process's devices hold
    (all of them on one process). Raises ``ValueError`` when the batch does not split over the devices or this
    process's rows are not one block (a mesh not built by :func:`make_mesh`)."""
    n = mesh.devices.size
    if global_batch_size % n:
        raise ValueError(f"batch_size: must be divisible by the number of devices ({n}), got {global_batch_size}")
    index_map = batch_sharding(mesh, 1).addressable_devices_indices_map((global_batch_size,))
    blocks = sorted({(s[0].start or 0, global_batch_size if s[0].stop is None else s[0].stop)
                     for s in index_map.values()})
    for (_, stop), (start, _) in zip(blocks, blocks[1:]):
        if stop != start:
            raise ValueError(f"mesh: process {jax.process_index()}'s devices hold rows {blocks} of the batch, not one "
                             "block; build the mesh with favla.training.sharding.make_mesh")
    return blocks[0][0], blocks[-1][1]


def shard_batch(batch: PyTree, mesh: Mesh, *, global_batch_size: int | None = None) -> PyTree:
    """Put a batch (numpy or jax arrays, leading dimension = samples) onto the mesh, split along that dimension.

    ``global_batch_size`` None: ``batch`` is the whole global batch (on several processes each puts its
    :func:`process_rows`). Given: ``batch`` holds only this process's rows (:func:`process_rows`) of a global
    batch of that size, as the loader of a multi-process run yields them. Arrays already on the mesh pass
    through."""
    leaves = jax.tree.leaves(batch)
    if not leaves:
        return batch
    b = leaves[0].shape[0] if global_batch_size is None else int(global_batch_size)
    lo, hi = process_rows(mesh, b)
    local_given = global_batch_size is not None
    multi = jax.process_count() > 1

    def put(x):
        sharding = batch_sharding(mesh, np.ndim(x))
        if isinstance(x, jax.Array) and not x.is_fully_addressable:
            return jax.device_put(x, sharding)
        if not multi:
            return jax.device_put(x, sharding)
        local = np.asarray(x) if local_given else np.asarray(x)[lo:hi]
        if local.shape[0] != hi - lo:
            raise ValueError(f"batch: process {jax.process_index()} holds {local.shape[0]} rows, its devices take "
                             f"rows {lo}..{hi - 1} of {b}")
        return jax.make_array_from_process_local_data(sharding, local, (b, *local.shape[1:]))

    return jax.tree.map(put, batch)
