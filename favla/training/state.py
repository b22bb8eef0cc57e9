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
from jax.sharding import Mesh, PartitionSpec as P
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
    *,
    ordered_mesh: Mesh | None = None,
) -> Callable[[TrainState, Any, Array], tuple[TrainState, dict[str, Array]]]:
    """Build ``train_step(state, batch, lr) -> (state, metrics)`` (un-jitted; the caller jits with shardings and
    donation of ``state``).

    ``loss_fn(params, rng, batch) -> (loss, metrics)``; ``tx`` produces the AdamW direction without the learning
    rate (``favla.training.optimizer.make_optimizer``) and the step applies ``-lr`` (the host-computed schedule
    value for ``state.step``). Returned metrics: the model's metrics plus ``loss``, ``grad_norm`` (global norm of the
    trainable gradients before clipping), ``param_norm`` and ``lr``.

    ``ordered_mesh``: the ordered step (``TrainConfig.ordered_reduction``, ``favla.training.reduction``) on this
    mesh. The loss and its gradient run in a ``shard_map`` over the mesh's data axes, each device on its rows of
    the batch with ``loss_fn(params, rng_d, rows, axis_name=DATA_AXES)`` returning its share of the loss and of
    every metric (``rng_d``: the step key folded with the device's mesh position); the shares, the gradients and
    the norms are summed in mesh order, so the step's arithmetic depends on the mesh shape only, not on how its
    devices are spread over processes. ``tx`` must then clip with the norm it is given
    (``make_optimizer`` of a config with ``ordered_reduction``: ``grad_norm_squared=``).
    """
    if ordered_mesh is not None:
        return _make_ordered_train_step(loss_fn, tx, ema_decay, ordered_mesh)

    def train_step(state: TrainState, batch: Any, lr: Array) -> tuple[TrainState, dict[str, Array]]:
        rng = jax.random.fold_in(state.rng, state.step)
        train_leaves, _ = split_leaves(state.params, state.trainable)

        def loss_of(leaves: list[Array]):
            return loss_fn(merge_leaves(state.params, state.trainable, leaves), rng, batch)

        (loss, metrics), grads = jax.value_and_grad(loss_of, has_aux=True)(train_leaves)
        new_state, new_leaves, lr = _apply_update(state, tx, ema_decay, train_leaves, grads, lr)
        out = dict(metrics)
        out.update(
            loss=loss,
            grad_norm=optax.tree.norm(grads),
            param_norm=optax.tree.norm(new_leaves),
            lr=lr,
        )
        return new_state, out

    return train_step


def _apply_update(state: TrainState, tx: optax.GradientTransformation, ema_decay: float | None,
                  train_leaves: list[Array], grads: list[Array], lr: Array,
                  **tx_args: Any) -> tuple[TrainState, list[Array], Array]:
    """The optimizer update, ``-lr`` scaled, and the EMA: ``(new state, new trainable leaves, lr)``."""
    updates, opt_state = tx.update(grads, state.opt_state, train_leaves, **tx_args)
    lr = jnp.asarray(lr, jnp.float32)
    new_leaves = optax.apply_updates(train_leaves, jax.tree.map(lambda u: -lr * u, updates))
    ema = state.ema
    if ema is not None:
        assert ema_decay is not None
        ema = jax.tree.map(lambda e, p: ema_decay * e + (1.0 - ema_decay) * p, ema, new_leaves)
    new_state = state.replace(
        step=state.step + 1,
        params=merge_leaves(state.params, state.trainable, new_leaves),
        opt_state=opt_state,
        ema=ema,
    )
    return new_state, new_leaves, lr


def _make_ordered_train_step(loss_fn: Callable[..., Any], tx: optax.GradientTransformation,
                             ema_decay: float | None, mesh: Mesh):
    """:func:`make_train_step` with ``ordered_mesh``: the gradient, loss and norm sums of
    ``favla.training.reduction``; the optimizer update and the EMA are elementwise and stay under GSPMD."""
    from favla.training import reduction
    from favla.training.sharding import DATA_AXES

    axes = DATA_AXES

    def train_step(state: TrainState, batch: Any, lr: Array) -> tuple[TrainState, dict[str, Array]]:
        rng = jax.random.fold_in(state.rng, state.step)
        trainable = state.trainable

        def local(params: PyTree, rng: jax.Array, rows: Any):
            # every device draws its own samples' noise, dropout and augmentation
            device_rng = jax.random.fold_in(rng, jax.lax.axis_index(axes))
            leaves, _ = split_leaves(params, trainable)

            def loss_of(ls: list[Array]):
                return loss_fn(merge_leaves(params, trainable, ls), device_rng, rows, axis_name=axes)

            (loss, metrics), grads = jax.value_and_grad(loss_of, has_aux=True)(leaves)
            grads = reduction.ordered_psum(grads, axes)
            names = sorted(metrics)
            loss, *values = reduction.ordered_scalars([loss, *(metrics[k] for k in names)], axes)
            return loss, dict(zip(names, values)), grads, reduction.sum_of_squares(grads)

        # parameters in whole on every device (GSPMD all-gathers FSDP shards: a copy), the batch split by rows
        loss, metrics, grads, grad_sq = jax.shard_map(
            local, mesh=mesh, in_specs=(P(), P(), P(axes)), out_specs=P(), check_vma=False,
        )(state.params, rng, batch)
        train_leaves, _ = split_leaves(state.params, trainable)
        new_state, new_leaves, lr = _apply_update(state, tx, ema_decay, train_leaves, grads, lr,
                                                  grad_norm_squared=grad_sq)
        # the new parameters gathered whole (a copy) and summed on every device in one order, whatever the FSDP split
        param_sq = jax.shard_map(reduction.sum_of_squares, mesh=mesh, in_specs=P(), out_specs=P(),
                                 check_vma=False)(new_leaves)
        out = dict(metrics)
        out.update(loss=loss, grad_norm=jnp.sqrt(grad_sq), param_norm=jnp.sqrt(param_sq), lr=lr)
        return new_state, out

    return train_step
