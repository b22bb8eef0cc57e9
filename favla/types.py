"""Typed containers shared by the model, the data pipeline, training and the policy runtime.

Shapes (``b`` batch; sizes come from the model config, never constants):

- ``images[name]``: float32 ``[b, h, w, 3]`` in [-1, 1]; ``image_masks[name]``: bool ``[b]`` (False = camera missing).
- ``state``: ``[b, state_dim]`` end-effector pose (x, y, z, roll, pitch, yaw) + gripper width, normalized.
- ``force_history``: ``[b, tau, 6]`` the last ``tau`` F/T readings at the frame rate (slow, VLM prefix).
- ``force_latest``: ``[b, tau_latest, 6]`` the most recent samples at the sensor rate (fast, action expert).
- ``tokenized_prompt``: int32 ``[b, max_token_len]`` with ``tokenized_prompt_mask`` bool ``[b, max_token_len]``.
- ``Batch.actions``: ``[b, horizon, action_dim]``; ``action_mask`` bool ``[b, horizon]`` is False where the chunk
  runs past the episode end; ``variance_target`` ``[b]`` in [0, 1]; ``future_force`` ``[b, horizon, 6]`` (TA-VLA).
- ``Batch.expert_obs``: None, or the observation the action expert reads (state, force windows; no images) when
  it is not the prefix's frame: a delayed-prefix batch (``TrainConfig.prefix_delay``) pairs the prefix of frame
  t - d (``obs``) with the expert inputs and action targets of frame t, as the runtime's later AE calls of a
  visual cycle do.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from jaxtyping import Array, Bool, Float, Int

PyTree = Any


@struct.dataclass
class Observation:
    """One (batched) observation, as the model consumes it."""

    images: dict[str, Float[Array, "b h w 3"]]
    image_masks: dict[str, Bool[Array, " b"]]
    state: Float[Array, "b s"]
    force_history: Float[Array, "b tau 6"]
    force_latest: Float[Array, "b tau_latest 6"]
    tokenized_prompt: Int[Array, "b l"]
    tokenized_prompt_mask: Bool[Array, "b l"]

    @property
    def batch_size(self) -> int:
        return int(self.state.shape[0])


@struct.dataclass
class Batch:
    """A training sample batch: observation plus supervision."""

    obs: Observation
    actions: Float[Array, "b horizon a"]
    action_mask: Bool[Array, "b horizon"]
    variance_target: Float[Array, " b"]
    future_force: Float[Array, "b horizon 6"]
    expert_obs: Observation | None = None
    # frames from the prefix's observation (``obs``) to the expert's (``expert_obs``) per sample, after the clamp at
    # the episode start; None = 0 (prefix and expert from one frame). Read with ModelConfig.prefix_age_embedding.
    prefix_delay: Int[Array, " b"] | None = None


class InputError(ValueError):
    """Raised for malformed model/policy inputs; the message names the field and the expected shape or range."""


def _check_array(name: str, x: Any, shape: tuple[int | None, ...], kind: str, finite: bool) -> None:
    if not hasattr(x, "shape") or not hasattr(x, "dtype"):
        raise InputError(f"{name}: expected an array of shape {_fmt(shape)}, got {type(x).__name__}")
    if len(x.shape) != len(shape) or any(e is not None and e != a for e, a in zip(shape, x.shape)):
        raise InputError(f"{name}: expected shape {_fmt(shape)}, got {tuple(x.shape)}")
    dtype = np.dtype(x.dtype) if not isinstance(x.dtype, np.dtype) else x.dtype
    ok = {
        "float": jnp.issubdtype(dtype, jnp.floating),
        "int": jnp.issubdtype(dtype, jnp.integer),
        "bool": dtype == np.bool_,
    }[kind]
    if not ok:
        raise InputError(f"{name}: expected a {kind} array, got dtype {dtype}")
    # Finite checks only on concrete arrays: inside jit the values are tracers and the check belongs to the caller.
    if finite and not isinstance(x, jax.core.Tracer) and not bool(np.all(np.isfinite(np.asarray(x)))):
        raise InputError(f"{name}: contains NaN or Inf")


def _fmt(shape: tuple[int | None, ...]) -> str:
    return "(" + ", ".join("?" if s is None else str(s) for s in shape) + ")"


def validate_observation(
    obs: Observation,
    *,
    camera_names: tuple[str, ...],
    image_size: tuple[int, int],
    state_dim: int,
    force_history_len: int,
    force_latest_len: int,
    max_token_len: int,
    force_dim: int = 6,
    vocab_size: int | None = None,
) -> None:
    """Check every field's shape, dtype and finiteness (and, given ``vocab_size``, that the prompt's token ids are
    in ``[0, vocab_size)``: an embedding lookup outside it gives NaN or wraps, silently); raise ``InputError``
    naming the first bad field. Value checks run on concrete arrays only (not on tracers inside ``jax.jit``)."""
    _check_array("state", obs.state, (None, state_dim), "float", True)  # first: it fixes the batch size b
    b = obs.state.shape[0]
    for name in camera_names:
        if name not in obs.images:
            raise InputError(f"images: missing camera {name!r}; expected cameras {list(camera_names)}")
        if name not in obs.image_masks:
            raise InputError(f"image_masks: missing camera {name!r}; expected cameras {list(camera_names)}")
        _check_array(f"images[{name!r}]", obs.images[name], (b, *image_size, 3), "float", True)
        _check_array(f"image_masks[{name!r}]", obs.image_masks[name], (b,), "bool", False)
    extra = set(obs.images) - set(camera_names)
    if extra:
        raise InputError(f"images: unexpected cameras {sorted(extra)}; expected {list(camera_names)}")
    _check_array("state", obs.state, (b, state_dim), "float", True)
    _check_array("force_history", obs.force_history, (b, force_history_len, force_dim), "float", True)
    _check_array("force_latest", obs.force_latest, (b, force_latest_len, force_dim), "float", True)
    _check_array("tokenized_prompt", obs.tokenized_prompt, (b, max_token_len), "int", False)
    if vocab_size is not None and not isinstance(obs.tokenized_prompt, jax.core.Tracer):
        ids = np.asarray(obs.tokenized_prompt)
        if ids.size and not (0 <= ids.min() and ids.max() < vocab_size):
            raise InputError(f"tokenized_prompt: token ids must be in [0, {vocab_size}) (the model's vocab_size), "
                             f"got min {ids.min()}, max {ids.max()}")
    _check_array("tokenized_prompt_mask", obs.tokenized_prompt_mask, (b, max_token_len), "bool", False)
