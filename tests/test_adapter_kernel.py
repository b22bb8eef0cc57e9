"""favla.kernels.adapter_kernel: the fused force-adapter update (interpreted on the CPU) equals XLA's ops."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from favla.kernels import adapter_kernel as ak
from favla.models import config, force, model, testing
from favla.models.config import GemmaConfig
from favla.models.impl import ImplConfig


def _adapter(d=128, heads=4, nf=4, b=2, seed=0):
    r = np.random.default_rng(seed)
    g = GemmaConfig(width=d, depth=1, mlp_dim=256, num_heads=heads, num_kv_heads=1, head_dim=32)
    p = jax.tree.map(lambda a: a[0], force.init_adapter(jax.random.key(seed), g, 1, jnp.float32))
    # the output projection and norm gains start at zero: make the update non-trivial
    p["attn_vec_einsum"]["w"] = jnp.asarray(r.normal(size=p["attn_vec_einsum"]["w"].shape) * 0.1, jnp.float32)
    p["query_norm"]["scale"] = jnp.asarray(r.normal(size=(d,)) * 0.1, jnp.float32)
    return g, p, jnp.asarray(r.normal(size=(b, nf, d)), jnp.float32)


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.bfloat16])
def test_kernel_equals_the_folded_adapter_plus_residual(dtype):
    g, p, ft = _adapter()
    x = jnp.asarray(np.random.default_rng(1).normal(size=(2, 16, 128)), dtype)
    pre = force.adapter_precompute(p, g, ft, dtype)
    want = x + force.adapter_apply_precomputed(p, pre, g, x).astype(dtype)
    got = ak.adapter_residual(x, p["query_norm"]["scale"], pre["qk"], pre["vo"], num_heads=g.num_heads)
    assert got.dtype == dtype and float(jnp.max(jnp.abs(want - x))) > 0.1  # the update is not zero
    tol = 1e-5 if dtype == jnp.float32 else 2e-2
    np.testing.assert_allclose(np.asarray(got, np.float32), np.asarray(want, np.float32), rtol=tol, atol=tol)


def test_kernel_rejects_shapes_it_cannot_take():
    g, p, ft = _adapter()
    pre = force.adapter_precompute(p, g, ft, jnp.float32)
    with pytest.raises(ValueError, match="powers of two"):
        ak.adapter_residual(jnp.zeros((2, 12, 128)), p["query_norm"]["scale"], pre["qk"], pre["vo"], num_heads=4)
    with pytest.raises(ValueError, match="expected"):
        ak.adapter_residual(jnp.zeros((2, 16, 128)), p["query_norm"]["scale"], pre["qk"][:1], pre["vo"], num_heads=4)
    assert ak.supported(32, 1024, 8, 4) and not ak.supported(32, 1024, 8, 3) and not ak.supported(33, 1024, 8, 4)


def test_full_size_adapter_kernel_lowers_for_cuda():
    sd = jax.ShapeDtypeStruct
    bf = jnp.bfloat16
    fn = jax.jit(lambda *a: ak.adapter_residual(*a, num_heads=8))
    text = fn.trace(sd((1, 32, 1024), bf), sd((1024,), bf), sd((1, 1024, 32), bf), sd((1, 32, 1024), bf)).lower(
        lowering_platforms=("cuda",)).as_text()
    assert text.count("xla.gpu.triton") == 1


def test_denoise_with_the_adapter_kernel_gives_the_same_actions():
    """End to end (with the attention kernel too): the later Euler steps' adapter runs in the kernel (jaxpr), the
    actions equal XLA's path's; the adapter's output projection is made non-zero so the update matters."""
    cfg = config.get_model_config("favla_tiny", action_horizon=16, expert={"width": 128}, force={"num_tokens": 8},
                                  num_denoise_steps=3)  # the first step and two later ones: steps unroll
    params = model.init_params(cfg, jax.random.key(0))
    w = params["force_adapter"]["attn_vec_einsum"]["w"]
    params["force_adapter"]["attn_vec_einsum"]["w"] = jax.random.normal(jax.random.key(3), w.shape, w.dtype) * 0.2
    params = model.prepare_inference_params(params, cfg)
    obs = testing.make_obs(cfg, 2)
    cache = jax.jit(model.prefill, static_argnums=1)(params, cfg, obs)
    noise = model.make_noise(cfg, jax.random.key(1), 2)
    outs = {}
    for kw in ({}, {"adapter_impl": "pallas"}, {"adapter_impl": "pallas", "suffix_attention": "pallas"}):
        ic = ImplConfig(**kw)
        fn = lambda p, k, o, n, ic=ic: model.denoise(p, cfg, k, o, n, impl=ic)  # noqa: E731
        assert ("favla_adapter_residual" in str(jax.make_jaxpr(fn)(params, cache, obs, noise))) == bool(kw)
        outs[str(kw)] = np.asarray(jax.jit(fn)(params, cache, obs, noise))
    off = dataclasses.replace(cfg, use_force_adapter=False)
    no_adapter = np.asarray(jax.jit(lambda p, k, o, n: model.denoise(p, off, k, o, n))(params, cache, obs, noise))
    assert np.abs(no_adapter - outs["{}"]).max() > 1e-3  # the adapter changes the actions
    for key, out in outs.items():
        np.testing.assert_allclose(out, outs["{}"], rtol=1e-5, atol=1e-5, err_msg=key)


def test_config_rejects_unknown_adapter_impl():
    with pytest.raises(ValueError, match="adapter_impl"):
        ImplConfig(adapter_impl="cuda")
