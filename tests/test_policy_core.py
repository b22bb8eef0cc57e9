"""Fast–slow runtime core: scheduler math, call masks, ACT ensemble, per-cycle noise, input checks, statistics.

Uses a stub model (pure jnp prefill/denoise) so these tests do not depend on the real model's size.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from favla.policy import ensemble as ens
from favla.policy import schedule
from favla.policy.config import RuntimeConfig
from favla.policy.record import stack_cycles
from favla.policy.runtime import FastSlowPolicy, PolicyModel, _jitted_steps
from favla.policy.stats import summarize_setting, wilson_interval
from favla.types import InputError, Observation

H, A = 8, 7


# ----------------------------------------------------------------------------- scheduler
@pytest.mark.parametrize("n_max", [1, 2, 4, 8])
def test_schedule_extremes(n_max):
    assert int(schedule.num_ae_calls(jnp.array([0.0]), n_max)[0]) == 1
    assert int(schedule.num_ae_calls(jnp.array([1.0]), n_max)[0]) == n_max


def test_schedule_ceilings_at_boundaries():
    nu = jnp.array([0.0, 1e-6, 0.25, 0.2501, 0.5, 0.50001 + 1e-3, 0.75, 0.76, 0.999, 1.0, -0.3, 1.7, jnp.nan])
    n = np.asarray(schedule.num_ae_calls(nu, 4))
    #  ν̃·4 = 0, ~0, 1, 1.0004, 2, 2.004, 3, 3.04, 3.996, 4; out-of-range clipped; NaN → 1
    np.testing.assert_array_equal(n, [1, 1, 1, 2, 2, 3, 3, 4, 4, 4, 1, 4, 1])
    np.testing.assert_array_equal(schedule.num_ae_calls_np(np.asarray(nu), 4), n)


def test_call_mask_even_spacing():
    n = jnp.array([1, 2, 3, 4, 8])
    mask = np.asarray(schedule.call_mask(n, 8, 8))
    expect = {1: [0], 2: [0, 4], 3: [0, 2, 5], 4: [0, 2, 4, 6], 8: list(range(8))}
    for row, k in zip(mask, [1, 2, 3, 4, 8]):
        assert np.flatnonzero(row).tolist() == expect[k] == schedule.call_offsets_np(k, 8)
        assert row.sum() == k


def test_runtime_config_errors():
    with pytest.raises(ValueError, match="n_max"):
        RuntimeConfig(n_max=9, cycle_length=8)
    with pytest.raises(ValueError, match="mode"):
        RuntimeConfig(mode="fast")
    with pytest.raises(ValueError, match="execution_horizon"):
        RuntimeConfig(cycle_length=8, execution_horizon=4)
    with pytest.raises(ValueError, match="execution_horizon"):
        RuntimeConfig(execution_horizon=40).horizon(32)
    with pytest.raises(ValueError, match=r"RuntimeConfig.n_max: expected an integer >= 1, got 2.5"):
        RuntimeConfig(n_max=2.5)
    # n_max bounds the adaptive schedule only: a static config does not read it
    assert RuntimeConfig(mode="static", static_n=2, n_max=9, cycle_length=8).max_calls == 2
    # cycle_length=None is the model's default_cycle_length, min(8, H/2), as every CLI uses
    assert RuntimeConfig().resolved(8).cycle_length == 4 and RuntimeConfig().resolved(32).cycle_length == 8
    assert RuntimeConfig(cycle_length=6).resolved(8).cycle_length == 6
    with pytest.raises(ValueError, match=r"n_max: expected 1 <= n_max <= cycle_length=4"):
        RuntimeConfig(n_max=8).resolved(8)
    assert RuntimeConfig(cycle_length=None).horizon(8) == 8


# ----------------------------------------------------------------------------- ensemble
def test_ensemble_hand_computed():
    m = 0.5
    buf = ens.init_buffer(1, 4, 1)
    chunks = {0: [1.0, 2, 3, 4], 1: [10.0, 20, 30, 40], 2: [100.0, 200, 300, 400]}
    for t, c in chunks.items():
        buf = ens.insert_jit(buf, jnp.array(c)[None, :, None], jnp.array([True]), jnp.int32(t))
    a, count = ens.act_jit(buf, jnp.int32(2), m=m, mode="act")
    # step 2 is covered by chunk@0 (index 2 → 3, oldest, w=1), chunk@1 (index 1 → 20, w=e^-.5),
    # chunk@2 (index 0 → 100, w=e^-1)
    w = [1.0, math.exp(-0.5), math.exp(-1.0)]
    expect = (3 * w[0] + 20 * w[1] + 100 * w[2]) / sum(w)
    assert int(count[0]) == 3
    np.testing.assert_allclose(float(a[0, 0]), expect, rtol=1e-6)
    a_new, _ = ens.act_jit(buf, jnp.int32(2), m=m, mode="none")
    assert float(a_new[0, 0]) == 100.0
    # step 4: chunk@0 expired (covers 0..3); chunk@1 index 3 → 40 (oldest now), chunk@2 index 2 → 300
    a4, c4 = ens.act_jit(buf, jnp.int32(4), m=m, mode="act")
    assert int(c4[0]) == 2
    np.testing.assert_allclose(float(a4[0, 0]), (40 + 300 * math.exp(-0.5)) / (1 + math.exp(-0.5)), rtol=1e-6)
    # slot reuse: a chunk at step 4 goes to slot 0 (chunk@0's, expired) and leaves the live ones intact
    buf = ens.insert_jit(buf, jnp.array([1000.0, 0, 0, 0])[None, :, None], jnp.array([True]), jnp.int32(4))
    a4b, c4b = ens.act_jit(buf, jnp.int32(4), m=m, mode="act")
    w3 = [1.0, math.exp(-0.5), math.exp(-1.0)]
    assert int(c4b[0]) == 3
    np.testing.assert_allclose(float(a4b[0, 0]), (40 * w3[0] + 300 * w3[1] + 1000 * w3[2]) / sum(w3), rtol=1e-6)


def _filled_buffer(starts_values, horizon=4):
    """One world, action dim 1: chunk k holds value ``v_k * 10**i`` at index i, so every blend is readable."""
    buf = ens.init_buffer(1, horizon, 1)
    for t, v in starts_values:
        buf = ens.insert_jit(buf, (v * 10.0 ** jnp.arange(horizon))[None, :, None], jnp.array([True]), jnp.int32(t))
    return buf


def test_ensemble_modes_hand_computed():
    # chunks at steps 2, 3 (cycle 0 for C = 4) and 4, 5 (cycle 1), horizon 4; at step 5 the chunks of steps 2..5
    # cover it with indices 3, 2, 1, 0: values 1000, 200, 30, 4.
    m = 0.5
    buf = _filled_buffer([(2, 1.0), (3, 2.0), (4, 3.0), (5, 4.0)])
    vals = [1000.0, 200.0, 30.0, 4.0]  # oldest first
    e = [math.exp(-m * i) for i in range(4)]
    a, count = ens.act_jit(buf, jnp.int32(5), m=m, mode="act")
    np.testing.assert_allclose(float(a[0, 0]), sum(v * w for v, w in zip(vals, e)) / sum(e), rtol=1e-6)
    assert int(count[0]) == 4
    a, count = ens.act_jit(buf, jnp.int32(5), m=m, mode="newest")  # newest (4) weighs 1, oldest (1000) e^-1.5
    np.testing.assert_allclose(float(a[0, 0]), sum(v * w for v, w in zip(vals[::-1], e)) / sum(e), rtol=1e-6)
    assert int(count[0]) == 4
    # cycles: cycle 0's newest call is step 3 (200), cycle 1's is step 5 (4); oldest first across cycles
    a, count = ens.act_jit(buf, jnp.int32(5), m=m, mode="cycles", cycle_length=4)
    np.testing.assert_allclose(float(a[0, 0]), (200.0 + 4.0 * e[1]) / (1 + e[1]), rtol=1e-6)
    assert int(count[0]) == 4  # count reports coverage, whatever the mode blends
    # with C = 2 the cycles are {2, 3} and {4, 5}: the same two chunks; with C = 1 every chunk is its own cycle
    a2, _ = ens.act_jit(buf, jnp.int32(5), m=m, mode="cycles", cycle_length=2)
    np.testing.assert_allclose(float(a2[0, 0]), float(a[0, 0]), rtol=1e-6)
    a1, _ = ens.act_jit(buf, jnp.int32(5), m=m, mode="cycles", cycle_length=1)
    a_act, _ = ens.act_jit(buf, jnp.int32(5), m=m, mode="act")
    np.testing.assert_allclose(float(a1[0, 0]), float(a_act[0, 0]), rtol=1e-6)
    # C = 8: one cycle holds all four, only the newest (step 5) is left
    a8, _ = ens.act_jit(buf, jnp.int32(5), m=m, mode="cycles", cycle_length=8)
    assert float(a8[0, 0]) == 4.0
    a, _ = ens.act_jit(buf, jnp.int32(5), m=m, mode="none")
    assert float(a[0, 0]) == 4.0
    # at step 6 the chunk of step 2 has expired: cycle 0 is still its newest call's (step 3, index 3 -> 2000)
    a, count = ens.act_jit(buf, jnp.int32(6), m=m, mode="cycles", cycle_length=4)
    np.testing.assert_allclose(float(a[0, 0]), (2000.0 + 40.0 * e[1]) / (1 + e[1]), rtol=1e-6)
    assert int(count[0]) == 3


def test_ensemble_mode_checks_and_names():
    from favla.policy.config import ENSEMBLE_MODES

    assert ENSEMBLE_MODES == ens.MODES
    buf = _filled_buffer([(0, 1.0)])
    with pytest.raises(ValueError, match="ensemble: expected one of"):
        ens.act_jit(buf, jnp.int32(0), m=0.01, mode="oldest")
    with pytest.raises(ValueError, match="needs the visual cycle length"):
        ens.act_jit(buf, jnp.int32(0), m=0.01, mode="cycles")
    with pytest.raises(ValueError, match="RuntimeConfig.ensemble: expected one of"):
        RuntimeConfig(ensemble="newest_first")
    for bad in (float("nan"), -0.1, float("inf")):
        with pytest.raises(ValueError, match="RuntimeConfig.ensemble_m: expected a finite number >= 0"):
            RuntimeConfig(ensemble_m=bad)  # refused at construction, before any compile (cycle_length unset)
    assert RuntimeConfig(ensemble="cycles").label() == "adaptive(N_max=4), ens=cycles"
    assert RuntimeConfig().label() == "adaptive(N_max=4)" and not RuntimeConfig().temporal_ensemble
    assert RuntimeConfig(ensemble="act").label() == "adaptive(N_max=4), ens=act"


def test_evaluate_settings_per_ensemble_mode():
    from favla import evaluate

    args = evaluate.build_parser().parse_args(["--ensemble", "none", "cycles", "none"])
    modes = evaluate.ensemble_modes(args)
    assert modes == ("none", "cycles")
    settings = evaluate.make_settings((1, 4), (4,), cycle_length=4, ensemble=modes)
    # labels name the mode only off the default (none)
    assert [s.label for s in settings] == ["static n=1", "static n=4", "adaptive N_max=4", "static n=1 [ens=cycles]",
                                           "static n=4 [ens=cycles]", "adaptive N_max=4 [ens=cycles]"]
    assert [s.runtime.ensemble for s in settings] == ["none"] * 3 + ["cycles"] * 3
    assert [s.label for s in evaluate.make_settings((1,), (), ensemble="act")] == ["static n=1 [ens=act]"]
    # a force mask is named in the label, after the ensemble mode
    assert [s.label for s in evaluate.make_settings((1,), (4,), cycle_length=4, ensemble=("none", "act"),
                                                    force_mask="history")] == [
        "static n=1 [force=history]", "adaptive N_max=4 [force=history]", "static n=1 [ens=act, force=history]",
        "adaptive N_max=4 [ens=act, force=history]"]
    assert evaluate.build_parser().parse_args(["--force-mask", "latest"]).force_mask == "latest"
    assert evaluate.build_parser().parse_args([]).force_mask == "none" == RuntimeConfig().force_mask
    assert evaluate.ensemble_modes(evaluate.build_parser().parse_args(["--no-ensemble"])) == ("none",)
    assert evaluate.ensemble_modes(evaluate.build_parser().parse_args([])) == ("none",) == (RuntimeConfig().ensemble,)
    with pytest.raises(SystemExit, match="--no-ensemble is --ensemble none"):
        evaluate.ensemble_modes(evaluate.build_parser().parse_args(["--no-ensemble", "--ensemble", "act"]))


def test_ensemble_mask_is_per_world():
    buf = ens.init_buffer(2, 4, 1)
    buf = ens.insert_jit(buf, jnp.ones((2, 4, 1)), jnp.array([True, True]), jnp.int32(0))
    buf = ens.insert_jit(buf, 5 * jnp.ones((2, 4, 1)), jnp.array([False, True]), jnp.int32(1))
    a, count = ens.act_jit(buf, jnp.int32(1), m=0.0, mode="act")
    np.testing.assert_array_equal(np.asarray(count), [1, 2])
    np.testing.assert_allclose(np.asarray(a[:, 0]), [1.0, 3.0])


# ----------------------------------------------------------------------------- runtime with a stub model
def _stub_prefill(params, obs):
    # ν̃ from the (normalized) state's first coordinate, so tests can steer the schedule per world.
    return {"ctx": obs.state}, jnp.clip(obs.state[:, 0], 0.0, 1.0)


def _stub_denoise(params, cache, obs, noise):
    # chunk = noise * scale + latest state's 2nd coordinate: exposes both the noise and the state each call saw.
    return noise * params["scale"] + obs.state[:, 1][:, None, None]


STUB = PolicyModel(_stub_prefill, _stub_denoise, action_horizon=H, action_dim=A, noise_dim=A, has_variance=True,
                   name="stub")
STUB_NOVAR = PolicyModel(lambda p, o: (None, None), _stub_denoise, action_horizon=H, action_dim=A, noise_dim=A,
                         has_variance=False, name="stub_novar")


class StubBuilder:
    def reset(self, raw):
        pass

    def __call__(self, raw):
        b = raw["state"].shape[0]
        return Observation(
            images={c: jnp.zeros((b, 4, 4, 3)) for c in ("head", "wrist")},
            image_masks={c: jnp.ones((b,), bool) for c in ("head", "wrist")},
            state=jnp.asarray(raw["state"], jnp.float32),
            force_history=jnp.zeros((b, 2, 6)), force_latest=jnp.zeros((b, 2, 6)),
            tokenized_prompt=jnp.zeros((b, 4), jnp.int32), tokenized_prompt_mask=jnp.ones((b, 4), bool),
        )


def _raw(b, nu, y=0.0):
    state = np.zeros((b, A), np.float32)
    state[:, 0] = nu
    state[:, 1] = y
    return {"images": {c: np.zeros((b, 16, 16, 3), np.uint8) for c in ("head", "wrist")}, "state": state,
            "force": np.zeros((b, 7, 6), np.float32), "force_count": np.full((b,), 7, np.int32)}


def test_noise_fixed_within_cycle_fresh_across_cycles():
    cfg = RuntimeConfig(mode="static", static_n=4, cycle_length=4, execution_horizon=H, ensemble="none")
    pol = FastSlowPolicy({"scale": jnp.float32(1.0)}, STUB, StubBuilder(), cfg)
    b = 3
    pol.reset(_raw(b, 0.0), episode_seed=7)
    chunks = []
    for t in range(8):
        pol.step(_raw(b, 0.0, y=0.0))
        slot = t % H
        chunks.append(np.asarray(pol.buf.preds[:, slot]))
    # all 4 calls of cycle 0 (steps 0..3) saw the same ε; cycle 1 (steps 4..7) a different one
    for t in range(1, 4):
        np.testing.assert_array_equal(chunks[t], chunks[0])
        np.testing.assert_array_equal(chunks[4 + t], chunks[4])
    assert not np.allclose(chunks[0], chunks[4])
    # per-world noise differs
    assert not np.allclose(chunks[0][0], chunks[0][1])
    # same episode seed → same noise stream (reproducible); another seed → different
    pol.reset(_raw(b, 0.0), episode_seed=7)
    pol.step(_raw(b, 0.0))
    np.testing.assert_array_equal(np.asarray(pol.buf.preds[:, 0]), chunks[0])
    pol.reset(_raw(b, 0.0), episode_seed=8)
    pol.step(_raw(b, 0.0))
    assert not np.allclose(np.asarray(pol.buf.preds[:, 0]), chunks[0])


def test_runtime_ensemble_modes_blend_what_they_say():
    # static n = 2 in cycles of 4 (calls at offsets 0 and 2), noise scale 0: the chunk of the call at step k is the
    # constant state[1] = k, so the executed action is a readable blend of the calls' step numbers.
    m = 0.3
    e1 = math.exp(-m)
    executed = {}
    for mode in ("act", "newest", "cycles", "none"):
        cfg = RuntimeConfig(mode="static", static_n=2, cycle_length=4, execution_horizon=H, ensemble=mode,
                            ensemble_m=m)
        pol = FastSlowPolicy({"scale": jnp.float32(0.0)}, STUB, StubBuilder(), cfg)
        raw = _raw(1, 0.0)
        pol.reset(raw)
        out = []
        for t in range(8):
            raw["state"][:, 1] = t
            out.append(float(pol.step(raw)[0, 0]))
        executed[mode] = out
    # step 6 (H = 8): chunks of steps 0, 2, 4, 6 cover it
    w = [1, e1, e1**2, e1**3]
    np.testing.assert_allclose(executed["act"][6], np.dot(w, [0, 2, 4, 6]) / sum(w), rtol=1e-6)
    np.testing.assert_allclose(executed["newest"][6], np.dot(w, [6, 4, 2, 0]) / sum(w), rtol=1e-6)
    # cycles: cycle 0's newest call is step 2, cycle 1's is step 6
    np.testing.assert_allclose(executed["cycles"][6], (2 + 6 * e1) / (1 + e1), rtol=1e-6)
    assert executed["none"][6] == 6.0
    # step 3: cycle 0 alone (calls 0 and 2): cycles executes call 2's action, act blends both
    assert executed["cycles"][3] == 2.0 and executed["none"][3] == 2.0
    np.testing.assert_allclose(executed["act"][3], 2 * e1 / (1 + e1), rtol=1e-6)


def test_runtime_tells_an_aged_model_the_steps_since_its_prefix():
    """A model with ``uses_prefix_age`` gets, at each AE call, the steps since its cycle's prefix observation: the
    call offsets floor(j C / n) within every cycle, per world of the batch."""
    aged = dataclasses.replace(STUB, uses_prefix_age=True, denoise=lambda p, c, o, n, prefix_age: jnp.broadcast_to(
        prefix_age.astype(jnp.float32)[:, None, None], n.shape))
    cfg = RuntimeConfig(mode="static", static_n=2, cycle_length=4, execution_horizon=H, ensemble="none")
    pol = FastSlowPolicy({"scale": jnp.float32(0.0)}, aged, StubBuilder(), cfg)
    raw = _raw(2, 0.0)
    pol.reset(raw)
    out = [pol.step(raw)[:, 0].tolist() for _ in range(8)]
    # calls at steps 0, 2 of each cycle (ages 0, 2); with ensemble none a step executes its newest call's chunk
    assert out == [[0.0, 0.0], [0.0, 0.0], [2.0, 2.0], [2.0, 2.0]] * 2
    # a prefix built at an earlier step (the threaded executor's lookahead) makes the first call older
    pol.reset(raw)
    pol.t = 5
    pol.install(pol.prefill(pol.build(raw, images=True)[0], 0), prefix_step=3)
    obs = pol.build(raw, images=False)[0]
    assert pol.fast_step(obs, np.ones(2, bool))[0][:, 0].tolist() == [2.0, 2.0]


class ForceBuilder(StubBuilder):
    """StubBuilder with force inputs: the history reads 1, the latest window 2 (normalized)."""

    def __call__(self, raw):
        obs = super().__call__(raw)
        return obs.replace(force_history=jnp.ones_like(obs.force_history),
                           force_latest=jnp.full_like(obs.force_latest, 2.0))


def test_force_mask_zeroes_the_inputs_it_names():
    """``RuntimeConfig.force_mask``: the prefix sees the history, the expert the latest window, unless masked. The stub
    prefill's ν̃ and context are the history's mean, the chunk is context + 10 x the latest window's mean, so the
    executed action is 1 + 20 unmasked, and adaptive n = ceil(ν̃ N_max) falls to 1 once the history is masked."""
    force_model = dataclasses.replace(
        STUB, prefill=lambda p, o: ({"ctx": jnp.mean(o.force_history, axis=(1, 2))}, jnp.mean(o.force_history, (1, 2))),
        denoise=lambda p, c, o, n: jnp.broadcast_to((c["ctx"] + 10 * jnp.mean(o.force_latest, (1, 2)))[:, None, None],
                                                    n.shape))
    expected = {"none": (21.0, 4), "history": (20.0, 1), "latest": (1.0, 4), "all": (0.0, 1)}
    for mask, (action, n) in expected.items():
        cfg = RuntimeConfig(mode="adaptive", n_max=4, cycle_length=4, execution_horizon=H, ensemble="none",
                            force_mask=mask)
        pol = FastSlowPolicy({"scale": jnp.float32(0.0)}, force_model, ForceBuilder(), cfg)
        raw = _raw(2, 0.0)
        pol.reset(raw)
        out = [pol.step(raw) for _ in range(4)]
        np.testing.assert_array_equal(np.stack(out), np.full((4, 2, A), action, np.float32), err_msg=mask)
        np.testing.assert_array_equal(pol.records[0].n, [n, n], err_msg=mask)
        # the request/response path (serving) masks alike
        chunk = pol.predict_chunk(ForceBuilder()(raw), jax.random.key(0))["actions"]
        np.testing.assert_array_equal(chunk, np.full((2, H, A), action, np.float32), err_msg=mask)
    with pytest.raises(ValueError, match=r"RuntimeConfig.force_mask: expected one of \['none', 'history', 'latest', "
                                         r"'all'\], got 'prefix'"):
        RuntimeConfig(force_mask="prefix")


def test_ae_calls_follow_adaptive_schedule_and_latest_state():
    cfg = RuntimeConfig(mode="adaptive", n_max=4, cycle_length=8, execution_horizon=H, ensemble="none")
    pol = FastSlowPolicy({"scale": jnp.float32(0.0)}, STUB, StubBuilder(), cfg)
    nu = np.array([0.0, 0.3, 1.0], np.float32)  # → n = 1, 2, 4
    raw = _raw(3, nu)
    pol.reset(raw)
    executed = []
    for t in range(16):
        raw["state"][:, 1] = t  # the latest state changes every step
        executed.append(pol.step(raw))
    rec = pol.records[0]
    np.testing.assert_array_equal(rec.n, [1, 2, 4])
    assert [c.tolist() for c in rec.ae_call_steps] == [[0], [0, 4], [0, 2, 4, 6]]
    assert [c.tolist() for c in pol.records[1].ae_call_steps] == [[8], [8, 12], [8, 10, 12, 14]]
    # with noise scale 0, the executed action = state[1] at the newest AE call (latest state read per call)
    ex = np.stack(executed)[:, :, 0]
    np.testing.assert_array_equal(ex[:, 0], [0] * 8 + [8] * 8)
    np.testing.assert_array_equal(ex[:, 2], [0, 0, 2, 2, 4, 4, 6, 6, 8, 8, 10, 10, 12, 12, 14, 14])
    tr = stack_cycles(pol.records)
    assert tr["ae_call"].sum(axis=0).tolist() == [2, 4, 8]
    # fix_state_within_cycle: every call of a cycle reads the cycle-start state
    pol2 = FastSlowPolicy({"scale": jnp.float32(0.0)}, STUB,
                          StubBuilder(), RuntimeConfig(n_max=4, cycle_length=8, execution_horizon=H,
                                                       ensemble="none", fix_state_within_cycle=True))
    raw = _raw(3, nu)
    pol2.reset(raw)
    ex2 = []
    for t in range(8):
        raw["state"][:, 1] = t
        ex2.append(pol2.step(raw)[:, 0])
    np.testing.assert_array_equal(np.stack(ex2)[:, 2], np.zeros(8))


def test_static_and_adaptive_share_one_compilation():
    _prefill_step = _jitted_steps(RuntimeConfig().compiler_options)[0]
    _prefill_step._clear_cache()
    for cfg in [RuntimeConfig(mode="static", static_n=1), RuntimeConfig(mode="static", static_n=2),
                RuntimeConfig(mode="adaptive", n_max=8)]:
        cfg = RuntimeConfig(**{**cfg.__dict__, "cycle_length": 8, "execution_horizon": H})
        pol = FastSlowPolicy({"scale": jnp.float32(1.0)}, STUB, StubBuilder(), cfg)
        pol.reset(_raw(2, 0.5))
        pol.step(_raw(2, 0.5))
    assert _prefill_step._cache_size() == 1


def test_adaptive_requires_variance_head_and_input_errors():
    with pytest.raises(ValueError, match="variance head"):
        FastSlowPolicy({}, STUB_NOVAR, StubBuilder(), RuntimeConfig(mode="adaptive"))
    pol = FastSlowPolicy({"scale": jnp.float32(1.0)}, STUB_NOVAR, StubBuilder(),
                         RuntimeConfig(mode="static", static_n=2, execution_horizon=H))
    pol.reset(_raw(2, 0.0))
    pol.step(_raw(2, 0.0))
    assert np.isnan(pol.records[0].nu).all() and pol.records[0].n.tolist() == [2, 2]
    bad = _raw(2, 0.0)
    bad["state"][1, 3] = np.nan
    with pytest.raises(InputError, match=r"state.*NaN"):
        pol.step(bad)
    # only a cycle's first step reads images: the other steps take an obs without them (an env that skipped
    # rendering, Env.step(render=policy.needs_images)), the first step of a cycle names the missing camera
    assert not pol.needs_images
    no_images = _raw(2, 0.0)
    del no_images["images"]
    pol.step(no_images)
    bad = _raw(2, 0.0)
    del bad["images"]["wrist"]
    pol.step(bad)
    pol.step(_raw(2, 0.0))
    assert pol.t == 4 and pol.needs_images  # cycle length 4 (the default for H = 8)
    with pytest.raises(InputError, match="missing camera 'wrist'"):
        pol.step(bad)
    with pytest.raises(InputError, match="missing key 'images'"):
        pol.step(no_images)
    bad = _raw(2, 0.0)
    bad["images"]["head"] = bad["images"]["head"].astype(np.float32)
    with pytest.raises(InputError, match="uint8"):
        pol.step(bad)
    with pytest.raises(InputError, match="3 worlds|2 worlds"):
        pol.step(_raw(3, 0.0))
    bad = _raw(2, 0.0)
    bad["force_count"][0] = 9
    with pytest.raises(InputError, match="force_count"):
        pol.step(bad)
    bad = _raw(2, 0.0)
    bad["force_count"] = bad["force_count"].astype(np.float32) + 0.5
    with pytest.raises(InputError, match=r"force_count'\]: expected integer sample counts, got dtype float32"):
        pol.step(bad)


def test_action_unnormalize_and_clip():
    cfg = RuntimeConfig(mode="static", static_n=1, execution_horizon=H, ensemble="act")
    scale = np.arange(1, A + 1, dtype=np.float32)
    low, high = -np.ones(A, np.float32) * 3, np.ones(A, np.float32) * 3
    pol = FastSlowPolicy({"scale": jnp.float32(0.0)}, STUB, StubBuilder(), cfg, action_scale=scale,
                         action_offset=np.full(A, 0.5, np.float32), action_limits=(low, high))
    raw = _raw(1, 0.0, y=1.0)
    pol.reset(raw)
    a = pol.step(raw)
    np.testing.assert_allclose(a[0], np.clip(1.0 * scale + 0.5, low, high))


# ----------------------------------------------------------------------------- statistics
def test_wilson_interval_known_values():
    lo, hi = wilson_interval(8, 10)
    assert abs(lo - 0.4902) < 1e-4 and abs(hi - 0.9433) < 1e-4  # standard table value for 8/10
    lo, hi = wilson_interval(0, 10)
    assert lo == 0.0 and abs(hi - 0.2775) < 1e-4
    lo, hi = wilson_interval(10, 10)
    assert abs(lo - 0.7225) < 1e-4 and abs(hi - 1.0) < 1e-12
    with pytest.raises(ValueError):
        wilson_interval(3, 2)


def test_summarize_setting():
    s = summarize_setting(
        success=np.array([1, 1, 0, 0], bool), peak_force=np.array([2.0, 4.0, 6.0, 8.0]),
        safety_stop=np.array([0, 0, 1, 0], bool), failure_reason=np.array([0, 0, 2, 1]),
        failure_names=["none", "timeout", "excess_force"], ae_calls_per_cycle=np.array([1, 2, 3, 2.0]),
        policy_s_per_episode=np.array([0.1, 0.1, 0.1, 0.1]),
    )
    assert s["success_rate"] == 0.5 and s["successes"] == 2
    assert s["peak_force_mean"] == 5.0 and abs(s["peak_force_std"] - np.std([2, 4, 6, 8], ddof=1)) < 1e-9
    assert s["failure_reasons"] == {"excess_force": 1, "timeout": 1}
    assert s["safety_stop_rate"] == 0.25 and s["ae_calls_per_cycle_mean"] == 2.0
    # an unsuccessful trial without a failure reason was cut short, not failed
    s = summarize_setting(
        success=np.array([1, 0, 0], bool), peak_force=np.ones(3), safety_stop=np.zeros(3, bool),
        failure_reason=np.array([0, 0, 1]), failure_names=["none", "timeout"], ae_calls_per_cycle=np.ones(3),
        policy_s_per_episode=np.ones(3),
    )
    assert s["failure_reasons"] == {"timeout": 1, "unfinished": 1}


def test_per_frame_force_and_report_writers(tmp_path):
    from favla.evaluate import per_frame_force
    from favla.policy import report

    force = np.zeros((2, 7, 6), np.float32)
    force[0, :3, 0] = [1, 2, 3]
    count = np.array([3, 0])
    np.testing.assert_array_equal(per_frame_force(force, count)[:, 0], [3.0, 0.0])
    s = summarize_setting(success=np.array([True, False]), peak_force=np.array([1.0, 3.0]),
                          safety_stop=np.array([False, True]), failure_reason=np.array([0, 1]),
                          failure_names=["none", "safety_stop"], ae_calls_per_cycle=np.array([1.0, 1.0]),
                          policy_s_per_episode=np.array([0.1, 0.2]))
    md = report.settings_table({"static n=1": s})
    assert "| static n=1 | 50.0% [" in md and "safety_stop: 1" in md and "2.0 ± 1.4" in md
    p = report.write_json(tmp_path / "r.json", {"x": np.float32(np.nan), "y": np.arange(2)})
    assert p.read_text().count("null") == 1
    assert report.plot_success({"a": s}, tmp_path / "s.png").stat().st_size > 0


def test_no_recompilation_after_warmup():
    steps = _jitted_steps(RuntimeConfig().compiler_options)
    for f in steps:
        f._clear_cache()
    cfg = RuntimeConfig(mode="adaptive", n_max=4, cycle_length=4, execution_horizon=H)
    pol = FastSlowPolicy({"scale": jnp.float32(1.0)}, STUB, StubBuilder(), cfg)
    raw = _raw(3, np.array([0.0, 0.5, 1.0], np.float32))
    pol.warmup(raw)
    sizes = [f._cache_size() for f in steps]
    for seed in (0, 1):
        pol.reset(raw, episode_seed=seed)
        for _ in range(13):
            pol.step(raw)
    assert [f._cache_size() for f in steps] == sizes


def test_compiler_options_preset_compiles_its_own_steps_with_the_same_actions():
    with pytest.raises(ValueError, match="compiler_options.*cuda_graphs"):
        RuntimeConfig(compiler_options="graphs")
    graphs = _jitted_steps("cuda_graphs")
    assert graphs is _jitted_steps("cuda_graphs") and graphs[0] is not _jitted_steps("default")[0]
    for f in graphs:
        f._clear_cache()
    raw = _raw(3, np.array([0.0, 0.5, 1.0], np.float32))
    actions = {}
    for preset in ("default", "cuda_graphs", "prefill_no_graphs"):  # the CPU backend accepts (and ignores) them
        cfg = RuntimeConfig(n_max=4, cycle_length=4, execution_horizon=H, compiler_options=preset)
        pol = FastSlowPolicy({"scale": jnp.float32(1.0)}, STUB, StubBuilder(), cfg)
        pol.reset(raw, episode_seed=3)
        actions[preset] = np.stack([pol.step(raw) for _ in range(9)])
    assert all(f._cache_size() >= 1 for f in graphs[:2])  # the preset's own prefill and AE jits ran
    np.testing.assert_array_equal(actions["cuda_graphs"], actions["default"])
    np.testing.assert_array_equal(actions["prefill_no_graphs"], actions["default"])


def test_compiler_options_presets_set_prefill_and_denoise_apart():
    from favla.xla_options import compiler_options

    assert compiler_options("prefill_no_graphs", "prefill") == {"xla_gpu_enable_command_buffer": ""}
    assert compiler_options("prefill_no_graphs", "denoise") == {}
    # presets compose with '+': each entry gets the union of its parts' options
    assert compiler_options("prefill_no_graphs+pdl", "prefill") == {"xla_gpu_enable_command_buffer": "",
                                                                  "xla_gpu_enable_pdl": True}
    assert compiler_options("prefill_no_graphs+pdl", "denoise") == compiler_options("pdl", "denoise")
    with pytest.raises(ValueError, match="sets xla_gpu_enable_command_buffer to both"):
        compiler_options("cuda_graphs+no_graphs", "denoise")
    with pytest.raises(ValueError, match="RuntimeConfig.compiler_options: unknown preset 'pdll'"):
        RuntimeConfig(compiler_options="default+pdll")
    assert compiler_options("cuda_graphs", "prefill") == compiler_options("cuda_graphs", "denoise")
    opts = compiler_options("no_graphs", "denoise")
    opts["x"] = 1  # a fresh dict: the preset itself is unchanged
    assert compiler_options("no_graphs", "denoise") == {"xla_gpu_enable_command_buffer": ""}
    with pytest.raises(ValueError, match="entry='ae'.*prefill"):
        compiler_options("default", "ae")
    with pytest.raises(ValueError, match="unknown preset 'graphs'"):
        compiler_options("graphs", "prefill")


def test_every_preset_names_real_compiler_options():
    """A misspelt XLA option fails at compile time on any backend (the CPU one ignores GPU options it knows)."""
    import jax

    from favla.xla_options import ENTRIES, PRESETS, compiler_options

    lowered = jax.jit(lambda x: x @ x).lower(jnp.ones((4, 4)))
    for preset in PRESETS:
        for entry in ENTRIES:
            lowered.compile(compiler_options(preset, entry))
    with pytest.raises(Exception, match="xla_gpu_enable_triton_gem"):
        lowered.compile({"xla_gpu_enable_triton_gem": False})


def test_action_limits_are_checked():
    """A swapped (high, low) pair would clip every action to one bound; a wrong shape names the argument."""
    from favla.types import InputError

    lo, hi = -np.ones(A, np.float32), np.ones(A, np.float32)
    cfg = RuntimeConfig(mode="static", static_n=1, cycle_length=8, execution_horizon=H)
    FastSlowPolicy({"scale": jnp.float32(1.0)}, STUB, StubBuilder(), cfg, action_limits=(lo, hi))
    with pytest.raises(InputError, match=r"action_limits: expected low <= high, violated at action dims \[0, 1, 2"):
        FastSlowPolicy({"scale": jnp.float32(1.0)}, STUB, StubBuilder(), cfg, action_limits=(hi, lo))
    with pytest.raises(InputError, match=rf"action_limits: expected \(low, high\) of shape \({A},\) each, got \(6,\)"):
        FastSlowPolicy({"scale": jnp.float32(1.0)}, STUB, StubBuilder(), cfg, action_limits=(lo[:6], hi))
