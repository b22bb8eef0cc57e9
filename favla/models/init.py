"""Parameter-initialisation primitives shared by every module.

Why not just ``jax.random.normal`` per leaf: on CPU, every distinct parameter shape costs one XLA compile of the RNG
(seconds each on a loaded 2-core machine; ``init_params`` of a tiny model took minutes). So when ``init_params`` is
called eagerly (concrete key) the numbers come from NumPy's PCG64 seeded by the leaf's JAX key and are put on the
device once; under ``jax.jit`` (traced key) the same functions use ``jax.random``. Both are deterministic functions of
the key, but the two paths give different (equally distributed) values.
"""

from __future__ import annotations

import contextlib
import contextvars

import jax
import jax.numpy as jnp
import numpy as np

_EAGER = contextvars.ContextVar("favla_init_eager", default=False)


@contextlib.contextmanager
def mode_for(rng: jax.Array):
    """Select the eager (NumPy) path when ``rng`` is concrete, the jax.random path when it is traced."""
    token = _EAGER.set(not isinstance(rng, jax.core.Tracer))
    try:
        yield
    finally:
        _EAGER.reset(token)


def normal(rng: jax.Array, shape: tuple[int, ...], fan_in: float, dtype) -> jax.Array:
    """N(0, 1/fan_in) of ``shape`` in ``dtype``."""
    if _EAGER.get() and not isinstance(rng, jax.core.Tracer):
        seed = np.asarray(jax.random.key_data(rng)).astype(np.uint64).ravel().tolist()
        x = np.random.default_rng(seed).standard_normal(shape, dtype=np.float32) / np.float32(np.sqrt(fan_in))
        # device_put, not jnp.asarray: the latter runs (and compiles, once per shape) an identity program
        return jax.device_put(x.astype(jnp.dtype(dtype)))
    return (jax.random.normal(rng, shape, jnp.float32) / jnp.sqrt(float(fan_in))).astype(dtype)


def full(shape: tuple[int, ...], value: float, dtype) -> jax.Array:
    if _EAGER.get():
        return jax.device_put(np.full(shape, value, dtype=jnp.dtype(dtype)))
    return jnp.full(shape, value, dtype)


def zeros(shape: tuple[int, ...], dtype) -> jax.Array:
    return full(shape, 0.0, dtype)


def ones(shape: tuple[int, ...], dtype) -> jax.Array:
    return full(shape, 1.0, dtype)
