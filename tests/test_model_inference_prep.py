"""model.prepare_inference_params: the fast inference layout computes the same function as the training layout."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from favla.models import config as mcfg
from favla.models import lora, model
from favla.models.impl import ImplConfig
from favla.models.testing import make_batch, make_obs
from favla.types import InputError

B = 2


def _params_with_live_lora(cfg):
    params = model.init_params(cfg, jax.random.key(0))
    # Non-zero LoRA B (a fresh one is zero) so that the merge is really exercised.
    return jax.tree_util.tree_map_with_path(
        lambda p, x: x + 0.05 * jax.random.normal(jax.random.key(3), x.shape, x.dtype) if lora.is_lora_path(p) else x,
        params,
    )


def _rel(a, b):
    a, b = np.asarray(a, np.float32), np.asarray(b, np.float32)
    return float(np.linalg.norm(a - b) / np.linalg.norm(b))


@pytest.mark.parametrize("name,overrides,tol,fuse", [
    ("favla_tiny", {"lora": True}, 1e-5, True),
    ("favla_tiny", {"lora": True}, 1e-5, False),
    ("favla_tiny", {"lora": True, "adapter_layers": (1,)}, 1e-5, True),
    ("favla_tiny", {"lora": True, "dtype": "bfloat16", "param_dtype": "bfloat16"}, 2e-2, True),
])
def test_prepared_params_same_function(name, overrides, tol, fuse):
    cfg = mcfg.get_model_config(name, **overrides)
    params = _params_with_live_lora(cfg)
    fast = model.prepare_inference_params(params, cfg, fuse=fuse)
    assert model.is_prepared(fast) and not model.is_prepared(params)
    assert model.prepare_inference_params(fast, cfg) is fast  # idempotent
    obs = make_obs(cfg, B)
    noise = model.make_noise(cfg, jax.random.key(1), B)
    pre = jax.jit(model.prefill, static_argnums=1)
    den = jax.jit(model.denoise, static_argnums=1)
    c_ref, c_fast = pre(params, cfg, obs), pre(fast, cfg, obs)
    assert _rel(c_fast.k, c_ref.k) < tol and _rel(c_fast.v, c_ref.v) < tol
    np.testing.assert_allclose(np.asarray(c_fast.variance), np.asarray(c_ref.variance), atol=10 * tol)
    a_ref, a_fast = den(params, cfg, c_ref, obs, noise), den(fast, cfg, c_fast, obs, noise)
    assert a_fast.shape == a_ref.shape and np.all(np.isfinite(np.asarray(a_fast)))
    assert _rel(a_fast, a_ref) < tol


def test_prepared_layout_and_dtypes():
    cfg = mcfg.get_model_config("favla_tiny", lora=True, dtype="bfloat16")  # float32 storage, bf16 compute
    params = model.init_params(cfg, jax.random.key(0))
    fast = model.prepare_inference_params(params, cfg)
    assert len(fast["vlm"]["layers"]) == cfg.vlm.depth and len(fast["vision"]["encoder"]["layers"]) == cfg.vision.depth
    assert isinstance(fast["force_adapter"], list)
    layer = fast["expert"]["layers"][0]
    e = cfg.expert
    assert set(layer["attn"]) == {"qkv", "out"}  # merged LoRA, fused 2-D [in, out] projections
    assert layer["attn"]["qkv"]["w"].shape == (e.width, (e.num_heads + 2 * e.num_kv_heads) * e.head_dim)
    assert layer["mlp"]["gate_up"]["w"].shape == (e.width, 2 * e.mlp_dim)
    assert layer["attn"]["qkv"]["w"].dtype == jnp.bfloat16  # matmul weights in the compute dtype
    unfused = model.prepare_inference_params(params, cfg, fuse=False)["expert"]["layers"][0]
    assert "lora_a" not in unfused["attn"]["q_einsum"]
    # the fused matrix is a re-layout of the same numbers: Q of head 1 is columns H..2H
    np.testing.assert_array_equal(np.asarray(layer["attn"]["qkv"]["w"][:, e.head_dim:2 * e.head_dim]),
                                  np.asarray(unfused["attn"]["q_einsum"]["w"][1]))
    assert layer["pre_attention_norm"]["scale"].dtype == jnp.float32  # norms keep their stored values exactly
    assert fast["variance_head"]["mlp"]["fc1"]["kernel"].dtype == jnp.float32  # float32 head untouched
    assert params["expert"]["layers"]["attn"]["q_einsum"]["w"].dtype == jnp.float32  # input not modified
    with pytest.raises(InputError, match="inference only"):
        model.compute_loss(fast, cfg, jax.random.key(0), make_batch(cfg, B))


@pytest.mark.parametrize("fuse", [False, True])
def test_adapter_precompute_equals_adapter_apply(fuse):
    """The denoise-time fold of the force side (W_q K^T, V W_o) is the same cross-attention, GQA included."""
    from favla.models import force
    from favla.models.config import GemmaConfig

    g = GemmaConfig(width=32, depth=1, mlp_dim=64, num_heads=4, num_kv_heads=2, head_dim=8)
    p = jax.tree.map(lambda a: a[0], force.init_adapter(jax.random.key(0), g, 1, jnp.float32))
    ks = jax.random.split(jax.random.key(1), 4)
    p["attn_vec_einsum"]["w"] = jax.random.normal(ks[0], p["attn_vec_einsum"]["w"].shape)  # zero-initialised
    p["query_norm"]["scale"] = 0.3 * jax.random.normal(ks[1], (g.width,))
    if fuse:
        p = force.fuse_adapter_layer(p)
    x = jax.random.normal(ks[2], (3, 5, g.width))
    f = jax.random.normal(ks[3], (3, 4, g.width))
    want = force.adapter_apply(p, g, x, f)
    got = force.adapter_apply_precomputed(p, force.adapter_precompute(p, g, f, jnp.float32), g, x)
    assert float(jnp.abs(want).max()) > 0.1
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-5, atol=1e-5)


def test_pack_moves_only_norm_params_and_unpacks_exactly():
    from favla.models import packing

    cfg = mcfg.get_model_config("favla_tiny")
    fast = model.prepare_inference_params(model.init_params(cfg, jax.random.key(0)), cfg)
    # distinct values everywhere (no zero/one-initialised leaves); NumPy + device_put: no compiles
    rng = np.random.default_rng(5)
    fast = jax.tree.map(lambda x: jax.device_put(np.asarray(x) + rng.normal(size=x.shape).astype(x.dtype)), fast)
    packed = packing.pack(fast)
    moved = [p for p, x in jax.tree_util.tree_flatten_with_path(fast)[0] if packing.is_norm_param(p, x)]
    assert len(moved) >= 2 * cfg.vlm.depth  # every layer's norms, at least
    assert all("norm" in jax.tree_util.keystr(p) or "ln_" in jax.tree_util.keystr(p) for p in moved)
    assert packing.num_buffers(packed) == packing.num_buffers(fast) - len(moved) + len(packed.flat)
    assert packing.pack(packed) is packed
    for unpacked in (packing.unpack(packed), jax.jit(packing.unpack)(packed)):
        assert jax.tree.structure(unpacked) == jax.tree.structure(fast)
        for a, b in zip(jax.tree.leaves(unpacked), jax.tree.leaves(fast)):
            assert a.dtype == b.dtype and a.shape == b.shape
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert packing.unpack(fast) is fast


def test_entry_params_compute_the_same_with_fewer_buffers():
    """prefill / denoise on their own packed part of the tree (what the runtime and bench.model pass) give the
    values the whole tree gives. ta_vla: two context tokens (``cache_context_tokens``) and a denoise-only module."""
    from favla.models import packing

    cfg = mcfg.get_model_config("ta_vla_tiny")
    fast = model.prepare_inference_params(model.init_params(cfg, jax.random.key(0)), cfg)
    pre_p, den_p = model.entry_params(fast, "prefill"), model.entry_params(fast, "denoise")
    n_all = packing.num_buffers(fast)
    assert packing.num_buffers(pre_p) < n_all and packing.num_buffers(den_p) < n_all // 2
    obs = make_obs(cfg, B)
    noise = model.make_noise(cfg, jax.random.key(1), B)
    pre = jax.jit(model.prefill, static_argnums=1)
    den = jax.jit(model.denoise, static_argnums=1)
    c_ref, c_new = pre(fast, cfg, obs), pre(pre_p, cfg, obs)
    for a, b in zip(jax.tree.leaves(c_new), jax.tree.leaves(c_ref)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6, atol=1e-6)
    a_ref, a_new = den(fast, cfg, c_ref, obs, noise), den(den_p, cfg, c_ref, obs, noise)
    np.testing.assert_allclose(np.asarray(a_new), np.asarray(a_ref), rtol=1e-6, atol=1e-6)
    assert model.is_prepared(den_p) and model.is_prepared(pre_p)
    with pytest.raises(ValueError, match="entry: expected one of"):
        model.entry_params(fast, "train")


@pytest.mark.parametrize("variant", ["favla", "forcevla", "pi0", "pi0_force", "favla_adapter_only"])
def test_entry_params_hold_what_each_variant_reads(variant):
    """Every variant traces on its parts (no module it reads was dropped) to the whole tree's output shapes.
    Shapes only (``eval_shape``): the values follow from the exact round trip and the ta_vla test above."""
    cfg = mcfg.get_model_config(f"{variant}_tiny")
    fast = jax.eval_shape(lambda k: model.prepare_inference_params(model.init_params(cfg, k), cfg),
                          jax.random.key(0))
    obs = make_obs(cfg, B)
    noise = jnp.zeros((B, cfg.action_horizon, cfg.action_dim))
    cache = jax.eval_shape(lambda p: model.prefill(p, cfg, obs), fast)
    parts = {e: jax.eval_shape(lambda p, e=e: model.entry_params(p, e), fast) for e in model.ENTRIES}
    assert jax.eval_shape(lambda p: model.prefill(p, cfg, obs), parts["prefill"]) == cache
    den = lambda p, c: model.denoise(p, cfg, c, obs, noise)  # noqa: E731
    assert jax.eval_shape(den, parts["denoise"], cache) == jax.eval_shape(den, fast, cache)


def test_entry_params_buffer_counts_at_full_size():
    """The host-side argument count the H100 numbers depend on (shapes only: nothing is allocated)."""
    from favla.models import packing

    cfg = mcfg.get_model_config("favla_full", dtype="bfloat16", param_dtype="bfloat16")
    shapes = jax.eval_shape(lambda k: model.prepare_inference_params(model.init_params(cfg, k), cfg),
                            jax.random.key(0))
    counts = {e: packing.num_buffers(jax.eval_shape(lambda p, e=e: model.entry_params(p, e), shapes))
              for e in model.ENTRIES}
    assert packing.num_buffers(shapes) == 667
    # prefill: SigLIP 27 x (4 weights + 4 dense biases) + VLM 18 x 4 + embeddings/heads (310);
    # denoise: expert 18 x 4 + adapter 18 x 3 + io/TCN (145)
    assert counts["prefill"] <= 320 and counts["denoise"] <= 150, counts


@pytest.mark.parametrize("variant", ["favla", "forcevla"])
def test_prefill_padding_tokens_change_nothing(variant):
    """``prefill_token_multiple``: prefill's masked padding tokens leave the valid tokens' K/V, nu_hat, ForceVLA's
    fusion output and the denoised actions as they are; the cache is ``prefill_len`` long."""
    full = mcfg.get_model_config(f"{variant}_full")
    full_len = ImplConfig().prefill_len(full)
    assert full_len % 8 == 0 and 0 <= full_len - full.prefix_len < 8  # favla: 565 -> 568
    base = mcfg.get_model_config(f"{variant}_tiny")
    one = ImplConfig(prefill_token_multiple=1)
    params = model.init_params(base, jax.random.key(0))
    obs = make_obs(base, B)
    noise = model.make_noise(base, jax.random.key(1), B)
    ref = model.prefill(params, base, obs, impl=one)
    assert ref.k.shape[2] == base.prefix_len
    for mult in (64,):  # pads both variants' tiny prefixes (85 / 80 tokens); the full size's 8 is the same code
        cfg, impl = base, ImplConfig(prefill_token_multiple=mult)
        got = model.prefill(params, cfg, obs, impl=impl)
        s = cfg.prefix_len
        n = impl.prefill_len(cfg)
        assert got.k.shape[2] == n and n % mult == 0 and n > s
        assert not np.asarray(got.prefix_mask[:, s:]).any()
        np.testing.assert_array_equal(np.asarray(got.prefix_mask[:, :s]), np.asarray(ref.prefix_mask))
        # valid tokens only: an invalid token attends to nothing, so its (never read) K/V is an average over all keys
        valid = np.asarray(ref.prefix_mask)[None, :, :, None, None]
        for a, b in ((got.k, ref.k), (got.v, ref.v)):
            np.testing.assert_allclose(np.where(valid, np.asarray(a[:, :, :s]), 0), np.where(valid, np.asarray(b), 0),
                                       atol=1e-5)
        for a, b in ((got.variance, ref.variance), (got.forcevla, ref.forcevla)):
            if b is not None:
                np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-5)
        np.testing.assert_allclose(np.asarray(model.denoise(params, cfg, got, obs, noise, impl=impl)),
                                   np.asarray(model.denoise(params, base, ref, obs, noise, impl=one)), atol=1e-5)
