"""Model-core tests on tiny configs (CPU, float32): KV-cache equivalence, isolation, adapter, masks, determinism,
losses/gradients, LoRA freezing, input errors, parameter counts."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from favla.models import config as mcfg
from favla.models import model
from favla.types import InputError

from favla.models.testing import make_batch, make_obs

B = 2
VARIANTS = mcfg.VARIANTS

# One jitted function per public entry point (cfg static), shared by every test so each shape compiles once.
prefill = jax.jit(model.prefill, static_argnums=1)
denoise = jax.jit(model.denoise, static_argnums=1)


@jax.jit
def _noop(x):
    return x


def _reference_actions(params, cfg, obs, noise):
    """The same sampling done WITHOUT a cache: every Euler step runs one full [prefix; suffix] forward pass."""
    x1 = model._expand_noise(cfg, noise, noise.shape[0])
    x0 = model.euler_integrate(lambda x, t: model.full_forward(params, cfg, obs, x, t)[0], x1, cfg)
    return x0[..., : cfg.action_dim]


reference_actions = jax.jit(_reference_actions, static_argnums=1)


def _randomize(params, seed=7, scale=0.1):
    """Fresh params have zero-initialised leaves (adapter/fusion outputs, LoRA B, norm gains): give those small random
    values so every path is exercised, and leave the other leaves at their (well-conditioned) init."""
    leaves, treedef = jax.tree.flatten(params)
    keys = jax.random.split(jax.random.key(seed), len(leaves))
    new = [
        scale * jax.random.normal(k, x.shape, x.dtype) if not bool(jnp.any(x != 0)) else x for x, k in zip(leaves, keys)
    ]
    return jax.tree.unflatten(treedef, new)


@pytest.fixture(scope="module")
def setups():
    out = {}
    for v in VARIANTS:
        cfg = mcfg.get_model_config(f"{v}_tiny")
        params = _randomize(model.init_params(cfg, jax.random.key(0)))
        out[v] = (cfg, params)
    return out


def _noise(cfg, seed=3):
    return jax.random.normal(jax.random.key(seed), (B, cfg.action_horizon, cfg.action_dim), jnp.float32)


@pytest.mark.parametrize("variant", VARIANTS)
def test_kv_cache_equivalence(setups, variant):
    cfg, params = setups[variant]
    obs = make_obs(cfg, B)
    noise = _noise(cfg)
    cache = prefill(params, cfg, obs)
    got = denoise(params, cfg, cache, obs, noise)
    want = reference_actions(params, cfg, obs, noise)
    assert got.shape == (B, cfg.action_horizon, cfg.action_dim)
    assert bool(jnp.all(jnp.isfinite(got)))
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), atol=1e-5, rtol=1e-5)
    assert float(jnp.max(jnp.abs(got))) > 1e-3  # not trivially zero
    if cfg.has_variance_head:
        assert cache.variance.shape == (B,)
        assert bool(jnp.all((cache.variance >= 0) & (cache.variance <= 1)))
    else:
        assert cache.variance is None
