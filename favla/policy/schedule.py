"""Action-expert call schedule within a visual cycle.

n_t = max(1, ceil(ν̃_t · N_max)) AE calls per cycle (paper eq. "Adaptive Inference Frequency"), evenly spaced over
the cycle's C control steps: call j (0 ≤ j < n) runs at cycle offset floor(j · C / n). Offset 0 is always a call
(the chunk right after the prefill), and offsets are distinct because C / n ≥ 1.

Everything here is array-valued and batched over worlds so that a cycle's schedule is one boolean mask
``[b, C]`` computed inside the jitted prefill: no per-world Python loops, no shape that depends on ν̃.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int


def num_ae_calls(nu: Float[Array, " b"], n_max: int) -> Int[Array, " b"]:
    """n = max(1, ceil(ν̃ · N_max)), clipped to [1, N_max]; ν̃ is clipped to [0, 1] first (NaN counts as 0).

    The tiny epsilon guards against float round-up (e.g. 0.5 · 4 computed as 2.0000002 must stay 2): a ν̃ that
    is a hair above a boundary k/N_max by float error alone is not a reason to schedule one more call.
    """
    nu = jnp.nan_to_num(jnp.asarray(nu, jnp.float32), nan=0.0)
    nu = jnp.clip(nu, 0.0, 1.0)
    n = jnp.ceil(nu * n_max - 1e-5).astype(jnp.int32)
    return jnp.clip(n, 1, n_max)


def call_mask(n: Int[Array, " b"], cycle_length: int, max_calls: int) -> Bool[Array, "b c"]:
    """mask[b, s] is True iff world b runs the AE at cycle offset s (n[b] calls at floor(j·C/n[b]), j < n[b]).

    ``max_calls`` is the static upper bound on n (N_max or the static n) so shapes never depend on values.
    """
    n = jnp.clip(jnp.asarray(n, jnp.int32), 1, cycle_length)
    j = jnp.arange(max_calls, dtype=jnp.int32)[None, :]  # [1, J]
    offsets = (j * cycle_length) // n[:, None]  # [b, J]
    valid = j < n[:, None]
    s = jnp.arange(cycle_length, dtype=jnp.int32)[None, None, :]  # [1, 1, C]
    return jnp.any(valid[..., None] & (offsets[..., None] == s), axis=1)


def call_offsets_np(n: int, cycle_length: int) -> list[int]:
    """Reference (pure Python) offsets of the n calls in a cycle of ``cycle_length`` steps; used in docs/tests."""
    n = max(1, min(int(n), cycle_length))
    return [(j * cycle_length) // n for j in range(n)]


def num_ae_calls_np(nu: np.ndarray, n_max: int) -> np.ndarray:
    """NumPy twin of :func:`num_ae_calls` (for host-side analysis, e.g. re-deriving n from recorded ν̃)."""
    nu = np.clip(np.nan_to_num(np.asarray(nu, np.float32), nan=0.0), 0.0, 1.0)
    return np.clip(np.ceil(nu * n_max - 1e-5).astype(np.int32), 1, n_max)
