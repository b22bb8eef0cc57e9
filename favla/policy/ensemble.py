"""Temporal ensemble (ACT) over overlapping action chunks, as a jitted buffer batched over worlds.

A chunk predicted at control step k covers steps k .. k+E-1 (E = execution horizon ≤ H). At step t every stored
chunk with k ≤ t < k+E holds a prediction for t; the executed action is their weighted mean with ACT's weights
w_i = exp(-m · i), i = 0 for the OLDEST covering prediction (NOTES.md §3), normalized by Σ w. With the ensemble off
the newest covering chunk's action is executed.

Storage: S = E slots per world; a chunk predicted at step k goes to slot k mod S. At most one chunk is predicted per
control step, and the chunk that previously occupied slot k mod S was predicted at k - S or earlier, so it expired
(its last covered step is ≤ k - 1) — a slot is never overwritten while still live.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct
from jaxtyping import Array, Bool, Float, Int

_NEVER = -(2**30)  # start step of an empty slot: covers nothing


@struct.dataclass
class EnsembleBuffer:
    """Chunk predictions per world: ``preds [b, S, E, a]`` and their start steps ``start [b, S]``."""

    preds: Float[Array, "b s e a"]
    start: Int[Array, "b s"]

    @property
    def horizon(self) -> int:
        return int(self.preds.shape[2])


def init_buffer(batch_size: int, horizon: int, action_dim: int) -> EnsembleBuffer:
    """Empty buffer for ``batch_size`` worlds, execution horizon ``horizon`` (= number of slots)."""
    return EnsembleBuffer(
        preds=jnp.zeros((batch_size, horizon, horizon, action_dim), jnp.float32),
        start=jnp.full((batch_size, horizon), _NEVER, jnp.int32),
    )


def insert(
    buf: EnsembleBuffer, chunk: Float[Array, "b h a"], mask: Bool[Array, " b"], t: Int[Array, ""]
) -> EnsembleBuffer:
    """Store ``chunk`` (predicted at control step ``t``; its first E actions) for the worlds where ``mask``."""
    e = buf.horizon
    slot = jnp.asarray(t, jnp.int32) % e
    chunk = chunk[:, :e].astype(jnp.float32)
    old = buf.preds[:, slot]
    new_preds = buf.preds.at[:, slot].set(jnp.where(mask[:, None, None], chunk, old))
    new_start = buf.start.at[:, slot].set(jnp.where(mask, jnp.asarray(t, jnp.int32), buf.start[:, slot]))
    return EnsembleBuffer(preds=new_preds, start=new_start)


def ensemble_weights(
    start: Int[Array, "b s"], t: Int[Array, ""], horizon: int, m: float
) -> tuple[Float[Array, "b s"], Int[Array, "b s"]]:
    """Unnormalized ACT weights per slot at step ``t`` (0 for slots not covering t) and the action index t - k."""
    idx = jnp.asarray(t, jnp.int32) - start
    valid = (idx >= 0) & (idx < horizon)
    # rank 0 = oldest covering prediction; start steps of live slots are distinct (≤ 1 chunk per step).
    older = valid[:, None, :] & (start[:, None, :] < start[:, :, None])  # [b, i, j]: j older than i
    rank = jnp.sum(older, axis=-1)
    w = jnp.where(valid, jnp.exp(-m * rank.astype(jnp.float32)), 0.0)
    return w, jnp.clip(idx, 0, horizon - 1)


def act(
    buf: EnsembleBuffer, t: Int[Array, ""], *, m: float, temporal_ensemble: bool
) -> tuple[Float[Array, "b a"], Int[Array, " b"]]:
    """The action for control step ``t`` per world, and how many chunks covered it (0 = none; action is 0)."""
    w, idx = ensemble_weights(buf.start, t, buf.horizon, m)
    covered = w > 0
    count = jnp.sum(covered, axis=-1).astype(jnp.int32)
    # per-slot prediction for step t: preds[b, s, idx[b, s]]
    per_slot = jnp.take_along_axis(buf.preds, idx[:, :, None, None], axis=2)[:, :, 0]  # [b, s, a]
    if temporal_ensemble:
        wsum = jnp.sum(w, axis=-1, keepdims=True)
        a = jnp.sum(w[..., None] * per_slot, axis=1) / jnp.maximum(wsum, 1e-12)
    else:
        newest = jnp.argmax(jnp.where(covered, buf.start, _NEVER), axis=-1)
        a = jnp.take_along_axis(per_slot, newest[:, None, None], axis=1)[:, 0]
    return jnp.where(count[:, None] > 0, a, 0.0), count


insert_jit = jax.jit(insert)
act_jit = jax.jit(act, static_argnames=("m", "temporal_ensemble"))
