"""Train state and the jitted train step.

The train state is a pytree: ``step`` (int32 scalar), ``rng`` (the run's base PRNG key, uint32[2]), ``params`` (the
full parameter tree, float32), ``opt_state`` (optax state over the TRAINABLE leaves only) and ``ema`` (EMA of the
trainable leaves, or None). Which leaves are trainable is a static per-leaf mask (``trainable``) taken from
``favla.models.model.trainable_mask``: with LoRA the pre-trained base weights are frozen.

Frozen leaves are never differentiated, updated or decayed: the step rebuilds the parameter tree from the updated
trainable leaves and the untouched frozen leaves, so frozen weights stay bit-identical (adding a zero update would
flip -0.0 to +0.0) and need neither gradient nor Adam memory.

Randomness: step ``s`` uses ``fold_in(rng, s)``. Together with a data order that is a pure function of
(seed, step), a run resumed from a checkpoint at step ``k`` reproduces the uninterrupted run exactly.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import optax
from flax import struct
from jaxtyping import Array, Float, PyTree

LossFn = Callable[[PyTree, jax.Array, Any], tuple[Float[Array, ""], dict[str, Array]]]


@struct.dataclass
class TrainState:
    step: jax.Array
    rng: jax.Array
    params: PyTree
    opt_state: PyTree
    ema: PyTree | None
    trainable: tuple[bool, ...] = struct.field(pytree_node=False)

    def inference_params(self) -> PyTree:
        """Parameters for evaluation: the EMA weights when EMA is on, else the current weights."""
        if self.ema is None:
            return self.params
        return merge_leaves(self.params, self.trainable, self.ema)


def split_leaves(params: PyTree, trainable: tuple[bool, ...]) -> tuple[list[Array], list[Array]]:
    """(trainable leaves, frozen leaves), each in tree-flatten order."""
    leaves = jax.tree.leaves(params)
    if len(leaves) != len(trainable):
        raise ValueError(f"trainable mask has {len(trainable)} entries but params have {len(leaves)} leaves")
    return [x for x, m in zip(leaves, trainable) if m], [x for x, m in zip(leaves, trainable) if not m]


def merge_leaves(params: PyTree, trainable: tuple[bool, ...], train_leaves: list[Array]) -> PyTree:
    """``params`` with its trainable leaves replaced by ``train_leaves`` (frozen leaves taken from ``params``)."""
    leaves, treedef = jax.tree.flatten(params)
    it = iter(train_leaves)
    out = [next(it) if m else x for x, m in zip(leaves, trainable)]
    return jax.tree.unflatten(treedef, out)


def mask_to_tuple(params: PyTree, mask_tree: PyTree) -> tuple[bool, ...]:
    """Flatten a bool pytree with the same structure as ``params`` into a static per-leaf tuple."""
    treedef = jax.tree.structure(params)
    flat = treedef.flatten_up_to(mask_tree)
    return tuple(bool(m) for m in flat)


def init_train_state(
    params: PyTree, trainable: tuple[bool, ...], tx: optax.GradientTransformation, rng: jax.Array, use_ema: bool
) -> TrainState:
    """A fresh train state at step 0 (jit-able: ``jax.jit(init_train_state, static_argnums=(1, 2, 4))``)."""
    train_leaves, _ = split_leaves(params, trainable)
    return TrainState(
        step=jnp.zeros((), jnp.int32),
        rng=rng,
        params=params,
        opt_state=tx.init(train_leaves),
        ema=[jnp.array(x, copy=True) for x in train_leaves] if use_ema else None,
        trainable=trainable,
    )


def make_train_step(
    loss_fn: LossFn,
    tx: optax.GradientTransformation,
    ema_decay: float | None,
) -> Callable[[TrainState, Any, Array], tuple[TrainState, dict[str, Array]]]:
    """Build ``train_step(state, batch, lr) -> (state, metrics)`` (un-jitted; the caller jits with shardings and
    donation of ``state``).

    ``loss_fn(params, rng, batch) -> (loss, metrics)``; ``tx`` produces the AdamW direction without the learning
    rate (``favla.training.optimizer.make_optimizer``) and the step applies ``-lr`` (the host-computed schedule
    value for ``state.step``). Returned metrics: the model's metrics plus ``loss``, ``grad_norm`` (global norm of the
    trainable gradients before clipping), ``param_norm`` and ``lr``.
    """

    def train_step(state: TrainState, batch: Any, lr: Array) -> tuple[TrainState, dict[str, Array]]:
        rng = jax.random.fold_in(state.rng, state.step)
        train_leaves, _ = split_leaves(state.params, state.trainable)

        def loss_of(leaves: list[Array]):
            return loss_fn(merge_leaves(state.params, state.trainable, leaves), rng, batch)

        (loss, metrics), grads = jax.value_and_grad(loss_of, has_aux=True)(train_leaves)
        updates, opt_state = tx.update(grads, state.opt_state, train_leaves)
        lr = jnp.asarray(lr, jnp.float32)
        new_leaves = optax.apply_updates(train_leaves, jax.tree.map(lambda u: -lr * u, updates))
        ema = state.ema
        if ema is not None:
            assert ema_decay is not None
            ema = jax.tree.map(lambda e, p: ema_decay * e + (1.0 - ema_decay) * p, ema, new_leaves)
        out = dict(metrics)
        out.update(
            loss=loss,
            grad_norm=optax.tree.norm(grads),
            param_norm=optax.tree.norm(new_leaves),
            lr=lr,
        )
        new_state = state.replace(
            step=state.step + 1,
            params=merge_leaves(state.params, state.trainable, new_leaves),
            opt_state=opt_state,
            ema=ema,
        )
        return new_state, out

    return train_step
