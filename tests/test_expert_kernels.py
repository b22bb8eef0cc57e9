"""favla.kernels.expert_kernels: the action expert's weight products as Pallas kernels (interpreted on the CPU) equal
XLA's ops; at the full model's shapes they lower for CUDA; denoise with them gives the same actions."""


import jax
import jax.numpy as jnp
import numpy as np
import pytest

from favla.kernels import expert_kernels as ek
from favla.models import config, model, testing
from favla.models import transformer as tfm
from favla.models.impl import ImplConfig

T = ek.Tile.parse


def _arr(rng, shape, scale, dtype):
    return jnp.asarray(rng.normal(size=shape) * scale, dtype)


def _close(got, want, dtype):
    tol = 1e-5 if dtype == jnp.float32 else 3e-2  # bf16: one or two ulps of O(1) values
    assert got.dtype == want.dtype and got.shape == want.shape
    np.testing.assert_allclose(np.asarray(got, np.float32), np.asarray(want, np.float32), rtol=tol, atol=tol)


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.bfloat16])
def test_qkv_rope_equals_the_layers_projection_rope_and_query_scale(dtype):
    r = np.random.default_rng(0)
    b, t, d, n, kv, h = 2, 16, 128, 4, 1, 32
    x = _arr(r, (b, t, d), 1.0, dtype)
    w = _arr(r, (d, (n + 2 * kv) * h), d**-0.5, dtype)
    pos = jnp.asarray(r.integers(0, 600, size=(b, t)), jnp.int32)
    rad = tfm.rope_radians(pos, h).reshape(b * t, -1)
    q, k, v = tfm._qkv({"qkv": {"w": w}}, x, config.GemmaConfig(width=d, depth=1, mlp_dim=64, num_heads=n,
                                                                 num_kv_heads=kv, head_dim=h), 1.0)
    want = jnp.concatenate([tfm.apply_rope(q, pos) * jnp.asarray(h**-0.5, dtype), tfm.apply_rope(k, pos), v], axis=2)
    for tile in ("16:16:32:1:4:3", "32:16:64:1:2:2"):
        got = ek.qkv_rope(x, w, jnp.cos(rad), jnp.sin(rad), num_heads=n, num_kv_heads=kv, tile=T(tile))
        _close(got, want, dtype)


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.bfloat16])
def test_geglu_and_matmul_residual_equal_xla(dtype):
    r = np.random.default_rng(1)
    b, t, d, f = 2, 16, 64, 128
    x = _arr(r, (b, t, d), 1.0, dtype)
    w = _arr(r, (d, 2 * f), d**-0.5, dtype)
    g, u = jnp.split(x @ w, 2, axis=-1)
    _close(ek.geglu(x, w, tile=T("16:16:32:1:4:3")), jax.nn.gelu(g, approximate=True) * u, dtype)
    hid = _arr(r, (b, t, f), 1.0, dtype)
    wd = _arr(r, (f, d), f**-0.5, dtype)
    for split in (1, 2, 4):  # the split-K partials (float32) give the same residual update
        _close(ek.matmul_residual(hid, wd, x, tile=T(f"16:16:32:{split}:4:3")), x + hid @ wd, dtype)


def test_shapes_that_do_not_divide_into_the_tile_are_refused_or_fall_back():
    assert not ek.supported("down", 33, 4096, 1024, ek.DEFAULT_TILES["down"])  # the first Euler step's 33 rows
    assert not ek.supported("qkv", 32, 128, 6 * 16, T("32:16:32:1:4:3"), 16)  # half head 8 < block_n 16
    assert ek.supported("gate", 33, 1, 1, None)  # "xla": always taken (by XLA)
    with pytest.raises(ValueError, match=r"\[33, 64\] x \[64, 32\] does not divide into tile"):
        ek.matmul_residual(jnp.zeros((1, 33, 64)), jnp.zeros((64, 32)), jnp.zeros((1, 33, 32)),
                           tile=T("16:16:32:1:4:3"))
    with pytest.raises(ValueError, match="expected"):
        ek.geglu(jnp.zeros((1, 16, 64)), jnp.zeros((32, 64)))
    with pytest.raises(ValueError, match="cos"):
        ek.qkv_rope(jnp.zeros((1, 16, 64)), jnp.zeros((64, 3 * 32)), jnp.zeros((16, 8)), jnp.zeros((16, 8)),
                    num_heads=1, num_kv_heads=1)


def test_tile_specs_parse_print_and_name_the_bad_field():
    assert str(T("32:16:128:4:4:3")) == "32:16:128:4:4:3" and T("xla") is None
    for bad, msg in (("32:16:128:4:4", "six positive integers"), ("32:24:128:1:4:3", "block_n"),
                     ("32:16:128:1:3:3", "num_warps"), ("8:16:128:1:4:3", "block_m")):
        with pytest.raises(ValueError, match=msg):
            T(bad)
    with pytest.raises(ValueError, match="expert_down_tile"):
        ImplConfig(expert_down_tile="32:16")
    with pytest.raises(ValueError, match="expert_matmul"):
        ImplConfig(expert_matmul="triton")
    impl = ImplConfig(expert_qkv_tile="xla", expert_out_tile="16:16:32:2:4:3")
    assert impl.expert_tiles == {"qkv": None, "out": T("16:16:32:2:4:3"), "gate": ek.DEFAULT_TILES["gate"],
                                "down": ek.DEFAULT_TILES["down"]}


def test_full_size_kernels_lower_for_cuda():
    """Pallas' Triton lowering runs at JAX lowering time, so shapes and ops Triton rejects fail here, on a CPU: a
    ``where`` between two scalars in the qkv kernel once failed only on the device."""
    sd, bf, f32 = jax.ShapeDtypeStruct, jnp.bfloat16, jnp.float32
    cfg = config.get_model_config("favla_full")
    e = cfg.expert
    tiles = {**ek.DEFAULT_TILES, **{k: v for k, v in ImplConfig().expert_tiles.items() if v is not None}}
    m, half = cfg.action_horizon, e.head_dim // 2
    for b in (1, 8):
        x = sd((b, m, e.width), bf)
        calls = {
            "qkv": (lambda h, w, c, s: ek.qkv_rope(h, w, c, s, num_heads=e.num_heads, num_kv_heads=e.num_kv_heads,
                                                    tile=tiles["qkv"]),
                    (x, sd((e.width, (e.num_heads + 2 * e.num_kv_heads) * e.head_dim), bf), sd((b * m, half), f32),
                     sd((b * m, half), f32))),
            "out": (lambda o, w, r: ek.matmul_residual(o, w, r, tile=tiles["out"]),
                    (sd((b, m, e.num_heads * e.head_dim), bf), sd((e.num_heads * e.head_dim, e.width), bf), x)),
            "gate": (lambda h, w: ek.geglu(h, w, tile=tiles["gate"]), (x, sd((e.width, 2 * e.mlp_dim), bf))),
            "down": (lambda h, w, r: ek.matmul_residual(h, w, r, tile=tiles["down"]),
                     (sd((b, m, e.mlp_dim), bf), sd((e.mlp_dim, e.width), bf), x)),
        }
        for kind, (fn, args) in calls.items():
            text = jax.jit(fn).trace(*args).lower(lowering_platforms=("cuda",)).as_text()
            assert text.count("xla.gpu.triton") == 1, kind


def test_denoise_with_the_expert_kernels_gives_the_same_actions():
    """End to end: the later Euler steps run the kernels (jaxpr), alone, mixed with XLA's products ("xla" tiles)
    and with the Pallas attention; the actions equal XLA's path's. A config whose shapes do not divide falls back."""
    cfg = config.get_model_config("favla_tiny", action_horizon=16, vlm={"head_dim": 32},
                                  expert={"width": 128, "head_dim": 32}, force={"num_tokens": 8},
                                  num_denoise_steps=3)  # the first step and two later ones: steps unroll
    params = model.prepare_inference_params(model.init_params(cfg, jax.random.key(0)), cfg)
    obs = testing.make_obs(cfg, 2)
    cache = jax.jit(model.prefill, static_argnums=1)(params, cfg, obs)
    noise = model.make_noise(cfg, jax.random.key(1), 2)
    small = dict(expert_matmul="pallas", expert_qkv_tile="16:16:32:1:4:3", expert_out_tile="16:16:32:2:4:3",
                 expert_gate_tile="16:16:32:1:4:3", expert_down_tile="16:16:32:2:4:3")
    every = {"qkv_rope", "geglu", "matmul_partials"}  # out and down both run split-K here
    variants = {
        "xla": ({}, set()),
        "kernels": (small, every),
        "mixed": ({**small, "expert_qkv_tile": "xla", "expert_gate_tile": "xla"}, {"matmul_partials"}),
        "kernels+attention": ({**small, "suffix_attention": "pallas", "suffix_attention_block_k": 16}, every),
        # a 256-column block does not divide the expert's width 128: the whole layer stays XLA's
        "no fit": ({**small, "expert_out_tile": "16:256:32:2:4:3"}, set()),
    }
    outs = {}
    for name, (kw, kernels) in variants.items():
        ic = ImplConfig(**kw)
        fn = lambda p, k, o, n, ic=ic: model.denoise(p, cfg, k, o, n, impl=ic)  # noqa: E731
        jaxpr = str(jax.make_jaxpr(fn)(params, cache, obs, noise))
        assert {k for k in every if f"favla_{k}" in jaxpr} == kernels, name
        outs[name] = np.asarray(jax.jit(fn)(params, cache, obs, noise))
    assert np.abs(outs["xla"]).max() > 0.1
    for name, out in outs.items():
        np.testing.assert_allclose(out, outs["xla"], rtol=2e-5, atol=2e-5, err_msg=name)
