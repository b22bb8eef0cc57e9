"""TrainConfig.force_dropout: which samples lose their force inputs, that the loss sees exactly that batch, and the
config's range check."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from favla.models import config as mcfg
from favla.models import model
from favla.models.testing import make_batch, make_obs
from favla.training.config import ConfigError, TrainConfig
from favla.training.trainer import drop_force, make_loss_fn


def _delayed_batch(cfg, b, seed=0):
    batch = make_batch(cfg, b, seed=seed)
    later = make_obs(cfg, b, seed=seed + 1)
    return batch.replace(expert_obs=later.replace(images={}, image_masks={}))


def test_drop_force_zeroes_whole_samples_in_every_window_and_touches_nothing_else():
    cfg = mcfg.get_model_config("favla_tiny")
    batch = _delayed_batch(cfg, 64)
    out = drop_force(jax.random.key(3), batch, 0.5)
    windows = [(o, n, k) for o, n in ((batch.obs, out.obs), (batch.expert_obs, out.expert_obs))
               for k in ("force_history", "force_latest")]
    dropped = None
    for old, new, key in windows:
        a, b = np.asarray(getattr(old, key)), np.asarray(getattr(new, key))
        zero = np.all(b == 0, axis=(1, 2))
        kept = np.all(b == a, axis=(1, 2))
        assert np.all(zero | kept), key  # a sample is either dropped whole or untouched
        assert not np.any(np.all(a == 0, axis=(1, 2)))  # (the random inputs have no all-zero window)
        dropped = zero if dropped is None else dropped
        np.testing.assert_array_equal(zero, dropped)  # one draw per sample, the same in all four windows
    assert 16 < dropped.sum() < 48  # ~ Binomial(64, 0.5)
    for old, new in ((batch.obs, out.obs), (batch.expert_obs, out.expert_obs)):
        np.testing.assert_array_equal(np.asarray(old.state), np.asarray(new.state))
        np.testing.assert_array_equal(np.asarray(old.tokenized_prompt), np.asarray(new.tokenized_prompt))
        for name in old.images:
            np.testing.assert_array_equal(np.asarray(old.images[name]), np.asarray(new.images[name]))
    for key in ("actions", "variance_target", "future_force"):
        np.testing.assert_array_equal(np.asarray(getattr(batch, key)), np.asarray(getattr(out, key)))
    # p = 0 keeps everything, p = 1 drops everything; a batch without expert_obs keeps None
    none = drop_force(jax.random.key(3), batch, 0.0)
    np.testing.assert_array_equal(np.asarray(none.obs.force_latest), np.asarray(batch.obs.force_latest))
    plain = make_batch(cfg, 4)
    all_ = drop_force(jax.random.key(3), plain, 1.0)
    assert all_.expert_obs is None
    assert float(jnp.abs(all_.obs.force_history).max()) == 0 and float(jnp.abs(all_.obs.force_latest).max()) == 0


def test_loss_with_force_dropout_is_the_loss_of_the_dropped_batch():
    cfg = mcfg.get_model_config("favla_tiny")
    params = model.init_params(cfg, jax.random.key(0))
    batch = make_batch(cfg, 4)
    rng = jax.random.key(11)
    got = jax.jit(make_loss_fn(cfg, force_dropout=1.0))(params, rng, batch)[0]
    # the step splits its rng for the draw first; p = 1 drops every sample whatever the draw
    drop_rng, loss_rng = jax.random.split(rng)
    zeroed = drop_force(drop_rng, batch, 1.0)
    plain = jax.jit(make_loss_fn(cfg))
    np.testing.assert_allclose(float(got), float(plain(params, loss_rng, zeroed)[0]), rtol=1e-6)
    # and the force reaches the loss: dropping changes it
    assert abs(float(got) - float(plain(params, loss_rng, batch)[0])) > 1e-6


def test_dropped_force_gives_a_finite_gradient_at_initialization():
    """A fresh model's tokenizer biases are zero, so a zeroed window reaches its LayerNorms as a zero-variance vector
    (backward x 1e3 per norm): without the guard in ``tcn_encode`` the global gradient norm was inf, clipping zeroed
    every update and a force-dropout run never trained. The guard: no tokenizer gradient from such a window, the
    same tokens."""
    import optax

    from favla.models import force as force_mod

    cfg = mcfg.get_model_config("favla_tiny")
    params = model.init_params(cfg, jax.random.key(0))
    batch = make_batch(cfg, 8)
    grad = jax.jit(jax.grad(lambda w, b: make_loss_fn(cfg)(w, jax.random.key(2), b)[0]))  # one compile for all p
    norms = {}
    for p in (0.0, 0.5, 1.0):
        grads = grad(params, drop_force(jax.random.key(1), batch, p))
        norms[p] = (float(optax.tree.norm(grads)), float(optax.tree.norm(grads["force_tokenizer"])))
    assert all(np.isfinite(n) and n < 1e3 for n, _ in norms.values()), norms
    assert norms[1.0][1] == 0.0 < norms[0.5][1]  # every window dropped: the tokenizer learns nothing from the batch
    zero = jnp.zeros((2, cfg.force_history_len, cfg.force_dim))
    tok = force_mod.tcn_encode(params["force_tokenizer"], cfg.force, zero, jnp.float32)
    raw = force_mod.tcn_encode(params["force_tokenizer"], cfg.force, zero + 1e-30, jnp.float32)  # unguarded path
    np.testing.assert_allclose(np.asarray(tok), np.asarray(raw), atol=1e-6)


@pytest.mark.parametrize("p", [-0.1, 1.5])
def test_force_dropout_outside_0_1_is_refused(p):
    with pytest.raises(ConfigError, match=r"force_dropout: expected a probability in \[0, 1\]"):
        TrainConfig(force_dropout=p)
