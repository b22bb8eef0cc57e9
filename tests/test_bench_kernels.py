"""``python -m favla.kernels.bench``: the denoise kernels' sweep against XLA's ops (interpreted on the CPU)."""

from __future__ import annotations

import json

import jax.numpy as jnp
import pytest

from favla.kernels import bench as bk


def test_sweep_cli_times_attention_configs_and_checks_them_against_xla(tmp_path):
    out = tmp_path / "k.json"
    res = bk.main(["--config", "favla_tiny", "--dtype", "float32", "--model-overrides", "action_horizon=16",
                   "--attention", "16:2:4:2", "32:1:8:3", "16:2:4:2:2", "--adapter", "--repeat", "2", "--runs", "1",
                   "--out", str(out)])
    assert res["shapes"]["t"] == 16 and res["shapes"]["cache_len"] > 0
    att = [r for r in res["records"] if r["kernel"] == "attention"]
    # favla_tiny has 2 query heads per kv head: the third config runs both in one program
    assert [r["variant"] for r in att] == ["xla", "pallas bk16 s2 w4 st2", "pallas bk32 s1 w8 st3",
                                           "pallas bk16 s2 w4 st2 hp2"]
    for r in att:
        assert "error" not in r and r["us_per_call"] > 0
        assert r["max_abs_diff_vs_xla"] < 1e-5  # same masked attention (padding keys masked)
    assert [r["variant"] for r in res["records"] if r["kernel"] == "adapter"] == ["xla"]
    assert json.loads(out.read_text())["records"] == res["records"]
    assert "| attention | pallas bk16 s2 w4 st2 |" in out.with_suffix(".md").read_text()
    with pytest.raises(SystemExit):
        bk.main(["--attention", "64:3:4", "--out", str(out)])
    with pytest.raises(SystemExit):
        bk.main(["--adapter", "64:128:4:2:2", "--out", str(out)])


def test_adapter_configs_match_xla():
    s = {"b": 2, "t": 16, "d": 128, "n": 4, "force_tokens": 4}
    inp = bk.adapter_inputs(s, jnp.float32)
    variants = bk.adapter_variants(inp, [(32, 64, 4, 2), (64, 32, 2, 1), (64, 48, 4, 2)], s["n"], interpret=True)
    assert list(variants) == ["xla", "pallas bd32 c64 w4 st2", "pallas bd64 c32 w2 st1"]  # chunk 48: not a power of 2
    rows = bk.sweep("adapter", variants, inp["x"], repeat=2, runs=1)
    for r in rows:
        assert "error" not in r and r["max_abs_diff_vs_xla"] < 1e-5, r


def test_best_overrides_pick_the_fastest_agreeing_kernel_that_beats_xla():
    rec = lambda kind, v, us, diff=0.0, **c: {"kernel": kind, "variant": v, "us_per_call": us,  # noqa: E731
                                              "max_abs_diff_vs_xla": diff, **c}
    att = dict(block_k=32, splits=6, num_warps=8, heads_per_program=2)
    records = [rec("attention", "xla", 20.0), rec("attention", "a", 5.0, 0.5, **att),  # fastest, but wrong output
               rec("attention", "b", 7.0, 0.01, **att), rec("attention", "c", 9.0, **att),
               rec("adapter", "xla", 6.0), rec("adapter", "d", 8.0, block_d=64, num_warps=4),
               {"kernel": "adapter", "variant": "e", "error": "Triton: out of resources"}]
    best = bk.best_overrides(records)
    assert best["attention"]["variant"] == "b"
    assert best["attention"]["model_overrides"] == ["suffix_attention_block_k=32", "suffix_attention_splits=6",
                                                    "suffix_attention_warps=8", "suffix_attention_heads=2"]
    assert best["adapter"] is None  # XLA's ops stay faster
    assert best["denoise_variant"] == "pallas:6"
    assert bk.best_overrides(records[:1] + records[4:])["denoise_variant"] == "xla"


def test_products_and_layer_sweeps_check_the_expert_kernels_against_xla(tmp_path):
    out = tmp_path / "k.json"
    res = bk.main(["--config", "favla_tiny", "--dtype", "float32", "--model-overrides", "action_horizon=16",
                   "vlm={'head_dim': 32}", "expert={'width': 128, 'head_dim': 32}", "--kernels", "products", "layer",
                   "--products", "qkv=16:16:32:1:4:3", "out=16:16:32:2:4:3", "gate=16:16:32:1:4:3",
                   "down=16:16:32:1:4:3", "down=16:256:32:1:4:3", "--layer",
                   "16:16:32:1:4:3/16:16:32:2:4:3/16:16:32:1:4:3/16:16:32:2:4:3", "--runs", "1",
                   "--check-interpreter", "--out", str(out)])
    rows = {(r["kernel"], r["variant"]): r for r in res["records"]}
    # each product: XLA's ops and the one config that fits (down's 256-column block does not divide 128)
    fits = {"qkv": "16:16:32:1:4:3", "out": "16:16:32:2:4:3", "gate": "16:16:32:1:4:3", "down": "16:16:32:1:4:3"}
    layer = "pallas qkv=16:16:32:1:4:3 out=16:16:32:2:4:3 gate=16:16:32:1:4:3 down=16:16:32:2:4:3"
    assert sorted(rows) == sorted([(k, v) for k, tile in fits.items() for v in ("xla", f"pallas {tile}")]
                                  + [("layer", "xla"), ("layer", layer)])
    for r in rows.values():
        assert "error" not in r and r["max_abs_diff_vs_xla"] < 1e-4 and r["xla_abs_max"] > 0.1, r
        if r["variant"] != "xla" and r["kernel"] != "layer":
            assert r["max_abs_diff_vs_interpreter"] == 0.0  # on the CPU both are the interpreter
    # the winners follow the measured times (which side wins on the CPU is timing, so not asserted): a product
    # names its kernel's tile only where that beat XLA's ops, and the overrides appear only if one did
    won = {}
    for kind, tile in fits.items():
        kern, xla = rows[(kind, f"pallas {tile}")]["us_per_call"], rows[(kind, "xla")]["us_per_call"]
        won[kind] = tile if kern < xla else "xla"
        assert res["best"]["products"][kind]["tile"] == won[kind] if "products" in res["best"] else won[kind] == "xla"
    assert res["best"].get("products_model_overrides") == (
        ["expert_matmul=pallas"] + [f"expert_{k}_tile={v}" for k, v in won.items()]
        if any(v != "xla" for v in won.values()) else None)
    with pytest.raises(SystemExit):
        bk.main(["--products", "mlp=16:16:32:1:4:3", "--out", str(out)])
    for bad in ("16:16:32:1:4:3", "xla///"):
        with pytest.raises(SystemExit):
            bk.main(["--layer", bad, "--out", str(out)])


def test_best_products_keep_xla_where_no_kernel_beats_it():
    rec = lambda kind, v, busy, diff=0.0, tile=None: {  # noqa: E731
        "kernel": kind, "variant": v, "us_per_call": 99.0, "busy_us_per_call": busy, "max_abs_diff_vs_xla": diff,
        "xla_abs_max": 4.0, **({"tile": tile} if tile else {})}
    records = [rec("qkv", "xla", 13.7), rec("qkv", "a", 6.5, 0.3, "32:16:128:1:4:4"),  # off by 7%: refused
               rec("qkv", "b", 8.0, 0.03, "32:16:64:1:4:4"), rec("gate", "xla", 7.1),
               rec("gate", "c", 8.5, 0.06, "32:32:64:1:4:6")]
    best = bk.best_overrides(records)
    assert best["products"]["qkv"]["tile"] == "32:16:64:1:4:4" and best["products"]["gate"]["tile"] == "xla"
    assert best["products_model_overrides"] == ["expert_matmul=pallas", "expert_qkv_tile=32:16:64:1:4:4",
                                                "expert_gate_tile=xla"]
