"""Random observations/batches of the right shapes for a ModelConfig (for tests, benchmarks and smoke runs)."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from favla.types import Batch, Observation


def make_obs(cfg, b: int, seed: int = 0, n_text: int = 5) -> Observation:
    r = np.random.default_rng(seed)
    s = cfg.image_size
    return Observation(
        images={c: jnp.asarray(r.uniform(-1, 1, (b, s, s, 3)), jnp.float32) for c in cfg.camera_names},
        image_masks={c: jnp.ones((b,), bool) for c in cfg.camera_names},
        state=jnp.asarray(r.normal(size=(b, cfg.state_dim)), jnp.float32),
        force_history=jnp.asarray(r.normal(size=(b, cfg.force_history_len, cfg.force_dim)), jnp.float32),
        force_latest=jnp.asarray(r.normal(size=(b, cfg.force_latest_len, cfg.force_dim)), jnp.float32),
        tokenized_prompt=jnp.asarray(r.integers(0, cfg.vocab_size, (b, cfg.max_token_len)), jnp.int32),
        tokenized_prompt_mask=jnp.asarray(np.arange(cfg.max_token_len)[None].repeat(b, 0) < n_text),
    )


def make_batch(cfg, b: int, seed: int = 0) -> Batch:
    r = np.random.default_rng(seed + 1)
    h = cfg.action_horizon
    mask = np.ones((b, h), bool)
    mask[0, h // 2 :] = False  # first sample's chunk runs past the episode end
    return Batch(
        obs=make_obs(cfg, b, seed),
        actions=jnp.asarray(r.normal(size=(b, h, cfg.action_dim)), jnp.float32),
        action_mask=jnp.asarray(mask),
        variance_target=jnp.asarray(r.uniform(0, 1, (b,)), jnp.float32),
        future_force=jnp.asarray(r.normal(size=(b, h, cfg.force_dim)), jnp.float32),
    )
