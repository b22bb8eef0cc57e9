"""Learning-rate schedule and optimizer (AdamW + global-norm clipping), built from a ``TrainConfig``.

The optimizer only ever sees the TRAINABLE parameters (see ``favla.training.state``): frozen (LoRA base) weights get
no gradient, no optimizer state and no update, so they stay bit-identical and cost no Adam memory.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import optax

from favla.training.config import TrainConfig


def make_schedule(cfg: TrainConfig) -> optax.Schedule:
    """Linear warmup from ~0 to ``peak_lr`` over ``warmup_steps``, then cosine decay to ``end_lr``.

    The decay ends at ``decay_steps`` (default ``num_train_steps``); afterwards the rate stays at ``end_lr``.
    """
    # Start the warmup slightly above zero (openpi does peak/(warmup+1)) so that step 0 already moves the weights.
    init = cfg.peak_lr / (cfg.warmup_steps + 1) if cfg.warmup_steps > 0 else cfg.peak_lr
    return optax.warmup_cosine_decay_schedule(
        init_value=init,
        peak_value=cfg.peak_lr,
        warmup_steps=cfg.warmup_steps,
        decay_steps=cfg.resolved_decay_steps,
        end_value=cfg.end_lr,
    )


def make_optimizer(cfg: TrainConfig) -> optax.GradientTransformation:
    """Global-norm clip, Adam moments, decoupled weight decay: AdamW WITHOUT the final learning-rate scaling.

    The train step multiplies the result by ``-lr`` where ``lr = make_schedule(cfg)(step)`` is computed on the host
    and passed in as an argument. That is exactly ``optax.adamw`` (scale_by_adam -> add_decayed_weights ->
    scale_by_learning_rate), but keeps the schedule's constants out of the compiled program: runs that differ only
    in their schedule (length, peak, warmup) reuse one compilation from the persistent cache.

    ``cfg.ordered_reduction``: the clip takes the gradient norm from the train step (:func:`clip_by_given_norm`).
    """
    clip = clip_by_given_norm(cfg.clip_grad_norm) if cfg.ordered_reduction else optax.clip_by_global_norm(
        cfg.clip_grad_norm)
    return optax.chain(
        clip,
        optax.scale_by_adam(b1=cfg.b1, b2=cfg.b2, eps=1e-8),
        optax.add_decayed_weights(cfg.weight_decay),
    )


def clip_by_given_norm(max_norm: float) -> optax.GradientTransformationExtraArgs:
    """Global-norm clipping with the squared norm passed in (``update(..., grad_norm_squared=s)``) instead of
    computed here: the ordered step (``ordered_reduction``) computes it in a fixed order on every device, where a
    norm computed under GSPMD could be summed over sharded gradients by an all-reduce of its own order. Scales the
    gradients by ``max_norm / norm`` when ``norm >= max_norm``. Its state is ``optax.clip_by_global_norm``'s
    (``EmptyState``), so either optimizer restores the other's checkpoints."""

    def update_fn(updates, state, params=None, *, grad_norm_squared=None, **extra):
        del params, extra
        if grad_norm_squared is None:
            raise TypeError("clip_by_given_norm: update needs grad_norm_squared= (the ordered train step passes it)")
        norm = jnp.sqrt(jnp.asarray(grad_norm_squared, jnp.float32))
        clip = norm >= max_norm
        scale = max_norm / jnp.where(clip, norm, 1.0)  # no division by a zero norm in the unused branch
        updates = jax.tree.map(lambda g: jnp.where(clip, g * scale.astype(g.dtype), g), updates)
        return updates, state

    return optax.GradientTransformationExtraArgs(optax.init_empty_state, update_fn)
