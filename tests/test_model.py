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


full_forward = jax.jit(model.full_forward, static_argnums=1)


def _reference_delayed(params, cfg, obs, expert_obs, noise):
    x1 = model._expand_noise(cfg, noise, noise.shape[0])
    x0 = model.euler_integrate(
        lambda x, t: model.full_forward(params, cfg, obs, x, t, expert_obs=expert_obs)[0], x1, cfg)
    return x0[..., : cfg.action_dim]


reference_delayed = jax.jit(_reference_delayed, static_argnums=1)


@pytest.mark.parametrize("variant", ["favla", "ta_vla"])
def test_delayed_prefix_forward_is_the_stale_cache_inference(setups, variant):
    """Training's one-pass forward with ``expert_obs`` is what the runtime computes on a stale cache: prefill on the
    prefix frame, denoise on a later frame's state and force (TA-VLA's suffix token reads that frame's history)."""
    cfg, params = setups[variant]
    obs, later = make_obs(cfg, B, seed=0), make_obs(cfg, B, seed=1)
    expert = _replace_obs(later, images={}, image_masks={})
    noise = _noise(cfg)
    got = denoise(params, cfg, prefill(params, cfg, obs), expert, noise)
    want = reference_delayed(params, cfg, obs, expert, noise)
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), atol=1e-5, rtol=1e-5)
    # the expert frame matters, and expert_obs = obs is the undelayed forward
    undelayed = denoise(params, cfg, prefill(params, cfg, obs), obs, noise)
    assert float(jnp.max(jnp.abs(got - undelayed))) > 1e-3
    x = jax.random.normal(jax.random.key(2), (B, cfg.action_horizon, cfg.flow_dim))
    t = jnp.full((B,), 0.4)
    np.testing.assert_array_equal(np.asarray(full_forward(params, cfg, obs, x, t)[0]),
                                  np.asarray(full_forward(params, cfg, obs, x, t, expert_obs=obs)[0]))
    # the loss reads batch.expert_obs: the same value as the undelayed loss when it equals obs, another otherwise
    batch = make_batch(cfg, B)
    loss = jax.jit(model.compute_loss, static_argnums=1)
    rng = jax.random.key(5)
    base = loss(params, cfg, rng, batch)[0]
    same = loss(params, cfg, rng, batch.replace(expert_obs=_replace_obs(batch.obs, images={}, image_masks={})))[0]
    other = loss(params, cfg, rng, batch.replace(expert_obs=expert))[0]
    np.testing.assert_allclose(float(same), float(base), rtol=1e-6)
    assert abs(float(other) - float(base)) > 1e-4


def _reference_aged(params, cfg, obs, expert_obs, noise, age):
    x1 = model._expand_noise(cfg, noise, noise.shape[0])
    x0 = model.euler_integrate(
        lambda x, t: model.full_forward(params, cfg, obs, x, t, expert_obs=expert_obs, prefix_age=age)[0], x1, cfg)
    return x0[..., : cfg.action_dim]


reference_aged = jax.jit(_reference_aged, static_argnums=1)


def test_prefix_age_embedding_tells_the_expert_its_prefix_age(setups):
    """``prefix_age_embedding = A``: a zero-initialized table adds row clip(d, 0, A) to the state token. Untrained it
    computes the model without it; trained, denoise on a cache with ``prefix_age`` is the one-pass forward with it,
    each sample reads its own row, ages past A read row A, and the loss reads ``Batch.prefix_delay``."""
    base_cfg, base = setups["favla"]
    cfg = dataclasses.replace(base_cfg, prefix_age_embedding=3)
    fresh = model.init_params(cfg, jax.random.key(0))
    assert fresh["prefix_age"]["embedding"].shape == (4, cfg.expert.width)
    assert not np.any(np.asarray(fresh["prefix_age"]["embedding"]))
    assert "prefix_age" not in model.init_params(base_cfg, jax.random.key(0))
    assert "prefix_age" in model.entry_params(fresh, "denoise", pack=False)
    assert "prefix_age" not in model.entry_params(fresh, "prefill", pack=False)
    obs, later = make_obs(cfg, B, seed=0), make_obs(cfg, B, seed=1)
    expert = _replace_obs(later, images={}, image_masks={})
    noise = _noise(cfg)
    cache = prefill(base, base_cfg, obs)
    age = jnp.array([2, 0], jnp.int32)
    untrained = {**base, "prefix_age": fresh["prefix_age"]}
    np.testing.assert_array_equal(np.asarray(denoise(untrained, cfg, cache, expert, noise, prefix_age=age)),
                                  np.asarray(denoise(base, base_cfg, cache, expert, noise)))
    table = jax.random.normal(jax.random.key(9), fresh["prefix_age"]["embedding"].shape)
    params = {**base, "prefix_age": {"embedding": table}}
    got = denoise(params, cfg, cache, expert, noise, prefix_age=age)
    np.testing.assert_allclose(np.asarray(got), np.asarray(reference_aged(params, cfg, obs, expert, noise, age)),
                               atol=1e-5, rtol=1e-5)
    zero = denoise(params, cfg, cache, expert, noise, prefix_age=jnp.zeros((B,), jnp.int32))
    np.testing.assert_array_equal(np.asarray(zero), np.asarray(denoise(params, cfg, cache, expert, noise)))  # None = 0
    assert float(jnp.max(jnp.abs(got[0] - zero[0]))) > 1e-3  # sample 0 is 2 frames old
    np.testing.assert_array_equal(np.asarray(got[1]), np.asarray(zero[1]))  # sample 1 is fresh
    np.testing.assert_array_equal(np.asarray(denoise(params, cfg, cache, expert, noise, prefix_age=jnp.array([3, 0]))),
                                  np.asarray(denoise(params, cfg, cache, expert, noise, prefix_age=jnp.array([9, 0]))))
    with pytest.raises(InputError, match="prefix_age: expected shape"):
        denoise(params, cfg, cache, expert, noise, prefix_age=jnp.zeros((B + 1,), jnp.int32))
    # the loss: only the rows of the ages in the batch get a gradient
    batch = make_batch(cfg, B).replace(expert_obs=expert, prefix_delay=np.array([1, 1], np.int32))
    grad = jax.jit(jax.grad(lambda p, b: model.compute_loss(p, cfg, jax.random.key(5), b)[0]))(params, batch)
    g = np.abs(np.asarray(grad["prefix_age"]["embedding"])).sum(axis=1)
    assert g[1] > 0 and g[0] == g[2] == g[3] == 0
    with pytest.raises(ValueError, match="prefix_age_embedding: expected an integer >= 0"):
        dataclasses.replace(base_cfg, prefix_age_embedding=-1)


def _replace_obs(obs, **kw):
    return dataclasses.replace(obs, **kw)


def test_prefix_isolation(setups):
    """Actions/state/latest force never reach the prefix: same cache and nu_hat; denoise reads only the fast inputs."""
    cfg, params = setups["favla"]
    obs = make_obs(cfg, B, seed=0)
    other = make_obs(cfg, B, seed=1)
    fast_changed = _replace_obs(obs, state=other.state, force_latest=other.force_latest)
    c1, c2 = prefill(params, cfg, obs), prefill(params, cfg, fast_changed)
    for a, b in zip(jax.tree.leaves(c1), jax.tree.leaves(c2)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # In the one-pass training forward, the noisy actions, the flow time, the state and the latest force do not move
    # nu_hat either (the prefix never attends to the suffix).
    x_a = jax.random.normal(jax.random.key(0), (B, cfg.action_horizon, cfg.flow_dim))
    x_b = jax.random.normal(jax.random.key(1), (B, cfg.action_horizon, cfg.flow_dim))
    _, nu_a = full_forward(params, cfg, obs, x_a, jnp.full((B,), 0.3))
    _, nu_b = full_forward(params, cfg, fast_changed, x_b, jnp.full((B,), 0.9))
    np.testing.assert_allclose(np.asarray(nu_a), np.asarray(nu_b), atol=1e-6)
    np.testing.assert_allclose(np.asarray(nu_a), np.asarray(c1.variance), atol=1e-5)
    # denoise takes the slow context from the cache only: swapping the slow fields of obs changes nothing.
    noise = _noise(cfg)
    slow_changed = _replace_obs(obs, images=other.images, tokenized_prompt=other.tokenized_prompt,
                                force_history=other.force_history)
    np.testing.assert_array_equal(
        np.asarray(denoise(params, cfg, c1, obs, noise)), np.asarray(denoise(params, cfg, c1, slow_changed, noise))
    )


def test_force_adapter_on_off(setups):
    noise = _noise(setups["favla"][0])
    for variant, expect_change in (("favla", True), ("favla_adapter_only", True), ("pi0_force", False), ("pi0", False)):
        cfg, params = setups[variant]
        obs = make_obs(cfg, B, seed=0)
        moved = _replace_obs(obs, force_latest=obs.force_latest + 2.0)
        cache = prefill(params, cfg, obs)
        a1 = np.asarray(denoise(params, cfg, cache, obs, noise))
        a2 = np.asarray(denoise(params, cfg, cache, moved, noise))
        if expect_change:
            assert np.max(np.abs(a1 - a2)) > 1e-3, variant
        else:
            np.testing.assert_array_equal(a1, a2)
    # A freshly initialised adapter has a zero output projection: it must not perturb the pi0 path.
    cfg = setups["favla"][0]
    fresh = model.init_params(cfg, jax.random.key(0))
    obs = make_obs(cfg, B)
    cache = prefill(fresh, cfg, obs)
    np.testing.assert_array_equal(
        np.asarray(denoise(fresh, cfg, cache, obs, noise)),
        np.asarray(denoise(fresh, cfg, cache, _replace_obs(obs, force_latest=obs.force_latest + 2.0), noise)),
    )


@pytest.mark.parametrize("dilation", [1, 2, 4, 8])
def test_tcn_causal_conv_matches_lax_conv_and_is_causal(dilation):
    """The TCN's conv is written as a matmul over shifted inputs (keeps it inside CUDA graphs): it must equal the
    causal dilated ``conv_general_dilated`` it replaces, and no output may see a later input."""
    from favla.models.force import _causal_conv

    kx, kw, kb = jax.random.split(jax.random.key(dilation), 3)
    x = jax.random.normal(kx, (2, 10, 16), jnp.float32)
    w = jax.random.normal(kw, (3, 16, 24), jnp.float32) / 7.0
    bias = jax.random.normal(kb, (24,), jnp.float32)
    ref = jax.lax.conv_general_dilated(x, w, (1,), [(2 * dilation, 0)], rhs_dilation=(dilation,),
                                       dimension_numbers=("NWC", "WIO", "NWC")) + bias
    y = _causal_conv(x, w, bias, dilation)
    np.testing.assert_allclose(np.asarray(y), np.asarray(ref), rtol=1e-5, atol=1e-5)
    t0 = 6
    y2 = _causal_conv(x.at[:, t0].add(3.0), w, bias, dilation)
    np.testing.assert_array_equal(np.asarray(y2[:, :t0]), np.asarray(y[:, :t0]))
    assert float(jnp.max(jnp.abs(y2[:, t0] - y[:, t0]))) > 1e-2


def test_missing_camera_mask(setups):
    cfg, params = setups["favla"]
    obs = make_obs(cfg, B)
    other = make_obs(cfg, B, seed=5)
    cam = cfg.camera_names[-1]
    noise = _noise(cfg)

    def run(o):
        c = prefill(params, cfg, o)
        return np.asarray(denoise(params, cfg, c, o, noise)), np.asarray(c.variance)

    masks_off = {**obs.image_masks, cam: jnp.zeros((B,), bool)}
    masked = _replace_obs(obs, image_masks=masks_off)
    masked_new_img = _replace_obs(masked, images={**obs.images, cam: other.images[cam]})
    a1, v1 = run(masked)
    a2, v2 = run(masked_new_img)
    np.testing.assert_allclose(a1, a2, atol=1e-6)
    np.testing.assert_allclose(v1, v2, atol=1e-6)
    # With the camera present, its image does matter (so the check above is not vacuous).
    a3, _ = run(obs)
    a4, _ = run(_replace_obs(obs, images={**obs.images, cam: other.images[cam]}))
    assert np.max(np.abs(a3 - a4)) > 1e-3


def test_fixed_noise_is_deterministic(setups):
    cfg, params = setups["favla"]
    obs = make_obs(cfg, B)
    noise = _noise(cfg)
    cache = prefill(params, cfg, obs)
    a1 = np.asarray(denoise(params, cfg, cache, obs, noise))
    a2 = np.asarray(denoise(params, cfg, prefill(params, cfg, obs), obs, noise))
    np.testing.assert_array_equal(a1, a2)
    a3 = np.asarray(denoise(params, cfg, cache, obs, _noise(cfg, seed=11)))
    assert np.max(np.abs(a1 - a3)) > 1e-3
    # sample_actions = prefill + denoise with the same noise
    np.testing.assert_allclose(np.asarray(model.sample_actions(params, cfg, jax.random.key(0), obs, noise)), a1,
                               atol=1e-5)


_loss_and_grad = jax.jit(jax.value_and_grad(model.compute_loss, has_aux=True), static_argnums=(1, 4))


@pytest.mark.parametrize("variant", ["favla", "ta_vla"])
def test_loss_and_grads_finite(setups, variant):
    cfg, params = setups[variant]
    batch = make_batch(cfg, B)
    (loss, metrics), grads = _loss_and_grad(params, cfg, jax.random.key(0), batch, True)
    assert np.isfinite(float(loss))
    expected = {"loss", "action_loss", "variance_loss"} | ({"force_loss"} if cfg.predict_future_force else set())
    assert set(metrics) == expected
    for k, v in metrics.items():
        assert np.isfinite(float(v)), k
    assert all(bool(jnp.all(jnp.isfinite(g))) for g in jax.tree.leaves(grads))
    for module in ("vision", "vlm", "expert", "action_io") + (("force_tokenizer", "force_adapter", "variance_head")
                                                              if variant == "favla" else ("ta_vla",)):
        gnorm = sum(float(jnp.sum(jnp.square(g))) for g in jax.tree.leaves(grads[module]))
        assert gnorm > 0, module
    if cfg.has_variance_head:
        assert float(metrics["variance_loss"]) > 0
    # Actions past the episode end do not enter the loss: mask sample 0 entirely, then its actions (which only feed
    # sample 0's own tokens) can change without moving the loss.
    mask0 = batch.action_mask.at[0].set(False)
    b1 = dataclasses.replace(batch, action_mask=mask0)
    b2 = dataclasses.replace(b1, actions=batch.actions.at[0].add(5.0))
    (l1, _), _ = _loss_and_grad(params, cfg, jax.random.key(0), b1, True)
    (l2, _), _ = _loss_and_grad(params, cfg, jax.random.key(0), b2, True)
    np.testing.assert_allclose(float(l1), float(l2), rtol=1e-6)
    assert abs(float(l1) - float(loss)) > 1e-6


def test_lora_step_keeps_frozen_params_bit_identical():
    cfg = mcfg.get_model_config("favla_tiny", lora=mcfg.LoRAConfig(vlm_rank=4, vlm_alpha=4.0, expert_rank=8,
                                                                      expert_alpha=8.0))
    params = model.init_params(cfg, jax.random.key(0))
    mask = model.trainable_mask(params, cfg)
    flat = jax.tree_util.tree_flatten_with_path(mask)[0]
    names = {jax.tree_util.keystr(p): m for p, m in flat}
    assert not names["['vlm']['layers']['attn']['q_einsum']['w']"]
    assert names["['vlm']['layers']['attn']['q_einsum']['lora_a']"]
    assert names["['expert']['layers']['mlp']['linear']['lora_b']"]
    # SigLIP trains under LoRA (openpi's filter freezes only the Gemma experts); the token embedding is the VLM's
    assert names["['vision']['head']['kernel']"] and not names["['vlm']['embedder']['input_embedding']"]
    assert names["['force_tokenizer']['input_proj']['kernel']"] and names["['variance_head']['query']"]
    assert names["['action_io']['state_proj']['kernel']"] and names["['force_adapter']['q_einsum']['w']"]
    labels = jax.tree.map(lambda m: "train" if m else "freeze", mask)
    tx = optax.multi_transform({"train": optax.adamw(1e-2), "freeze": optax.set_to_zero()}, labels)
    opt_state = tx.init(params)
    batch = make_batch(cfg, B)

    @jax.jit
    def step(params, opt_state):
        grads, _ = jax.grad(model.compute_loss, has_aux=True)(params, cfg, jax.random.key(1), batch, True)
        updates, opt_state = tx.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), grads

    new, grads = step(params, opt_state)
    changed = 0
    for (path, m), old, nw in zip(flat, jax.tree.leaves(params), jax.tree.leaves(new)):
        if not m:
            np.testing.assert_array_equal(np.asarray(nw), np.asarray(old), err_msg=jax.tree_util.keystr(path))
        elif not np.array_equal(np.asarray(nw), np.asarray(old)):
            changed += 1
    assert changed > 0
    # LoRA factors of the VLM get a gradient (B starts at zero, so A's gradient is zero only at step 0).
    assert float(jnp.sum(jnp.abs(grads["vlm"]["layers"]["attn"]["q_einsum"]["lora_b"]))) > 0


def test_trainable_mask_without_lora_is_all_true(setups):
    cfg, params = setups["pi0"]
    assert all(jax.tree.leaves(model.trainable_mask(params, cfg)))


@pytest.mark.parametrize(
    "field, make_bad, match",
    [
        ("state", lambda o: _replace_obs(o, state=o.state[:, :5]), r"state: expected shape \(\?, 7\), got \(2, 5\)"),
        ("state", lambda o: _replace_obs(o, state=o.state.at[0, 0].set(jnp.nan)), r"state: contains NaN"),
        ("state", lambda o: _replace_obs(o, state=o.state.astype(jnp.int32)), r"state: expected a float array"),
        ("force_history", lambda o: _replace_obs(o, force_history=o.force_history.at[1, 2, 3].set(jnp.inf)),
         r"force_history: contains NaN or Inf"),
        ("force_latest", lambda o: _replace_obs(o, force_latest=o.force_latest[:, :3]), r"force_latest: expected shape"),
        ("images", lambda o: _replace_obs(o, images={k: v[:, :8] for k, v in o.images.items()}), r"images\['head'\]"),
        ("tokenized_prompt", lambda o: _replace_obs(o, tokenized_prompt=o.tokenized_prompt.astype(jnp.float32)),
         r"tokenized_prompt: expected a int array"),
        # ids of another tokenizer: the embedding lookup would give NaN (>= vocab) or wrap (< 0) without an error
        ("tokenized_prompt", lambda o: _replace_obs(o, tokenized_prompt=o.tokenized_prompt.at[0, 0].set(10**6)),
         r"tokenized_prompt: token ids must be in \[0, \d+\) \(the model's vocab_size\), got min \d+, max 1000000"),
        ("tokenized_prompt", lambda o: _replace_obs(o, tokenized_prompt=o.tokenized_prompt.at[1, 3].set(-1)),
         r"tokenized_prompt: token ids must be in \[0, \d+\).*got min -1"),
        # an unbatched observation is reported at the state, which fixes the batch size
        ("state", lambda o: _replace_obs(o, state=o.state[0]), r"state: expected shape \(\?, 7\), got \(7,\)"),
    ],
)
def test_bad_observation_raises_input_error(setups, field, make_bad, match):
    cfg, params = setups["favla"]
    bad = make_bad(make_obs(cfg, B))
    with pytest.raises(InputError, match=match):
        model.prefill(params, cfg, bad)
    if field in ("state", "force_latest"):  # the fast path validates what it reads
        cache = prefill(params, cfg, make_obs(cfg, B))
        with pytest.raises(InputError, match=field):
            model.denoise(params, cfg, cache, bad, _noise(cfg))


def test_bad_noise_and_batch_raise_input_error(setups):
    cfg, params = setups["favla"]
    obs = make_obs(cfg, B)
    cache = prefill(params, cfg, obs)
    with pytest.raises(InputError, match="noise: expected shape"):
        model.denoise(params, cfg, cache, obs, jnp.zeros((B, cfg.action_horizon + 1, cfg.action_dim)))
    with pytest.raises(InputError, match="noise: contains NaN"):
        model.denoise(params, cfg, cache, obs, _noise(cfg).at[0, 0, 0].set(jnp.nan))
    batch = make_batch(cfg, B)
    with pytest.raises(InputError, match="actions: expected shape"):
        model.compute_loss(params, cfg, jax.random.key(0), dataclasses.replace(batch, actions=batch.actions[:, :3]))
    with pytest.raises(InputError, match="action_mask: expected a bool array"):
        model.compute_loss(params, cfg, jax.random.key(0),
                           dataclasses.replace(batch, action_mask=batch.action_mask.astype(jnp.float32)))
    with pytest.raises(InputError, match="variance_target: contains NaN"):
        model.compute_loss(params, cfg, jax.random.key(0),
                           dataclasses.replace(batch, variance_target=batch.variance_target.at[0].set(jnp.nan)))
    with pytest.raises(InputError, match=r"variance_target: expected values in \[0, 1\].*max 5.0"):
        model.compute_loss(params, cfg, jax.random.key(0),
                           dataclasses.replace(batch, variance_target=batch.variance_target.at[0].set(5.0)))


def test_params_of_another_entry_or_variant_are_named(setups):
    """The other entry point's ``entry_params`` (or another variant's tree) fails with the missing entry named."""
    cfg, params = setups["favla"]
    obs = make_obs(cfg, B)
    with pytest.raises(InputError, match=r"params: no entry 'vision' that prefill of favla_tiny reads .*entry_params"):
        model.prefill(model.entry_params(params, "denoise"), cfg, obs)
    cache = prefill(params, cfg, obs)
    with pytest.raises(InputError,
                       match=r"params: no entry 'action_io' that denoise of favla_tiny reads \(params have \["):
        model.denoise(model.entry_params(params, "prefill"), cfg, cache, obs, _noise(cfg))


def test_config_names_and_overrides():
    cfg = mcfg.get_model_config("forcevla_small", dtype="bfloat16", vlm={"depth": 2}, expert={"depth": 2})
    assert (cfg.variant, cfg.size, cfg.vlm.depth, cfg.dtype, cfg.use_forcevla) == ("forcevla", "small", 2, "bfloat16",
                                                                                    True)
    hash(cfg)
    assert mcfg.get_model_config("favla_full").lora == mcfg.LoRAConfig(16, 16.0, 32, 32.0)
    assert mcfg.get_model_config("pi0_tiny").has_variance_head is False
    with pytest.raises(ValueError, match="variant"):
        mcfg.get_model_config("pi1_tiny")
    with pytest.raises(ValueError, match="unknown ModelConfig fields"):
        mcfg.get_model_config("pi0_tiny", not_a_field=1)


def test_summary_param_counts_match_paper():
    out = subprocess.run([sys.executable, "-m", "favla.models.summary", "--config", "favla_full", "--json"],
                         capture_output=True, text=True, check=True, env={**__import__("os").environ,
                                                                          "JAX_PLATFORMS": "cpu"})
    counts = json.loads(out.stdout)
    paper = {"expert": 300e6, "force_tokenizer": 25.2e6, "variance_head": 1.6e6, "vlm": 2.5e9, "vision": 0.4e9}
    for key, want in paper.items():
        assert abs(counts[key] - want) / want < 0.05, (key, counts[key])
    for key in ("force_adapter", "total"):
        assert counts[key] > 0
    assert counts["total"] == sum(v for k, v in counts.items() if k not in ("total", "trainable"))
    tiny = __import__("favla.models.summary", fromlist=["x"]).param_counts(mcfg.get_model_config("favla_tiny"))
    assert tiny["total"] < 1e6
    small = __import__("favla.models.summary", fromlist=["x"]).param_counts(mcfg.get_model_config("favla_small"))
    assert 10e6 < small["total"] < 100e6


def test_bfloat16_compute_runs_and_tracks_float32(setups):
    cfg32, params = setups["favla"]
    cfg16 = dataclasses.replace(cfg32, dtype="bfloat16")
    obs = make_obs(cfg32, B)
    noise = _noise(cfg32)
    a32 = np.asarray(denoise(params, cfg32, prefill(params, cfg32, obs), obs, noise))
    c16 = prefill(params, cfg16, obs)
    a16 = np.asarray(denoise(params, cfg16, c16, obs, noise), np.float32)
    assert c16.k.dtype == jnp.bfloat16 and np.all(np.isfinite(a16))
    assert np.max(np.abs(a16 - a32)) < 0.1 * (1 + np.max(np.abs(a32)))
