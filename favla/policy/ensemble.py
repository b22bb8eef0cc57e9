"""Temporal ensemble (ACT) over overlapping action chunks, as a jitted buffer batched over worlds.

A chunk predicted at control step k covers steps k .. k+E-1 (E = execution horizon ≤ H). At step t every stored
chunk with k ≤ t < k+E holds a prediction for t. Which of them are blended, and with which weights, is the
ensemble ``mode`` (:data:`MODES`):

- ``"act"``: all covering chunks, ACT's weights w_i = exp(-m · i) with i = 0 for the OLDEST,
  normalized by Σ w. At N AE calls per cycle a step blends about N · E / C chunks.
- ``"newest"``: all covering chunks, i = 0 for the NEWEST (the latest re-plan weighs most).
- ``"cycles"``: one chunk per visual cycle, the newest of that cycle's calls (a later call of a cycle replaces the
  earlier ones: same prefix, fresher state and force), blended across cycles with ACT's oldest-first weights. The
  cycle of a chunk predicted at step k is k // C (C = ``cycle_length``).
- ``"none"``: the newest covering chunk alone.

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
MODES = ("act", "newest", "cycles", "none")


def check_mode(mode: str, cycle_length: int | None = None) -> None:
    """Raise ``ValueError`` naming the field for an unknown ``mode`` (or ``"cycles"`` without a cycle length)."""
    if mode not in MODES:
        raise ValueError(f"ensemble: expected one of {list(MODES)}, got {mode!r}")
    if mode == "cycles" and (cycle_length is None or cycle_length < 1):
        raise ValueError(f"ensemble='cycles' needs the visual cycle length (an integer >= 1), got {cycle_length!r}")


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
    start: Int[Array, "b s"], t: Int[Array, ""], horizon: int, m: float, mode: str = "act",
    cycle_length: int | None = None,
) -> tuple[Float[Array, "b s"], Int[Array, "b s"]]:
    """Unnormalized weights per slot at step ``t`` under ``mode`` (0 for slots that do not take part) and the action
    index t - k. ``"none"`` gives weight 1 to the newest covering slot."""
    check_mode(mode, cycle_length)
    idx = jnp.asarray(t, jnp.int32) - start
    valid = (idx >= 0) & (idx < horizon)
    # start steps of live slots are distinct (≤ 1 chunk per step); older[b, i, j]: slot j covers t and is older than i
    older = valid[:, None, :] & (start[:, None, :] < start[:, :, None])
    if mode == "cycles":
        # a covering slot drops out when a newer covering slot was predicted in the same cycle
        same = (start[:, None, :] // cycle_length) == (start[:, :, None] // cycle_length)
        newer_same = valid[:, None, :] & same & (start[:, None, :] > start[:, :, None])
        valid = valid & ~jnp.any(newer_same, axis=-1)
        older = valid[:, None, :] & (start[:, None, :] < start[:, :, None])
    if mode == "none":
        newest = jnp.argmax(jnp.where(valid, start, _NEVER), axis=-1)
        w = jnp.where(valid & (jnp.arange(start.shape[1])[None] == newest[:, None]), 1.0, 0.0)
        return w, jnp.clip(idx, 0, horizon - 1)
    if mode == "newest":
        rank = jnp.sum(valid[:, None, :] & (start[:, None, :] > start[:, :, None]), axis=-1)  # newer than i
    else:
        rank = jnp.sum(older, axis=-1)  # covering slots older than i
    w = jnp.where(valid, jnp.exp(-m * rank.astype(jnp.float32)), 0.0)
    return w, jnp.clip(idx, 0, horizon - 1)


def act(
    buf: EnsembleBuffer, t: Int[Array, ""], *, m: float, mode: str = "act", cycle_length: int | None = None
) -> tuple[Float[Array, "b a"], Int[Array, " b"]]:
    """The action for control step ``t`` per world, and how many chunks cover it (0 = none; the action is then 0).
    ``count`` counts every covering chunk, whichever ``mode`` blends."""
    w, idx = ensemble_weights(buf.start, t, buf.horizon, m, mode, cycle_length)
    i = jnp.asarray(t, jnp.int32) - buf.start
    count = jnp.sum((i >= 0) & (i < buf.horizon), axis=-1).astype(jnp.int32)
    # per-slot prediction for step t: preds[b, s, idx[b, s]]
    per_slot = jnp.take_along_axis(buf.preds, idx[:, :, None, None], axis=2)[:, :, 0]  # [b, s, a]
    wsum = jnp.sum(w, axis=-1, keepdims=True)
    # slots left out contribute exactly nothing (not 0 * x, which is NaN for a non-finite x)
    a = jnp.sum(jnp.where(w[..., None] > 0, w[..., None] * per_slot, 0.0), axis=1) / jnp.maximum(wsum, 1e-12)
    return jnp.where(count[:, None] > 0, a, 0.0), count


insert_jit = jax.jit(insert)
act_jit = jax.jit(act, static_argnames=("m", "mode", "cycle_length"))
