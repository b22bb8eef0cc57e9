"""Checkpoint → fast–slow policy: the glue between training's checkpoints, the data transform and the model.

``load_policy_parts(ckpt_dir)`` loads params, model config and norm stats ONCE
(``favla.training.checkpoint.load_for_inference``); ``parts.make(runtime_cfg, instruction=..., action_limits=...)``
then builds a :class:`~favla.policy.runtime.FastSlowPolicy` for any setting without reloading or recompiling:

- observations: ``favla.data.transforms.ObservationBuilder(model_cfg, norm_stats)`` in its streaming form (the same
  transform as training: resize, [-1, 1] images, force windows, z-scoring, tokenization);
- actions: unnormalized with the checkpoint's ``norm_stats["actions"]`` (affine, derived through the public
  ``favla.data.normalize.unnormalize`` so both normalization modes work).
"""

from __future__ import annotations

import dataclasses
import os
from typing import Any

import jax.numpy as jnp
import numpy as np

from favla.policy.config import RuntimeConfig
from favla.policy.runtime import FastSlowPolicy, PolicyModel
from favla.types import Observation


@dataclasses.dataclass(frozen=True)
class _Prefill:
    """``prefill`` of favla.models.model with its config (and ``ImplConfig``, None = the default) bound; equal
    (and hashable) by config, so two checkpoints of the same architecture share one compiled runtime."""

    cfg: Any
    impl: Any = None

    def __call__(self, params, obs: Observation):
        from favla.models import model as fmodel

        cache = fmodel.prefill(params, self.cfg, obs, **_impl_kw(self.impl))
        return cache, (getattr(cache, "variance", None) if self.cfg.has_variance_head else None)


@dataclasses.dataclass(frozen=True)
class _Denoise:
    cfg: Any
    impl: Any = None

    def __call__(self, params, cache, obs: Observation, noise, prefix_age=None):
        from favla.models import model as fmodel

        return fmodel.denoise(params, self.cfg, cache, obs, noise, prefix_age=prefix_age, **_impl_kw(self.impl))


def _impl_kw(impl: Any) -> dict[str, Any]:
    return {} if impl is None else {"impl": impl}


def policy_model(model_cfg: Any, impl: Any = None) -> PolicyModel:
    """The runtime's view of a ``favla.models`` model config, run with ``impl`` (a ``favla.models.impl.ImplConfig``;
    None = ``ImplConfig()``)."""
    return PolicyModel(
        prefill=_Prefill(model_cfg, impl), denoise=_Denoise(model_cfg, impl), action_horizon=int(model_cfg.action_horizon),
        action_dim=int(model_cfg.action_dim),
        # full flow-matching width (TA-VLA's future-force channels start from noise too, as in training); the model
        # zeroes its padding channels itself unless it trained with noise on them (noise_on_padding, as pi0).
        noise_dim=int(getattr(model_cfg, "flow_dim", model_cfg.action_dim)),
        has_variance=bool(model_cfg.has_variance_head), name=str(model_cfg.name), entry_params=_entry_params,
        uses_prefix_age=bool(getattr(model_cfg, "prefix_age_embedding", 0)),
    )


def _entry_params(params, entry: str):
    from favla.models import model as fmodel

    return fmodel.entry_params(params, entry)


def action_affine(norm_stats: Any, action_dim: int) -> tuple[np.ndarray, np.ndarray]:
    """(scale, offset) with unnormalize(x) = x · scale + offset for the ``actions`` key (exact for affine maps)."""
    from favla.data import normalize as N

    zero = np.asarray(N.unnormalize(np.zeros((1, action_dim), np.float32), norm_stats, "actions"), np.float32)[0]
    one = np.asarray(N.unnormalize(np.ones((1, action_dim), np.float32), norm_stats, "actions"), np.float32)[0]
    return one - zero, zero


class StreamingObs:
    """Adapter: the runtime's builder protocol over ``ObservationBuilder.stream`` (per-world force buffers)."""

    def __init__(self, builder: Any, instruction: str):
        self.builder = builder
        self.instruction = instruction
        self.stream = None

    def reset(self, raw_obs: dict) -> None:
        b = int(np.asarray(raw_obs["state"]).shape[0])
        if self.stream is None or self.stream.num_worlds != b:
            self.stream = self.builder.stream(b)
        self.stream.reset()

    def __call__(self, raw_obs: dict) -> Observation:
        obs = self.stream.push(raw_obs, instruction=self.instruction)
        return jax_obs(obs)


def jax_obs(obs: Observation) -> Observation:
    """numpy leaves → jax arrays (one host→device transfer per step, outside the jitted functions)."""
    import jax

    return jax.tree.map(jnp.asarray, obs)


DEFAULT_TASK = "gear"  # the task of a checkpoint whose stored config names none (written before it did)


@dataclasses.dataclass
class PolicyParts:
    """A loaded checkpoint, ready to build policies for any runtime setting."""

    params: Any
    model_cfg: Any
    norm_stats: Any
    train_cfg: Any
    pmodel: PolicyModel
    tokenizer_path: str | None = None  # the checkpoint's copy of its SentencePiece model (None: byte tokenizer)

    @property
    def task(self) -> str:
        return str(getattr(self.train_cfg, "task", DEFAULT_TASK))

    @property
    def image_size(self) -> int:
        return int(self.model_cfg.image_size)

    @property
    def model_name(self) -> str:
        return str(self.model_cfg.name)

    def label_config(self):
        """The force-variance label settings training used (for the post-hoc future-variance trace)."""
        from favla.data import labels as L

        if self.train_cfg is None:
            return L.LabelConfig(window=int(self.model_cfg.action_horizon))
        from favla.training.data import make_label_config

        return make_label_config(self.train_cfg, self.model_cfg)

    def make(self, runtime: RuntimeConfig, *, instruction: str, action_limits=None,
             validate_inputs: bool = True, hold_action=None) -> FastSlowPolicy:
        """A policy for one setting (shares params and compiled functions with every other policy of these parts).

        ``runtime.cycle_length=None`` becomes the model's ``default_cycle_length`` (what the CLIs use);
        ``action_limits`` is the env's ``(low, high)``. The first ``step`` of a fresh policy compiles: call
        ``policy.warmup(obs)`` first when timing (``CycleRecord`` wall times otherwise include the compile).
        ``hold_action(raw_obs, last_safe) -> actions`` is what a world executes under ``runtime.on_unsafe="hold"``
        (default: its last safe action)."""
        from favla.data.transforms import ObservationBuilder

        from favla.data.tokenizer import make_tokenizer

        cfg = self.model_cfg
        # The tokenizer training used: the checkpoint's own copy of it (None = the offline byte tokenizer).
        tok = make_tokenizer(self.tokenizer_path)
        builder = StreamingObs(ObservationBuilder(cfg, self.norm_stats, tok), instruction)
        scale, offset = action_affine(self.norm_stats, int(cfg.action_dim))
        validate = None
        if validate_inputs:
            validate = dict(camera_names=tuple(cfg.camera_names), image_size=(cfg.image_size, cfg.image_size),
                            state_dim=cfg.state_dim, force_history_len=cfg.force_history_len,
                            force_latest_len=cfg.force_latest_len, max_token_len=cfg.max_token_len,
                            vocab_size=cfg.vocab_size)
        return FastSlowPolicy(self.params, self.pmodel, builder, runtime, action_scale=scale, action_offset=offset,
                              action_limits=action_limits, camera_names=tuple(cfg.camera_names),
                              state_dim=int(cfg.state_dim), validate=validate, hold_action=hold_action)


def load_policy_parts(ckpt_dir: str | os.PathLike, step: int | None = None, *,
                      prepare: bool | None = None) -> PolicyParts:
    """Load a checkpoint written by training (``favla.training.checkpoint``) for closed-loop inference.

    ``prepare`` lays the params out for inference (``model.prepare_inference_params``: LoRA merged, per-layer
    weights). ``None`` = only on accelerators, where it halves ``denoise`` at full size; on a CPU host the unrolled
    graph mostly adds compile time for the small models used there.
    """
    import jax

    from favla.models import model as fmodel
    from favla.training.checkpoint import load_for_inference, read_config

    step, _ = read_config(ckpt_dir, step)
    params, model_cfg, norm_stats, train_cfg = load_for_inference(ckpt_dir, step=step)
    tokenizer = checkpoint_tokenizer(ckpt_dir, step, train_cfg)
    if prepare if prepare is not None else jax.default_backend() != "cpu":
        params = fmodel.prepare_inference_params(params, model_cfg)
    return PolicyParts(params, model_cfg, norm_stats, train_cfg, policy_model(model_cfg), tokenizer_path=tokenizer)


def checkpoint_tokenizer(ckpt_dir: str | os.PathLike, step: int, train_cfg: Any) -> str | None:
    """The tokenizer file inference uses for step ``step`` of ``ckpt_dir``: the step's own copy of the SentencePiece
    model training used (``favla.training.checkpoint.TOKENIZER_FILE``, checked against the step's checksums), or
    None for the byte tokenizer. The path training read (``train_cfg.tokenizer_path``, another machine's, maybe) is
    never opened; a checkpoint without the copy raises ``CheckpointError`` naming the file to put there."""
    import pathlib

    from favla.data.tokenizer import sentencepiece_path
    from favla.training.checkpoint import TOKENIZER_FILE, CheckpointError, verify_step

    trained_with = sentencepiece_path(getattr(train_cfg, "tokenizer_path", None))
    if trained_with is None:
        return None
    step_dir = pathlib.Path(ckpt_dir).absolute() / str(step)
    copy = step_dir / TOKENIZER_FILE
    if not copy.is_file():
        raise CheckpointError(f"{step_dir}: trained with the SentencePiece tokenizer {trained_with} but holds no copy "
                              f"of it ({TOKENIZER_FILE}); copy that file to {copy}")
    verify_step(step_dir, items=("tokenizer",))
    return str(copy)


def peek_task(ckpt_dir: str | os.PathLike, step: int | None = None) -> str:
    """The sim task the checkpoint was trained for (as ``PolicyParts.task``) without reading any arrays."""
    from favla.training.checkpoint import read_config

    _, cfg_json = read_config(ckpt_dir, step)
    return str((cfg_json.get("train_config") or {}).get("task", DEFAULT_TASK))


def peek_model_config(ckpt_dir: str | os.PathLike, step: int | None = None) -> Any:
    """The checkpoint's ModelConfig without reading any arrays."""
    from favla.training.checkpoint import model_config_from_json, read_config

    _, cfg_json = read_config(ckpt_dir, step)
    return model_config_from_json(cfg_json)
