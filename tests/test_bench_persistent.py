"""favla.kernels.persistent: the persistent chain kernel (interpreted, one program) equals XLA's chain, counts every
barrier, lowers for CUDA at full size, refuses bad configs and shapes; kernels.bench's persistent sweep records it."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.extend import core as jcore

from favla.kernels import bench as bk
from favla.kernels import persistent as P


def _run(inp, spec):
    s = inp["stacked"]
    return P.persistent_chain(inp["x"], s["qkv"], s["out"], s["gate_up"], s["down"], cfg=P.PersistentConfig.parse(spec))


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.bfloat16])
def test_chain_equals_xla_and_passes_every_barrier(dtype):
    depth = 3
    inp = P.chain_inputs(m=32, d=64, q=96, a=64, f=128, depth=depth, dtype=dtype)
    want = np.asarray(P.xla_chain(inp["x"], inp["layers"]), np.float32)
    tol = 1e-5 if dtype == jnp.float32 else 2e-2 * np.abs(want).max()  # bf16: a few ulps of the largest value
    for spec in ("16:32:4:2:0", "32:16:4:2:0", "16:32:4:2:0:full_atomic"):  # tiles narrower / wider than a step
        x, cnt = _run(inp, spec)
        assert x.dtype == dtype and x.shape == inp["x"].shape
        np.testing.assert_allclose(np.asarray(x, np.float32), want, atol=tol, rtol=tol)
        assert list(np.asarray(cnt)) == [4 * depth, 0]  # one program: four barriers per layer, no timeout
    x, cnt = _run(inp, "16:32:4:2:0:barriers")  # the waits alone leave the rows as they were
    np.testing.assert_array_equal(np.asarray(x), np.asarray(inp["x"]))
    assert list(np.asarray(cnt)) == [4 * depth, 0]
    x, cnt = _run(inp, "16:32:4:2:0:no_barrier")  # the products alone (one program: nothing to race with)
    np.testing.assert_allclose(np.asarray(x, np.float32), want, atol=tol, rtol=tol)
    assert list(np.asarray(cnt)) == [0, 0]
    assert P.check_counters(inp, P.PersistentConfig.parse("16:32:4:2:0"), None) == {
        "arrivals": 4 * depth, "timeouts": 0, "expected_arrivals": 4 * depth}


def test_full_size_chain_lowers_for_cuda():
    # favla_full's expert (width 1024, 8 + 2 x 1 heads of 256, mlp 4096, 18 layers) at batch 1: lowering builds the
    # Triton IR here, so a construct Triton cannot take fails on the CPU, not in a device call
    S = lambda *s: jax.ShapeDtypeStruct(s, jnp.bfloat16)  # noqa: E731
    args = (S(32, 1024), S(18, 1024, 2560), S(18, 2048, 1024), S(18, 1024, 8192), S(18, 4096, 1024))
    for spec in ("16:128:4:3:132", "32:64:4:4:132:barriers", "16:128:4:3:132:full_atomic"):
        c = P.PersistentConfig.parse(spec)
        text = jax.jit(lambda *a, c=c: P.persistent_chain(*a, cfg=c)).trace(*args).lower(
            lowering_platforms=("cuda",)).as_text()
        assert text.count("__gpu$xla.gpu.triton") == 1  # one launch for the whole chain


def _eqns(j):
    for e in getattr(j, "jaxpr", j).eqns:
        yield e
        for v in e.params.values():
            for sub in (v if isinstance(v, (tuple, list)) else (v,)):
                if isinstance(sub, (jcore.Jaxpr, jcore.ClosedJaxpr)):
                    yield from _eqns(sub)


@pytest.mark.parametrize("mode,spin", [("full", "volatile"), ("full_atomic", "atomic"), ("barriers", "volatile"),
                                       ("no_barrier", None)])
def test_the_kernel_for_triton_keeps_one_spin_per_barrier_and_float_counters(mode, spin):
    # what the interpreter cannot show: with one program no spin ever waits, so a spin JAX removed as dead code
    # (the first version: its volatile loads' result was unused) or an atomic Triton adds as the wrong type would
    # pass there and deadlock or count garbage on a GPU
    S = lambda *s: jax.ShapeDtypeStruct(s, jnp.bfloat16)  # noqa: E731
    c = P.PersistentConfig.parse(f"16:64:4:3:132:{mode}")
    traced = jax.make_jaxpr(lambda *a: P.persistent_chain(*a, cfg=c, interpret=False))(
        S(32, 64), S(2, 64, 96), S(2, 64, 64), S(2, 64, 256), S(2, 128, 64))
    (call,) = [e for e in _eqns(traced) if e.primitive.name == "pallas_call"]
    kernel = list(_eqns(call.params["jaxpr"]))
    spins = {"volatile": 0, "atomic": 0}
    for e in kernel:
        if e.primitive.name == "while":
            body = list(_eqns(e.params["body_jaxpr"]))
            spins["volatile"] += any(b.params.get("is_volatile") for b in body)
            spins["atomic"] += any(b.primitive.name == "atomic_rmw" for b in body)
    assert spins == {k: (4 if k == spin else 0) for k in spins}  # one per product of the (looped) layer
    atomics = [e for e in kernel if e.primitive.name == "atomic_rmw"]
    assert bool(atomics) == (spin is not None)
    assert all(v.aval.dtype == jnp.float32 for e in atomics for v in e.outvars)


def test_bad_configs_and_shapes_are_refused_by_name():
    for bad in ("16:128:4:3", "16:128:4:3:0:fast", "24:128:4:3:0", "16:128:3:3:0", "16:128:4:0:0"):
        with pytest.raises(ValueError, match="persistent config"):
            P.PersistentConfig.parse(bad)
    assert str(P.PersistentConfig.parse("32:64:8:4:132")) == "32:64:8:4:132:full"
    inp = P.chain_inputs(m=32, d=64, q=96, a=64, f=128, depth=2, dtype=jnp.float32)
    s = inp["stacked"]
    c = P.PersistentConfig.parse("16:32:4:2:0")
    with pytest.raises(ValueError, match=r"wo \(2, 64, 48\) \(expected \(2, 64, 64\)\)"):
        P.persistent_chain(inp["x"], s["qkv"], s["out"][:, :, :48], s["gate_up"], s["down"], cfg=c)
    with pytest.raises(ValueError, match="divide by block_n 64"):
        P.persistent_chain(inp["x"], s["qkv"], s["out"], s["gate_up"], s["down"],
                           cfg=P.PersistentConfig.parse("64:32:4:2:0"))


def test_sweep_cli_checks_counters_and_times_the_chain(tmp_path):
    out = tmp_path / "k.json"
    res = bk.main(["--config", "favla_tiny", "--dtype", "float32", "--model-overrides", "action_horizon=16",
                   "--kernels", "persistent", "--persistent", "16:16:4:2:0", "16:16:4:2:0:barriers", "--runs", "1",
                   "--out", str(out)])
    rows = {r["variant"]: r for r in res["records"]}
    assert set(rows) == {"xla", "persistent 16:16:4:2:0:full", "persistent 16:16:4:2:0:barriers"}
    full = rows["persistent 16:16:4:2:0:full"]
    assert full["max_abs_diff_vs_xla"] < 1e-5 and full["us_per_call"] > 0
    assert full["counters"] == {"arrivals": 8, "timeouts": 0, "expected_arrivals": 8}  # favla_tiny: 2 layers
    assert json.loads(out.read_text())["records"] == res["records"]
    assert "persistent 16:16:4:2:0:full" in out.with_suffix(".md").read_text()
    with pytest.raises(SystemExit):
        bk.main(["--kernels", "persistent", "--persistent", "16:16:4:2", "--out", str(out)])
