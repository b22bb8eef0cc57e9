"""MJX backends vs MuJoCo C on every scene: same scene, controller, sensor and task code, same trajectory.

A fixed action sequence (the scripted expert's first frames, recorded on the MuJoCo C backend, long enough to make
contact) is replayed through ``backend="mjx_jax"`` and ``"mjx_warp"`` (MJX with impl="warp"; Warp kernels run on
the CPU here). Tolerances: EE pose and the task object's position within 1 mm / 1e-2 rad (float32 MJX vs float64 MuJoCo C over ~1000 physics steps; observed ~1e-4), peak F/T force within
max(1 N, 15 %), identical success/failure. Compiles use XLA opt level 0 (``mjx_fast_compile``) and the persistent
compile cache, so reruns are fast.
"""

from __future__ import annotations

import numpy as np
import pytest

from sim_tasks import TASK_NAMES, make_env
from sim_tasks.experts import make_expert

STEPS = 50
OBJECT = {"gear": "gear", "usb": "plug", "box": "box", "wipe": "eraser"}


def _record(task):
    env = make_env(task, num_worlds=1, backend="cpu", render=False, ft_noise=None)
    state, obs = env.reset(seed=2)
    ex = make_expert(task)
    es = ex.init(env, state, 2)
    acts, forces = [], []
    for _ in range(STEPS):
        a, es = ex(obs, es, env.privileged(state))
        acts.append(a)
        state, obs = env.step(state, a)
        forces.append(obs["force"][:, : obs["force_count"][0]])
    return env, state, obs, acts, forces


@pytest.mark.mjx
@pytest.mark.parametrize("task", TASK_NAMES)
def test_mjx_jax_matches_mujoco_c(task):
    _check_matches_mujoco_c(task, "mjx_jax")


@pytest.mark.mjx
@pytest.mark.parametrize("task", TASK_NAMES)
def test_mjx_warp_matches_mujoco_c(task):
    pytest.importorskip("warp", reason="optional extra: pip install -e .[warp]")
    _check_matches_mujoco_c(task, "mjx_warp")


def _check_matches_mujoco_c(task, backend):
    cpu, cs, co, acts, cforces = _record(task)
    env = make_env(task, num_worlds=1, backend=backend, render=False, ft_noise=None, mjx_fast_compile=True)
    state, obs = env.reset(seed=2)
    _, cobs = cpu.reset(seed=2)
    np.testing.assert_allclose(obs["state"], cobs["state"], atol=1e-5)
    # the settle frame's compensated F/T (free space: only the grasp settling, ~0.1 N) agrees between backends
    n = obs["force_count"][0]
    np.testing.assert_allclose(obs["force"][0, :n], cobs["force"][0, :n], atol=0.02)
    assert np.abs(obs["force"][0, :n, :3]).max() < 0.2
    jforces = []
    for a in acts:
        state, obs = env.step(state, a)
        jforces.append(obs["force"][:, : obs["force_count"][0]])
    assert np.concatenate(cforces, 1).shape == np.concatenate(jforces, 1).shape
    pose_err = np.abs(obs["state"] - co["state"])[0]
    assert pose_err[:3].max() < 1e-3 and pose_err[3:6].max() < 1e-2, pose_err
    b = env.ids.bodies[OBJECT[task]]
    obj_err = np.abs(state.view["xpos"][0, b] - cs.view["xpos"][0, b]).max()
    assert obj_err < 1e-3, obj_err
    pc, pj = float(cs.metrics["peak_force"][0]), float(state.metrics["peak_force"][0])
    assert pc > 0.5, "the replayed sequence makes contact"
    assert abs(pc - pj) < max(1.0, 0.15 * pc), (pc, pj)
    for k in ("success", "failed", "failure_reason"):
        assert state.metrics[k][0] == cs.metrics[k][0], k


@pytest.mark.mjx
def test_mjx_warp_overflow_is_detected():
    pytest.importorskip("warp", reason="optional extra: pip install -e .[warp]")
    from sim_tasks.mjx_backend import ContactOverflowError

    env = make_env("gear", num_worlds=2, backend="mjx_warp", render=False, naconmax=1, njmax=8)
    state, obs = env.reset(seed=0)
    with pytest.raises(ContactOverflowError):
        for _ in range(150):
            a = np.zeros((2, 7), np.float32)
            a[:, 2] = -0.01
            a[:, 6] = 0.034
            state, obs = env.step(state, a)
