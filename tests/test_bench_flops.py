"""favla.bench.flops: the analytical FLOP ledgers against two independent counts.

1. ``jaxpr_flops``: the dot_general / conv FLOPs of the jaxpr of the REAL functions (prefill, denoise, and the
   gradient of compute_loss w.r.t. the trainable leaves, as the train step takes it). Exact match expected (rel 1e-3:
   the only slack is ForceVLA's block, whose recomputation under remat differs by a few products).
2. XLA's ``cost_analysis()`` of the compiled prefill on CPU, on a depth-1 config (XLA counts a while/scan body once,
   so deeper configs undercount by the trip count). It also counts element-wise work, so it must lie within
   [1.0, 1.06] x the matmul count (measured 1.026 at tiny width).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import pytest

from favla.bench import flops
from favla.models import config as mcfg
from favla.models import model, testing
from favla.models.impl import ImplConfig

B = 2


def _abstract(cfg):
    return jax.eval_shape(lambda: model.init_params(cfg, jax.random.key(0)))


def _train_grad_flops(cfg, b, impl=ImplConfig()):
    """FLOPs of grad(compute_loss) w.r.t. the trainable leaves only (the frozen ones closed over as inputs)."""
    params = _abstract(cfg)
    mask = jax.tree.leaves(model.trainable_mask(params, cfg))
    leaves, tdef = jax.tree.flatten(params)
    batch = testing.make_batch(cfg, b)

    def loss(train_leaves, frozen_leaves):
        it, fz = iter(train_leaves), iter(frozen_leaves)
        full = jax.tree.unflatten(tdef, [next(it) if m else next(fz) for m in mask])
        return model.compute_loss(full, cfg, jax.random.key(1), batch, train=True, impl=impl)[0]

    tl = [x for x, m in zip(leaves, mask) if m]
    fz = [x for x, m in zip(leaves, mask) if not m]
    return flops.jaxpr_flops(jax.make_jaxpr(jax.grad(loss))(tl, fz))


CASES = [
    ("favla_tiny", {}),
    ("favla_tiny", {"lora": True}),
    ("pi0_tiny", {"lora": True}),
    ("ta_vla_tiny", {}),
    ("forcevla_tiny", {}),
    ("favla_tiny", {"adapter_layers": (1,)}),
]


@pytest.mark.parametrize("name,overrides", CASES)
def test_inference_ledgers_match_jaxpr(name, overrides):
    cfg = mcfg.get_model_config(name, **overrides)
    params = _abstract(cfg)
    obs = testing.make_obs(cfg, B)
    counted_p = flops.jaxpr_flops(jax.make_jaxpr(lambda p, o: model.prefill(p, cfg, o))(params, obs))
    cache = jax.eval_shape(lambda p, o: model.prefill(p, cfg, o), params, obs)
    noise = jnp.ones((B, cfg.action_horizon, cfg.action_dim))
    counted_d = flops.jaxpr_flops(
        jax.make_jaxpr(lambda p, c, o, n: model.denoise(p, cfg, c, o, n))(params, cache, obs, noise)
    )
    assert flops.prefill_cost(cfg, B).flops == pytest.approx(counted_p, rel=1e-6)
    assert flops.denoise_cost(cfg, B).flops == pytest.approx(counted_d, rel=1e-6)
    # A cycle is its parts; one denoise step is 1/K of the steps' work plus the per-call context.
    cyc = flops.cycle_cost(cfg, B, 4)
    assert cyc.flops == pytest.approx(counted_p + 4 * counted_d, rel=1e-6)


@pytest.mark.parametrize(
    "name,overrides",
    [("favla_tiny", {}), ("favla_tiny", {"lora": True}), ("favla_tiny", {"lora": True, "remat": False}),
     ("favla_tiny", {"lora": {"freeze_vision": True}}), ("pi0_tiny", {"lora": True}), ("ta_vla_tiny", {}),
     ("forcevla_tiny", {})],
)
def test_train_ledger_matches_jaxpr_of_the_gradient(name, overrides):
    cfg, impl = mcfg.get_configs(name, **overrides)
    assert flops.train_step_cost(cfg, B, impl=impl).flops == pytest.approx(_train_grad_flops(cfg, B, impl), rel=1e-3)


def test_lora_backward_skips_frozen_vision_and_weight_grads():
    """Under LoRA the frozen decoder weights get no weight gradient, but the decoder's activations still need the data
    gradient: backward ~ 1x the decoder forward, not 2x. SigLIP trains (a full backward) unless
    ``lora.freeze_vision``, which leaves it no backward at all."""
    full = mcfg.get_model_config("favla_tiny")
    lo, no_remat = mcfg.get_configs("favla_tiny", lora=True, remat=False)
    frozen_vis = mcfg.get_model_config("favla_tiny", lora={"freeze_vision": True})
    led_full, led_lo = flops.train_ledger(full, B), flops.train_ledger(lo, B, no_remat)

    def vis_bwd(led):
        return sum(p.flops * (p.lhs_tangent + p.rhs_grad) for p in led.items if p.name.startswith("vision"))

    led_frozen_vis = flops.train_ledger(frozen_vis, B, no_remat)
    assert vis_bwd(led_frozen_vis) == 0
    assert vis_bwd(led_lo) == vis_bwd(led_full) > 0
    dec = [p for p in led_lo.items if p.name in ("decoder.q", "decoder.kv", "decoder.gating", "decoder.linear")]
    assert dec and all(p.lhs_tangent and not p.rhs_grad for p in dec)
    # whole backward with SigLIP frozen: on the tiny model (widths 64/32) the rank-16/32 LoRA products cost more than
    # the weight gradients LoRA skips, so SigLIP's backward alone would tip the sum
    assert led_frozen_vis.backward() < led_full.backward()


def test_bytes_and_floors():
    cfg = mcfg.get_model_config("favla_tiny", dtype="bfloat16", param_dtype="bfloat16")
    d1 = flops.denoise_cost(cfg, 1, steps=1)
    d10 = flops.denoise_cost(cfg, 1, steps=10)
    # Every Euler step re-reads the expert's weights and the prefix cache: bytes grow ~linearly with K.
    assert d10.bytes > 8 * (d1.bytes - d1.bytes_parts["weights_once"])
    p = flops.prefill_cost(cfg, 1)
    assert p.bytes_parts["weights"] < flops._param_bytes_by_group(cfg, 2.0)["total"]  # embedding: prompt rows only
    f = p.floor_ms(matmul_tflops=1.0, hbm_tb_s=1.0)
    assert f["floor_ms"] == max(f["compute_ms"], f["memory_ms"])
    assert f["compute_ms"] == pytest.approx(p.flops / 1e12 * 1e3)
    rep = flops.report(cfg, [1], 1.0, 1.0)
    c4 = rep["paths"]["1"]["cycle_n4"]
    pre, den = rep["paths"]["1"]["prefill"], rep["paths"]["1"]["denoise"]
    # A cycle runs its parts one after the other: its floor is the sum of their floors.
    assert c4["floor_ms"] == pytest.approx(pre["floor_ms"] + 4 * den["floor_ms"])


def test_cost_analysis_agrees_on_depth_one():
    cfg = mcfg.get_model_config(
        "favla_tiny", vision={"depth": 1}, vlm={"depth": 1}, expert={"depth": 1}, variance_readout_layers=1
    )
    params = model.init_params(cfg, jax.random.key(0))
    obs = testing.make_obs(cfg, B)
    compiled = jax.jit(lambda p, o: model.prefill(p, cfg, o)).lower(params, obs).compile()
    ca = compiled.cost_analysis()
    ca = ca[0] if isinstance(ca, (list, tuple)) else ca
    ratio = ca["flops"] / flops.prefill_cost(cfg, B).flops
    assert 1.0 <= ratio <= 1.06, ratio


def test_train_bytes_count_frozen_weights_at_the_compute_dtype():
    lo, no_remat = mcfg.get_configs("favla_tiny", lora=True, dtype="bfloat16", remat=False)
    n_cast, nbytes = flops._frozen_cast_count(lo)
    frozen = sum(x.size for x, t in zip(jax.tree.leaves(_abstract(lo)),
                                        jax.tree.leaves(model.trainable_mask(_abstract(lo), lo))) if not t)
    assert nbytes == 2.0 and 0 < n_cast <= frozen
    on = flops.train_step_cost(lo, B, impl=no_remat)
    off = flops.train_step_cost(lo, B, frozen_in_compute_dtype=False, impl=no_remat)
    assert off.bytes_parts["weights"] - on.bytes_parts["weights"] == pytest.approx(n_cast * 2.0 * 2)  # fwd + bwd
    assert on.flops == off.flops
    f32 = mcfg.get_model_config("favla_tiny", lora=True)  # float32 compute: nothing is cast
    assert flops.train_step_cost(f32, B).bytes == flops.train_step_cost(f32, B, frozen_in_compute_dtype=False).bytes


def test_roofline_takes_the_best_matmul_size_and_rates_follow_times():
    from favla.bench import roofline

    res = roofline.measure(sizes=(64, 128), copy_gib=1 / 1024)
    by = res["matmul_by_size"]
    assert [r["size"] for r in by] == [64, 128]
    assert res["matmul"] == max(by, key=lambda r: r["tflops"])
    for r in by:
        assert r["tflops"] == pytest.approx(2 * r["size"] ** 3 / (r["median_ms"] * 1e-3) / 1e12)
        assert r["tflops_best"] >= r["tflops"] > 0
    c = res["copy"]
    assert c["tb_s"] == pytest.approx(2 * 2 * (2**20 // 2) / (c["median_ms"] * 1e-3) / 1e12)


def _train_record(b, args, temp):
    return {"batch_size": b, "xla_memory_bytes": {"argument_size_in_bytes": args, "temp_size_in_bytes": temp}}


def test_largest_batch_prediction_is_linear_in_compiled_bytes_and_errs_small():
    from favla.bench import train as btrain

    gib = 2**30
    # Two sizes on the line bytes = 10 GiB + 1 GiB * b: a 40 GiB card with 10% headroom holds 26 samples -> 24.
    recs = [_train_record(8, 10 * gib, 8 * gib), _train_record(16, 10 * gib, 16 * gib)]
    assert btrain.predict_max_batch(recs, 40 * gib) == 24
    assert btrain.predict_max_batch(recs, 40 * gib, multiple=1) == 26
    fixed_temp = [_train_record(8, 10 * gib, 2 * gib + 8 * gib), _train_record(16, 10 * gib, 2 * gib + 16 * gib)]
    one = btrain.predict_max_batch(fixed_temp[:1], 40 * gib, multiple=1)
    two = btrain.predict_max_batch(fixed_temp, 40 * gib, multiple=1)
    assert one < two == 24  # one size charges the fixed temporaries per sample: the prediction errs small
    for b in (one, two):  # and never exceeds the budget on the true line
        assert 12 * gib + b * gib <= 0.9 * 40 * gib
    with pytest.raises(ValueError, match="cannot fit"):
        btrain.predict_max_batch(recs, 10 * gib)
    with pytest.raises(ValueError, match="xla_memory_bytes"):
        btrain.predict_max_batch([{"batch_size": 8, "xla_memory_bytes": {"error": "unimplemented"}}], 40 * gib)


def test_bench_train_max_batch_needs_a_memory_limit_before_compiling(capsys):
    from favla.bench import train as btrain

    with pytest.raises(SystemExit, match="memory-limit-gb"):  # the CPU reports no bytes_limit
        btrain.main(["--config", "gear", "--model-size", "tiny", "--batch-size", "2", "max"])
    with pytest.raises(SystemExit, match="positive integers"):
        btrain.main(["--config", "gear", "--batch-size", "8", "huge"])


def test_bench_train_times_the_trainers_step_and_profiles_it(tmp_path, monkeypatch):
    """``favla.bench.train`` end to end at the tiny size: one row per batch size in JSON, the throughput consistent
    with the step time, and with ``--profile`` a kernel summary of one more step. The row records ``XLA_FLAGS``
    (a GPU flag A/B), which keeps rows that differ only in it apart."""
    import json

    from favla.bench import train as btrain

    flag = "--xla_gpu_enable_dynamic_slice_fusion=true"  # read by the record only: the backend is already up
    monkeypatch.setenv("XLA_FLAGS", flag)
    out = tmp_path / "t.json"
    (rec,) = btrain.main(["--config", "gear", "--model-size", "tiny", "--batch-size", "2", "--steps", "1",
                          "--warmup", "1", "--profile", "--model-overrides", "remat=False", "--out", str(out)])
    assert rec["batch_size"] == 2 and rec["steps_timed"] == 1
    assert rec["samples_per_s"] == pytest.approx(2e3 / rec["step_ms_median"])
    assert rec["profile"]["calls"] == 1 and rec["profile"]["/host:CPU"]["n_events"] > 0
    assert rec["profile"]["hlo_available"]  # the step's optimized HLO, to name GPU kernels' ops and source lines
    assert json.loads(out.read_text())[0]["profile"]["calls"] == 1
    assert rec["xla_flags"] == flag and flag in btrain.markdown([rec])
    assert btrain._key(rec) != btrain._key(dict(rec, xla_flags=None))
    # an A/B of model options (e.g. vision_attention=cudnn) keeps one row per option set
    assert rec["model_overrides"] == ["remat=False"] and "| remat=False |" in btrain.markdown([rec])
    assert btrain._key(rec) != btrain._key(dict(rec, model_overrides=[]))
    assert rec["ordered_reduction"] is False  # and an A/B of the reduction order keeps one row per setting
    assert btrain._key(rec) != btrain._key(dict(rec, ordered_reduction=True))
    assert btrain._key(rec) == btrain._key({k: v for k, v in rec.items() if k != "ordered_reduction"})  # old rows
