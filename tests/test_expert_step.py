"""favla.kernels.expert_step: the action expert's later Euler step (every layer) as one persistent Pallas kernel,
interpreted on the CPU, equals the layers as XLA runs them; denoise through it gives the same actions; at the full
model's shapes it lowers for CUDA as one launch; bad specs and shapes are refused, naming the field."""

import dataclasses
import json

import jax
import jax.extend.core
import jax.numpy as jnp
import numpy as np
import pytest

from favla.kernels import bench as bench_kernels
from favla.kernels import step_kernel
from favla.kernels import expert_step
from favla.models import config, model, testing, transformer
from favla.models.impl import ImplConfig

K = expert_step.StepKernel.parse
# the smallest shapes the kernel takes: half a head (16) = block_n, heads x force tokens = 16
SMALL = dict(action_horizon=16, vlm={"head_dim": 32}, expert={"width": 64, "head_dim": 32}, force={"num_tokens": 8})
SHAPES = {"b": 2, "t": 16, "cache_len": 40}


def _cfg(variant="favla", **kw):
    return config.get_model_config(f"{variant}_tiny", **{**SMALL, **kw})


@pytest.mark.parametrize("variant,dtype,spec", [
    ("favla", "float32", "16:16:16:1:4:3:0"),  # one key split: the attention writes its output directly
    ("favla", "float32", "16:32:16:3:4:3:0"),  # three splits (uneven key blocks per split) and their merge
    ("favla", "bfloat16", "16:16:16:4:4:3:0"),
    ("favla", "float32", "16:16:16:4:4:3:0:4"),  # out / down contractions split 4 ways, the last split adds them
    ("favla", "bfloat16", "16:16:16:1:4:3:0:2"),
    ("favla", "float32", "16:16:16:4:4:3:0:2:0"),  # the weights stored [in, out]
    ("pi0", "float32", "16:16:16:4:4:3:0"),  # no force adapter: no ping-pong buffer, one phase fewer
    # heads of 64: the merge in two column items per head, Q/K/V tiles of 32 columns against 16 elsewhere
    ("favla64", "float32", "16:16:16:3:4:3:0:2:1:32"),
    ("favla64", "bfloat16", "16:16:16:4:4:3:0:1:1:16"),
])
def test_step_kernel_equals_the_layers_in_xla(variant, dtype, spec):
    """Against ``transformer.forward`` with the adapter hook over a masked cache, 2 batch rows, random norm gains:
    float32 to 1e-5; bf16 within 2% of the output's scale (rounding the folded weight instead of the normed rows).
    Every barrier is counted (interpreted: one program, phases x depth arrivals)."""
    wide = {"vlm": {"head_dim": 64}, "expert": {"width": 64, "head_dim": 64}} if variant == "favla64" else {}
    variant = variant.removesuffix("64")
    cfg = _cfg(variant, dtype=dtype, **wide)
    inp = step_kernel.step_inputs(SHAPES, cfg, jnp.dtype(dtype), (K(spec),))
    args = {k: v for k, v in inp.items() if k != "x"}
    want = np.asarray(jax.jit(lambda x, a: step_kernel.xla_step(x, a, cfg))(inp["x"], args), np.float32)
    got, cnt = jax.jit(lambda x, a: step_kernel.kernel_step(x, a, cfg, K(spec), True))(inp["x"], args)
    scale = np.abs(want).max()
    assert scale > 0.5
    tol = 1e-5 if dtype == "float32" else 0.02 * scale
    np.testing.assert_allclose(np.asarray(got, np.float32), want, rtol=0, atol=tol)
    counts = step_kernel.check_counters(inp, cfg, K(spec), True)
    splits = expert_step.splits_used(K(spec), inp["k_cache"].shape[2])
    assert counts == {"arrivals": counts["expected_arrivals"], "timeouts": 0,
                      "expected_arrivals": expert_step.phases_per_layer(splits, variant == "favla") * cfg.expert.depth}
    assert [int(v) for v in cnt] == [counts["arrivals"], 0]


def _perturbed_params(cfg, seed=0):
    """init_params with the zero-initialised norm gains and adapter output projections made random (else the
    kernel's norm folding and adapter phase would be checked against zeros)."""
    r = np.random.default_rng(seed)

    def f(path, a):
        keys = "/".join(str(getattr(k, "key", k)) for k in path)
        if "norm" in keys or ("force_adapter" in keys and "attn_vec" in keys):
            return a + jnp.asarray(r.normal(size=a.shape) * 0.2, a.dtype)
        return a

    return jax.tree_util.tree_map_with_path(f, model.init_params(cfg, jax.random.key(0)))


def _kernel_rows(jaxpr) -> set:
    """The row counts (``x``'s token axis) of every ``expert_step`` call in a jaxpr, nested jaxprs included."""
    rows = set()
    for eqn in jaxpr.eqns:
        if eqn.primitive.name in ("pjit", "jit") and eqn.params.get("name") == "expert_step":
            rows.add(eqn.invars[0].aval.shape[1])
        for sub in jax.extend.core.jaxprs_in_params(eqn.params):
            rows |= _kernel_rows(sub)
    return rows


def test_denoise_with_the_step_kernel_gives_the_same_actions():
    """End to end: every Euler step runs the kernel (jaxpr: the first on the state token + 16 action tokens padded
    to 32 rows, with the context tokens' keys kept, the later ones on the 16 action tokens), with the prepared
    stacked weights, with weights stacked per call (params prepared without expert_step), with the adapter on some
    layers only (gated, stacked adapter params); the actions equal XLA's path's. A kernel that does not fit the
    shapes falls back to XLA. Three Euler steps (the first and two later ones, the loop included): with prepared
    params the steps unroll, and each interpreted kernel call is a large program to compile."""
    base = _cfg(num_denoise_steps=3)
    obs = testing.make_obs(base, 2)
    noise = model.make_noise(base, jax.random.key(1), 2)
    step = dict(expert_step="pallas", expert_step_kernel="16:32:16:4:4:3:0")
    variants = {  # name: (config overrides, prepare with the kernel's config, the kernel's row counts in the jaxpr)
        "xla": ({}, True, set()),
        "kernel": (step, True, {32, 16}),
        "stacked per call": (step, False, {32, 16}),
        # the context tokens recomputed at every step: all ten steps on the 17-token suffix
        "no context cache": ({**step, "cache_context_tokens": False}, True, {32}),
        "no fit": ({**step, "expert_step_kernel": "32:32:16:4:4:3:0"}, True, set()),  # block_n 32 > half head 16
    }
    outs = {}
    for adapted in (None, (1,)):
        raw = _perturbed_params(dataclasses.replace(base, adapter_layers=adapted))
        for name, (kw, prep_with, kernel) in variants.items():
            c, ic = dataclasses.replace(base, adapter_layers=adapted), ImplConfig(**kw)
            params = model.prepare_inference_params(
                raw, c, impl=ic if prep_with else dataclasses.replace(ic, expert_step="xla"))
            assert list(params.get("expert_step", {})) == (["nk"] if prep_with and kw.get("expert_step") else [])
            cache = jax.jit(model.prefill, static_argnums=1)(params, c, obs)
            fn = lambda p, k, o, n, c=c, ic=ic: model.denoise(p, c, k, o, n, impl=ic)  # noqa: E731
            assert _kernel_rows(jax.make_jaxpr(fn)(params, cache, obs, noise).jaxpr) == kernel, name
            outs[adapted, name] = np.asarray(jax.jit(fn)(params, cache, obs, noise))
        ref = outs[adapted, "xla"]
        assert np.abs(ref).max() > 0.1
        for name in variants:
            np.testing.assert_allclose(outs[adapted, name], ref, rtol=2e-5, atol=2e-5, err_msg=f"{adapted} {name}")
    assert np.abs(outs[None, "xla"] - outs[(1,), "xla"]).max() > 1e-3  # the adapter layers matter


def test_full_size_step_kernel_lowers_for_cuda():
    """Pallas' Triton lowering runs at JAX lowering time, so ops Triton rejects fail here, on a CPU (jnp's ``%``
    and a multiple_of hint on a constant did, in the first version)."""
    sd, bf, f32 = jax.ShapeDtypeStruct, jnp.bfloat16, jnp.float32
    cfg, ic = config.get_configs("favla_full", dtype="bfloat16", expert_step="pallas")
    e = cfg.expert
    depth, d, f, n, kvh, hd, t = e.depth, e.width, e.mlp_dim, e.num_heads, e.num_kv_heads, e.head_dim, 32
    s, mm = model.context_keys_padded(cfg, ic.prefill_len(cfg) + 1, ic), n * cfg.force.num_tokens
    kn = {"qkv": (d, (n + 2 * kvh) * hd), "out": (n * hd, d), "gate_up": (d, 2 * f), "down": (f, d)}
    default = ic.expert_step_kernel_spec
    for b, spec in ((1, default), (8, default), (1, K("16:128:32:16:4:3:0:4")), (1, K("16:128:32:16:4:3:0:1:0")),
                    (1, K("32:256:32:16:4:3:0:4:1:16"))):
        weights = {k: sd((depth, *(v[::-1] if spec.weights_nk else v)), bf) for k, v in kn.items()}
        args = (sd((b, t, d), bf), weights, sd((depth, b, s, kvh, hd), bf), sd((depth, b, s, kvh, hd), bf),
                sd((b, s), f32), sd((b * t, hd // 2), f32), sd((b * t, hd // 2), f32), sd((b, depth, d, mm), bf),
                sd((b, depth, mm, d), bf))
        fn = lambda *a, spec=spec: expert_step.expert_step(*a, num_heads=n, kernel=spec)  # noqa: E731
        text = jax.jit(fn).trace(*args).lower(lowering_platforms=("cuda",)).as_text()
        assert text.count("xla.gpu.triton") == 1, (b, spec)
    # the sweep's operands at full size, from shapes alone (random keys at full size would take minutes here)
    shapes = bench_kernels._shapes(cfg, 1)
    inp = jax.eval_shape(lambda: step_kernel.step_inputs(shapes, cfg, bf, (default, K("16:128:64:16:4:3:0:1:0"))))
    assert set(inp["stacked"]) == {"nk", "kn"} and len(inp["layers"]) == depth == len(inp["adapter"]["pre"])
    assert inp["k_cache"].shape[2] % 64 == 0 and inp["k_cache"].shape[2] > shapes["cache_len"]


def test_skipping_every_phase_leaves_the_rows_and_counts_every_barrier():
    cfg = _cfg()
    inp = step_kernel.step_inputs({**SHAPES, "b": 1}, cfg, jnp.float32)
    a = {k: v for k, v in inp.items() if k != "x"}
    kern = K("16:16:16:2:4:3:0")
    x, _ = step_kernel.kernel_step(inp["x"], a, cfg, kern, True, skip=expert_step.PHASES)
    ref = transformer.rms_norm(inp["x"], inp["final_scale"])
    np.testing.assert_allclose(np.asarray(x), np.asarray(ref), rtol=1e-6, atol=1e-6)
    assert step_kernel.check_counters(inp, cfg, kern, True)["arrivals"] > 0
    with pytest.raises(ValueError, match="skip"):
        step_kernel.kernel_step(inp["x"], a, cfg, kern, True, skip=("attention",))


def test_step_kernel_specs_and_shapes_are_refused_naming_the_field():
    assert str(K("16:128:32:16:4:3:0")) == "16:128:32:16:4:3:0" and K("") == expert_step.StepKernel()
    assert str(K("16:128:32:16:4:3:0:4")) == "16:128:32:16:4:3:0:4" and K("16:128:32:16:4:3:0:1").split_k == 1
    assert str(K("16:128:32:16:4:3:0:1:0")) == "16:128:32:16:4:3:0:1:0" and K("16:128:32:16:4:3:0").weights_nk == 1
    assert str(K("16:128:32:16:4:3:0:1:1:32")) == "16:128:32:16:4:3:0:1:1:32" and K("32:128:32:16:4:3:0").qkv_cols == 32
    assert K("32:128:32:16:4:3:0:1:1:16").qkv_cols == 16
    for bad, msg in (("16:128:32:16:4:3", "seven to ten integers"), ("16:128:32:16:4:3:0:0", "split_k"),
                     ("16:128:32:16:4:3:0:1:2", "weights_nk"), ("16:128:32:16:4:3:0:1:1:24", "qkv_block_n"),
                     ("24:128:32:16:4:3:0", "block_n"),
                     ("16:128:32:0:4:3:0", "attn_splits"), ("16:128:32:16:3:3:0", "num_warps")):
        with pytest.raises(ValueError, match=msg):
            K(bad)
    with pytest.raises(ValueError, match="expert_step_kernel"):
        ImplConfig(expert_step_kernel="16:16")
    with pytest.raises(ValueError, match="expert_step"):
        ImplConfig(expert_step="triton")
    cfg = _cfg()
    inp = step_kernel.step_inputs(SHAPES, cfg, jnp.float32, (K(""), K("16:16:16:1:4:3:0:1:0")))
    qk, vo = expert_step.adapter_operands(inp["adapter"]["query_scales"], inp["adapter"]["pre"], None)
    stacked = inp["stacked"]["nk"]
    args = [inp["x"], stacked, inp["k_cache"], inp["v_cache"], inp["bias"], inp["cos"], inp["sin"], qk, vo]
    call = lambda *a, **kw: expert_step.expert_step(*a, num_heads=cfg.expert.num_heads, interpret=True, **kw)  # noqa
    with pytest.raises(ValueError, match=r"weights\['down'\] \(64, 64\) \(expected \(2, 64, 64\)\)"):
        call(*args[:1], {**stacked, "down": stacked["down"][0]}, *args[2:])
    with pytest.raises(ValueError, match=r"weights\['qkv'\] \(2, 64, 128\) \(expected \(2, 128, 64\)\)"):
        call(*args[:1], inp["stacked"]["kn"], *args[2:])  # the [in, out] layout for an nk kernel
    with pytest.raises(ValueError, match="key_bias"):
        call(*args[:4], inp["bias"][:, :-16], *args[5:])
    with pytest.raises(ValueError, match="qk and vo go together"):
        call(*args[:-1], None)
    with pytest.raises(ValueError, match="do not fit kernel 32:"):
        call(*args, kernel=K("32:16:16:1:4:3:0"))  # block_n 32 > half a head
    with pytest.raises(ValueError, match="do not fit kernel 16:"):
        call(*args, kernel=K("16:16:16:1:4:3:0:1:1:32"))  # Q/K/V tiles of 32 > half a head
    # 3 batch rows: 48 tokens in all, not a power of two (Triton's block shapes)
    assert not expert_step.supported(3, 16, 64, 64, 2, 1, 32, 48, 8, K("16:16:16:1:4:3:0"))
    assert expert_step.supported(4, 16, 64, 64, 2, 1, 32, 48, 8, K("16:16:16:1:4:3:0"))


def test_step_sweep_cli_checks_counters_and_writes_tables(tmp_path):
    out = tmp_path / "k.json"
    res = bench_kernels.main(["--config", "favla_tiny", "--dtype", "float32", "--kernels", "step", "--runs", "1",
                              "--step", "16:16:16:2:4:3:0", "--step-skip", "attn+merge", "--out", str(out),
                              "--model-overrides",
                              "action_horizon=16", "vlm={'head_dim': 32}", "expert={'width': 64, 'head_dim': 32}",
                              "force={'num_tokens': 8}"])
    rows = {r["variant"]: r for r in json.loads(out.read_text())["records"]}
    assert set(rows) == {"xla", "step 16:16:16:2:4:3:0", "step 16:16:16:2:4:3:0 -attn+merge"} and res["records"]
    # without the attention its output differs (NaN where it reads buffers never written); never the sweep's best
    assert rows["step 16:16:16:2:4:3:0 -attn+merge"]["skip"] == "attn+merge"
    assert not rows["step 16:16:16:2:4:3:0 -attn+merge"]["max_abs_diff_vs_xla"] <= 1e-3
    fake = [dict(rows["xla"], us_per_call=10.0), dict(rows["step 16:16:16:2:4:3:0"], us_per_call=5.0),
            dict(rows["step 16:16:16:2:4:3:0 -attn+merge"], us_per_call=1.0, max_abs_diff_vs_xla=0.0)]
    fake = [{k: v for k, v in r.items() if k != "busy_us_per_call"} for r in fake]
    assert bench_kernels.best_overrides(fake)["step"]["variant"] == "step 16:16:16:2:4:3:0"
    with pytest.raises(SystemExit):
        bench_kernels.main(["--kernels", "step", "--step-skip", "attn+bogus"])
    r = rows["step 16:16:16:2:4:3:0"]
    assert r["counters"]["arrivals"] == r["counters"]["expected_arrivals"] > 0 and r["counters"]["timeouts"] == 0
    assert r["max_abs_diff_vs_xla"] < 1e-5 and "step" in out.with_suffix(".md").read_text()
    # 2 layers of [64, 128] + [64, 64] + [128, 64] + [64, 64] float32 weights
    assert r["weight_bytes"] == 2 * 4 * (64 * 128 + 64 * 64 + 128 * 64 + 64 * 64) and r["weights_tb_s"] > 0
