"""Data-parallel and FSDP sharding through ``jax.sharding`` for any number of devices.

Mesh axes ``("batch", "fsdp")`` of shape ``(n_devices // fsdp_devices, fsdp_devices)``. The batch dimension of every
input is split over BOTH axes (every device gets ``batch_size / n_devices`` samples). Parameters (and the Adam
moments, which have the same shapes) are split along their largest dimension divisible by ``fsdp_devices`` over the
``fsdp`` axis and replicated over ``batch``; small arrays (< ``min_fsdp_size`` elements) stay replicated because
sharding them saves nothing and costs a collective each. With ``fsdp_devices == 1`` this is plain data parallelism.
XLA inserts the all-gathers / reduce-scatters from these annotations.
"""

from __future__ import annotations

from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

BATCH_AXIS = "batch"
FSDP_AXIS = "fsdp"
DATA_AXES = (BATCH_AXIS, FSDP_AXIS)


def make_mesh(fsdp_devices: int = 1, devices: list[jax.Device] | None = None) -> Mesh:
    """Mesh ``(batch, fsdp)`` over ``devices`` (default: all)."""
    devices = list(jax.devices()) if devices is None else list(devices)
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


def shard_batch(batch: Any, mesh: Mesh) -> Any:
    """Put a host batch (numpy or jax arrays) onto the mesh, split along the batch dimension."""
    n = mesh.devices.size
    leaves = jax.tree.leaves(batch)
    if leaves:
        b = leaves[0].shape[0]
        if b % n != 0:
            raise ValueError(f"batch_size: must be divisible by the number of devices ({n}), got {b}")
    return jax.tree.map(lambda x: jax.device_put(x, batch_sharding(mesh, np.ndim(x))), batch)
