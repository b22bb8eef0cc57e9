"""favla.kernels.cached_attention: the Pallas kernel (interpreted on the CPU) is the model's attention."""

import functools
import gzip

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from favla.kernels import cached_attention as ca
from favla.models import config, model, testing
from favla.models import transformer as tfm
from favla.models.impl import ImplConfig


def _inputs(b=2, t=16, n=4, kv=2, h=16, s=128, depth=3, seed=0, dtype=jnp.float32):
    r = np.random.default_rng(seed)
    arr = lambda *shape: jnp.asarray(r.normal(size=shape), dtype)  # noqa: E731
    q, kn, vn = arr(b, t, n, h), arr(b, t, kv, h), arr(b, t, kv, h)
    kc, vc = arr(depth, b, s, kv, h), arr(depth, b, s, kv, h)
    valid = r.random((b, s)) > 0.3
    valid[1, :70] = False  # row 1: a whole 64-key block masked, and part of the next
    new = np.tril(np.ones((t, t), bool))[None].repeat(b, 0)  # causal among the new tokens
    mask = jnp.asarray(np.concatenate([np.broadcast_to(valid[:, None, :], (b, t, s)), new], -1))
    return q, kn, vn, kc, vc, mask


@pytest.mark.parametrize("splits,heads", [(1, 1), (2, 1), (3, 1), (1, 2), (2, 4)])
def test_kernel_equals_masked_softmax_attention(splits, heads):
    """Any key split (3 does not divide the 2 blocks: the largest divisor is used), GQA (4 query heads per kv head,
    1, 2 or 4 of them per program), masked blocks, causal new tokens: the output is transformer.attention's over the
    concatenated keys."""
    q, kn, vn, kc, vc, mask = _inputs(n=8)
    s = kc.shape[2]
    for layer in (0, 2):
        want = tfm.attention(q, jnp.concatenate([kc[layer], kn], 1), jnp.concatenate([vc[layer], vn], 1), mask)
        got = ca.cached_attention(q, kn, vn, kc, vc, ca.mask_to_bias(mask[..., :s]), ca.mask_to_bias(mask[..., s:]),
                                  layer=layer, num_splits=splits, heads_per_program=heads)
        assert got.shape == want.shape and got.dtype == q.dtype
        np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-5, atol=1e-5)


def test_pad_cache_changes_nothing():
    q, kn, vn, kc, vc, mask = _inputs(s=100)
    valid = mask[:, 0, :100]
    kp, vp, validp = ca.pad_cache(kc, vc, valid)
    assert kp.shape[2] == 128 and not bool(validp[:, 100:].any())
    assert ca.pad_cache(kp, vp, validp)[0] is kp  # already a multiple: returned as is
    maskp = jnp.concatenate([jnp.broadcast_to(validp[:, None, :], (2, 16, 128)), mask[..., 100:]], -1)
    want = tfm.attention(q, jnp.concatenate([kc[1], kn], 1), jnp.concatenate([vc[1], vn], 1), mask)
    got = ca.cached_attention(q, kn, vn, kp, vp, ca.mask_to_bias(maskp[..., :128]), ca.mask_to_bias(maskp[..., 128:]),
                              layer=1)
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-5, atol=1e-5)


def test_kernel_rejects_shapes_it_cannot_take():
    q, kn, vn, kc, vc, mask = _inputs()
    bc, bn = ca.mask_to_bias(mask[..., :128]), ca.mask_to_bias(mask[..., 128:])
    with pytest.raises(ValueError, match="cache length a multiple of block_k"):
        ca.cached_attention(q, kn, vn, kc[:, :, :100], vc[:, :, :100], bc[..., :100], bn, layer=0)
    with pytest.raises(ValueError, match="layer=3 outside"):
        ca.cached_attention(q, kn, vn, kc, vc, bc, bn, layer=3)
    with pytest.raises(ValueError, match="heads_per_program=4 must be 1 or a power of two dividing the 2"):
        ca.cached_attention(q, kn, vn, kc, vc, bc, bn, layer=0, heads_per_program=4)
    with pytest.raises(ValueError, match="bias_new has shape"):
        ca.cached_attention(q, kn, vn, kc, vc, bc, bn[:, :8], layer=0)
    assert not ca.supported(33, 256, 576) and not ca.supported(32, 256, 570) and ca.supported(32, 256, 576)


@pytest.mark.parametrize("variant", ["favla", "ta_vla"])
def test_denoise_with_the_kernel_gives_the_same_actions(variant):
    """End to end: prepared params, the later Euler steps through the kernel (checked in the jaxpr), the cache
    padded to the key block; actions equal XLA's attention path's."""
    cfg = config.get_model_config(f"{variant}_tiny", action_horizon=16, num_denoise_steps=3)  # steps unroll
    params = model.prepare_inference_params(model.init_params(cfg, jax.random.key(0)), cfg)
    obs = testing.make_obs(cfg, 2)
    cache = jax.jit(model.prefill, static_argnums=1)(params, cfg, obs)
    noise = model.make_noise(cfg, jax.random.key(1), 2)
    outs = {}
    for impl, splits, block_k, heads in (("xla", 1, 64, 1), ("pallas", 1, 64, 1), ("pallas", 2, 64, 1),
                                         ("pallas", 3, 16, 2)):
        ic = ImplConfig(suffix_attention=impl, suffix_attention_splits=splits, suffix_attention_block_k=block_k,
                        suffix_attention_warps=8, suffix_attention_heads=heads)
        fn = lambda p, k, o, n, ic=ic: model.denoise(p, cfg, k, o, n, impl=ic)  # noqa: E731
        jaxpr = str(jax.make_jaxpr(fn)(params, cache, obs, noise))
        assert ("pallas_call" in jaxpr) == (impl == "pallas")
        if impl == "pallas":  # the cache padded to the configured key block
            pad = -(-(cache.k.shape[2] + 1 + (variant == "ta_vla")) // block_k) * block_k
            assert f"{cfg.expert.depth},2,{pad}," in jaxpr.replace(" ", ""), (block_k, pad)
        outs[impl, splits, block_k, heads] = np.asarray(jax.jit(fn)(params, cache, obs, noise))
    for key, out in outs.items():
        np.testing.assert_allclose(out, outs["xla", 1, 64, 1], rtol=1e-5, atol=1e-5, err_msg=str(key))


def test_xla_denoise_pads_the_cached_keys_to_the_key_multiple():
    """XLA's attention path: after the first Euler step the action tokens read prefix + context keys padded with
    masked zero keys so that they and the action tokens' own make a multiple of ``suffix_key_multiple`` (checked in
    the jaxpr); the actions do not change."""
    cfg = config.get_model_config("favla_tiny", action_horizon=16)
    params = model.prepare_inference_params(model.init_params(cfg, jax.random.key(0)), cfg)
    obs = testing.make_obs(cfg, 2)
    cache = jax.jit(model.prefill, static_argnums=1)(params, cfg, obs)
    noise = model.make_noise(cfg, jax.random.key(1), 2)
    s = cache.k.shape[2] + 1  # prefix + the state token
    outs = {}
    for mult in (1, 8, 64):
        ic = ImplConfig(suffix_key_multiple=mult)
        fn = lambda p, k, o, n, ic=ic: model.denoise(p, cfg, k, o, n, impl=ic)  # noqa: E731
        jaxpr = str(jax.make_jaxpr(fn)(params, cache, obs, noise)).replace(" ", "")
        keys = -(-(s + cfg.action_horizon) // mult) * mult - cfg.action_horizon
        assert (keys + cfg.action_horizon) % mult == 0 and keys >= s
        assert f"{cfg.expert.depth},2,{keys}," in jaxpr, (mult, keys)
        if keys != s:
            assert f"{cfg.expert.depth},2,{s}," in jaxpr  # before the padding
        outs[mult] = np.asarray(jax.jit(fn)(params, cache, obs, noise))
    assert s % 8, "the test needs a prefix that 8 does not divide"
    for mult in (8, 64):
        np.testing.assert_allclose(outs[mult], outs[1], rtol=1e-6, atol=1e-6, err_msg=str(mult))
    with pytest.raises(ValueError, match="suffix_key_multiple: expected an integer >= 1"):
        config.get_configs("favla_tiny", suffix_key_multiple=0)


def test_config_rejects_unknown_suffix_attention():
    with pytest.raises(ValueError, match="suffix_attention"):
        config.get_configs("favla_tiny", suffix_attention="cudnn")
    with pytest.raises(ValueError, match="suffix_attention_splits"):
        config.get_configs("favla_tiny", suffix_attention_splits=0)
    for name, bad in (("suffix_attention_block_k", 48), ("suffix_attention_block_k", 8), ("adapter_block_d", 100),
                      ("suffix_attention_warps", 3), ("adapter_warps", 0), ("suffix_attention_heads", 3)):
        with pytest.raises(ValueError, match=f"{name}: expected a power of two"):
            config.get_configs("favla_tiny", **{name: bad})
    with pytest.raises(ValueError, match="suffix_attention_heads: 4 must divide the expert's 2 query heads"):
        config.get_configs("favla_tiny", suffix_attention_heads=4)


def test_full_size_denoise_lowers_to_triton_kernels_for_cuda():
    """The Triton lowering (not the interpreter) at favla_full's shapes, checked without a GPU: denoise lowered for
    CUDA holds one Triton kernel per expert layer (the later Euler steps call them; 565 cached keys padded to 576)."""
    cfg, ic = config.get_configs("favla_full", dtype="bfloat16", param_dtype="bfloat16", suffix_attention="pallas",
                                 suffix_attention_splits=4)

    def parts(k):
        fast = model.prepare_inference_params(model.init_params(cfg, k), cfg)
        return model.entry_params(fast, "prefill"), model.entry_params(fast, "denoise")

    pre_p, den_p = jax.eval_shape(parts, jax.random.key(0))
    obs = jax.eval_shape(lambda: testing.make_obs(cfg, 1))
    cache = jax.eval_shape(lambda p, o: model.prefill(p, cfg, o), pre_p, obs)
    noise = jax.ShapeDtypeStruct((1, cfg.action_horizon, cfg.action_dim), jnp.float32)
    text = jax.jit(functools.partial(model.denoise, impl=ic), static_argnums=1).trace(den_p, cfg, cache, obs, noise).lower(
        lowering_platforms=("cuda",)).as_text()
    assert text.count("xla.gpu.triton") == cfg.expert.depth
    assert "tensor<18x1x576x1x256xbf16>" in text


def test_bench_model_times_denoise_variants_and_compares_their_actions(tmp_path):
    import argparse

    from favla.bench import model as bench_model

    assert bench_model._suffix_attention("pallas:4+adapter") == ("pallas:4+adapter", "pallas", 4, "pallas")
    assert bench_model._suffix_attention("xla") == ("xla", "xla", 1, "xla")
    for bad in ("cudnn", "xla:2", "pallas:x", "pallas+norm"):
        with pytest.raises(argparse.ArgumentTypeError, match="--suffix-attention"):
            bench_model._suffix_attention(bad)
    xla = ("xla", "xla", 1, "xla")
    # no flag: XLA's attention under the runtime's default preset
    assert bench_model.parse_args([])[1] == [("prefill_cublas", xla, {})]
    args, variants = bench_model.parse_args(["--compiler-options", "default", "triton_gemm",
                                             "--suffix-attention", "xla", "pallas"])
    assert [(o, a[0]) for o, a, _ in variants] == [("default", "xla"), ("triton_gemm", "xla"),
                                                   ("default", "pallas:1"), ("triton_gemm", "pallas:1")]
    assert bench_model.parse_args(["--variants", "default/xla@suffix_key_multiple=1,adapter_warps=8"])[1] == [
        ("default", xla, {"suffix_key_multiple": 1, "adapter_warps": 8})]
    for bad in (["--variants", "nopreset/xla"], ["--variants", "default"], ["--variants", "default/cudnn"],
                ["--variants", "cuda_graphs+no_graphs/xla"], ["--compiler-options", "pdl+"],
                ["--variants", "default/xla", "--compiler-options", "triton_gemm"], ["--variants", "default/xla@"],
                ["--variants", "default/xla@no_such_field=1"], ["--variants", "default/xla@suffix_key_multiple=0"]):
        with pytest.raises(SystemExit):
            bench_model.parse_args(bad)
    recs = bench_model.main(["--config", "favla_tiny", "--batch-sizes", "1", "--runs", "1", "--warmup", "1",
                             "--cycle-n", "1", "--no-write", "--variants", "default/xla",
                             "prefill_no_graphs+triton_gemm/pallas:2+adapter", "default/xla@suffix_key_multiple=1",
                             "--dump-hlo", str(tmp_path / "hlo")])
    assert [(r["compiler_options"], r["suffix_attention"]) for r in recs] == [
        ("default", "xla"), ("prefill_no_graphs+triton_gemm", "pallas:2+adapter"),
        ("default", "xla@suffix_key_multiple=1")]
    assert recs[2]["variant_overrides"] == {"suffix_key_multiple": 1} and "variant_overrides" not in recs[0]
    assert "actions_max_abs_diff_vs_first_variant" not in recs[0]
    for r in recs[1:]:  # another preset, both kernels, unpadded keys: the same actions
        assert r["actions_max_abs_diff_vs_first_variant"] < 1e-4
    # --dump-hlo: each variant's two compiled programs, named apart
    names = sorted(f for r in recs for f in r["hlo_files"])
    assert len(set(names)) == 6 and names[0] == "favla_tiny_b1_default_xla@suffix_key_multiple=1_denoise.hlo.txt.gz"
    text = gzip.decompress((tmp_path / "hlo" / recs[0]["hlo_files"][1]).read_bytes()).decode()
    assert text.startswith("HloModule") and "denoise" in text
