"""The runtime's safety contract (issue 41): every action a step returns is finite and inside the action limits,
or the step raises / holds (``RuntimeConfig.on_unsafe``); inputs far outside the training range never reach the
model; NaN never enters the temporal ensemble. Plus property-based fuzzing (hypothesis) of the policy's inputs.

A stub model whose chunk is ``y + (f·1e-5)² - f²·1e-10`` (``y`` the state's 2nd coordinate, ``f`` the summed
normalized force) stands in for the network: exactly ``y`` for ordinary forces, NaN (inf - inf) once ``f`` overflows,
as the real model's activations did for a 1e38 N sample.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from favla.policy.config import RuntimeConfig
from favla.policy.runtime import FastSlowPolicy, PolicyModel, UnsafeActionError
from favla.types import InputError, Observation

H, A = 8, 7
FORCE_STD = 2.0  # the stub builder's "training" force std: normalized force = raw / 2


def _prefill(params, obs):
    return {"ctx": obs.state}, jnp.clip(obs.state[:, 0], 0.0, 1.0)


def _denoise(params, cache, obs, noise):
    f = obs.force_latest.sum(axis=(1, 2))
    y = obs.state[:, 1] + (f * 1e-5) ** 2 - f * f * 1e-10
    return noise * params["scale"] + y[:, None, None]


STUB = PolicyModel(_prefill, _denoise, action_horizon=H, action_dim=A, noise_dim=A, has_variance=True, name="stub")


class Builder:
    """Normalizes like ObservationBuilder: state as is, force / FORCE_STD; force_latest = this step's samples."""

    def reset(self, raw):
        pass

    def __call__(self, raw):
        b = raw["state"].shape[0]
        force = np.asarray(raw["force"], np.float32)[:, :2] / FORCE_STD
        return Observation(
            images={c: jnp.zeros((b, 4, 4, 3)) for c in ("head", "wrist")},
            image_masks={c: jnp.ones((b,), bool) for c in ("head", "wrist")},
            state=jnp.asarray(raw["state"], jnp.float32), force_history=jnp.asarray(force),
            force_latest=jnp.asarray(force), tokenized_prompt=jnp.zeros((b, 4), jnp.int32),
            tokenized_prompt_mask=jnp.ones((b, 4), bool),
        )


LOW, HIGH = -np.full(A, 3.0, np.float32), np.full(A, 3.0, np.float32)


def _raw(b, y=0.5, fx=None, world=0):
    state = np.zeros((b, A), np.float32)
    state[:, 1] = y
    force = np.zeros((b, 7, 6), np.float32)
    if fx is not None:
        force[world, 0, 0] = fx
    return {"images": {c: np.zeros((b, 16, 16, 3), np.uint8) for c in ("head", "wrist")}, "state": state,
            "force": force, "force_count": np.full((b,), 7, np.int32)}


def _policy(**kw):
    cfg = RuntimeConfig(**{**dict(mode="static", static_n=4, cycle_length=4, execution_horizon=H, ensemble="none"),
                           **kw})
    return FastSlowPolicy({"scale": jnp.float32(0.0)}, STUB, Builder(), cfg, action_limits=(LOW, HIGH))


def _run(pol, raws):
    pol.reset(raws[0])
    return np.stack([pol.step(r) for r in raws])


def test_an_extreme_force_is_refused_and_never_becomes_a_nan_action():
    clean = [_raw(2, y=0.5 + 0.1 * t) for t in range(8)]
    spiked = list(clean)
    spiked[5] = _raw(2, y=1.0, fx=1e38, world=1)  # finite, but 5e37 std from the training mean
    # raise (default): one line naming the field, the world and the fix; before, every action went NaN silently
    pol = _policy()
    with pytest.raises(InputError, match=r"step 5: force_latest of world 1 is 5e\+37 training std .* beyond "
                                         r"RuntimeConfig.max_input_z=10000: .*on_unsafe='hold'"):
        _run(pol, spiked)
    # with the input check widened, the model's NaN chunk is caught before it reaches the ensemble
    pol = _policy(max_input_z=1e38)
    with pytest.raises(UnsafeActionError, match="step 5, world 1: the action expert returned a non-finite chunk"):
        _run(pol, spiked)
    # hold: world 1 holds its step-4 action at step 5, then follows its fresh chunks; world 0 is untouched
    want = _run(_policy(), clean)
    for kw in ({}, {"max_input_z": 1e38}):
        pol = _policy(on_unsafe="hold", **kw)
        got = _run(pol, spiked)
        assert np.all(np.isfinite(got)) and np.all((got >= LOW) & (got <= HIGH))
        np.testing.assert_array_equal(got[:, 0], want[:, 0])
        np.testing.assert_array_equal(got[5, 1], want[4, 1])
        np.testing.assert_array_equal(np.delete(got[:, 1], 5, axis=0), np.delete(want[:, 1], 5, axis=0))
        ((step, world, kind),) = [(e.step, e.world, e.kind) for e in pol.safety_events]
        assert (step, world) == (5, 1) and kind == ("input" if not kw else "chunk")


def test_nan_never_enters_the_temporal_ensemble():
    """ACT ensemble over every call: a NaN chunk used to be blended into the next E = 8 steps, clean inputs or
    not. Now it is never stored, and the world's buffer restarts from the next chunk."""
    raws = [_raw(1, y=0.5) for _ in range(12)]
    raws[2] = _raw(1, fx=1e38)
    pol = _policy(on_unsafe="hold", ensemble="act", max_input_z=1e38)
    got = _run(pol, raws)
    assert np.all(np.isfinite(got)) and [e.kind for e in pol.safety_events] == ["chunk"]
    np.testing.assert_allclose(got[:, 0, 1], 0.5)  # every executed action is the clean chunk's value (or held)


def test_actions_outside_the_limits_are_refused_or_held_and_the_hold_action_is_the_callers():
    raws = [_raw(1, y=0.5) for _ in range(4)] + [_raw(1, y=9.0)] + [_raw(1, y=0.5) for _ in range(3)]
    cfg = dict(clip_actions=False)
    with pytest.raises(UnsafeActionError, match=r"step 4, world 0: the action is outside the action limits"):
        _run(_policy(**cfg), raws)

    def stop(raw, last):  # a delta-action robot stops; its gripper keeps the last command
        out = np.zeros_like(last)
        out[:, 6] = last[:, 6]
        return out

    pol = FastSlowPolicy({"scale": jnp.float32(0.0)}, STUB, Builder(),
                         RuntimeConfig(mode="static", static_n=4, cycle_length=4, execution_horizon=H,
                                       ensemble="none", on_unsafe="hold", clip_actions=False),
                         action_limits=(LOW, HIGH), hold_action=stop)
    got = _run(pol, raws)
    np.testing.assert_array_equal(got[4, 0], [0, 0, 0, 0, 0, 0, 0.5])
    assert [(e.step, e.kind) for e in pol.safety_events] == [(4, "action")] and "outside the action limits" in \
        pol.safety_events[0].detail
    np.testing.assert_allclose(got[5:, 0], 0.5)


def test_inputs_far_from_training_are_flagged_and_zero_worlds_refused():
    pol = _policy()
    raws = [_raw(2) for _ in range(3)]
    raws[1] = _raw(2, fx=200 * FORCE_STD, world=1)  # 200 std: far outside, but a force, not a fault
    _run(pol, raws)
    assert pol.input_flags.tolist() == [0, 1] and pol.safety_events == []
    with pytest.raises(InputError, match=r"at least 1 world"):
        pol.reset(_raw(0))
    for bad in (dict(on_unsafe="stop"), dict(max_input_z=float("nan")), dict(flag_input_z=0),
                dict(ensemble_m=float("nan")), dict(ensemble_m=True)):
        with pytest.raises(ValueError, match=f"RuntimeConfig.{next(iter(bad))}"):
            RuntimeConfig(**bad)


# ----------------------------------------------------------------------------- fuzzing
_VALUES = st.one_of(st.floats(allow_nan=True, allow_infinity=True, width=32),
                    st.sampled_from([0.0, 1e3, -1e5, 3e38, 1e30, np.nan, np.inf]))
_POLICIES: dict = {}


def _cached_policy(mode: str, ensemble: str) -> FastSlowPolicy:
    key = (mode, ensemble)
    if key not in _POLICIES:
        _POLICIES[key] = _policy(on_unsafe=mode, ensemble=ensemble)
    return _POLICIES[key]


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(mode=st.sampled_from(["raise", "hold"]), ensemble=st.sampled_from(["act", "none"]),
       faults=st.lists(st.tuples(st.integers(0, 7), st.integers(0, 1), st.sampled_from(["force", "state"]),
                                 st.integers(0, 5), _VALUES), max_size=4))
def test_fuzz_policy_inputs_give_a_clear_error_or_safe_actions(mode, ensemble, faults):
    """Any values in state / force at any step and world: the step raises ``InputError`` / ``UnsafeActionError``
    with a message, or returns finite actions inside the limits. Under ``hold`` only a raw NaN / inf (refused by
    the input checks before anything runs) may raise."""
    pol = _cached_policy(mode, ensemble)
    raws = [_raw(2, y=0.5) for _ in range(8)]
    for t, w, field, dim, v in faults:
        if field == "force":
            raws[t]["force"][w, 0, dim] = v
        else:
            raws[t]["state"][w, dim] = v
    for i, r in enumerate(raws):
        try:
            if i == 0:
                pol.reset(r)
            a = pol.step(r)
        except (InputError, UnsafeActionError) as e:
            assert str(e) and "\n" not in str(e)
            raw_bad = not (np.all(np.isfinite(r["state"])) and np.all(np.isfinite(r["force"])))
            assert mode == "raise" or raw_bad, str(e)
            return
        assert a.shape == (2, A) and np.all(np.isfinite(a)) and np.all((a >= LOW) & (a <= HIGH))
