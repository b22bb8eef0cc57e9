"""MJX backends vs MuJoCo C on every scene: same scene, controller, sensor and task code, same trajectory.

A fixed action sequence (the scripted expert's first 50 frames, recorded once per task on the MuJoCo C backend and
shared by the tests) is replayed through ``backend="mjx_jax"`` and ``"mjx_warp"`` (MJX with impl="warp"; Warp
kernels run on the CPU here; warp-lang is in the test extra and its kernels are cached under the project cache) in
two pieces, so the replay spends its (slow, on a CPU) MJX frames where the physics differs: the first ``HEAD``
frames from reset (the motion starts: ~1 N of inertial load on the F/T), then, from the MuJoCo C state a few
frames before first contact, the frames ``CONTACT`` through contact (first contact at frame 30 / 27 / 31 / 20 for
usb / gear / box / wipe; 24-28 frames, ~500 physics steps).
Tolerances: after the head frames every F/T sample within 0.05 N / 0.005 N m (observed ~1e-3) and the EE pose
within 1e-4 m / 1e-3 rad; at the end EE pose and the task object's position within 1 mm / 1e-2 rad (float32 MJX vs
float64 MuJoCo C; observed ~1e-4), peak F/T force over the contact piece (> 1.5 N: it is contact, not inertia)
within max(1 N, 15 %), identical success/failure. Compiles use XLA opt level 0 (``mjx_fast_compile``), Warp's
CPU kernels LLVM -O0 (a cold-cache usb + gear warp replay 100 s -> 76 s; the replays run few steps), and the
persistent caches, so reruns are fast.
"""

from __future__ import annotations

import copy
import dataclasses
import functools

import numpy as np
import pytest

from sim_tasks import TASK_NAMES, make_env
from sim_tasks.experts import make_expert

try:
    import warp

    warp.config.optimization_level = 0  # read when a module first compiles (and part of its cache key)
except ImportError:  # the warp tests then fail with make_env's install hint
    pass

STEPS = 50
HEAD = 5
CONTACT = {"usb": (25, 50), "gear": (22, 50), "box": (26, 50), "wipe": (15, 40)}  # [start, end) frames
OBJECT = {"gear": "gear", "usb": "plug", "box": "box", "wipe": "eraser"}


@dataclasses.dataclass(frozen=True)
class Record:
    reset_obs: dict
    acts: list  # [STEPS] actions f32[1, 7]
    obs: list  # [STEPS] observations after each action
    forces: list  # [STEPS] F/T samples [1, n, 6]
    states: list  # [STEPS] EnvState after each action (view, metrics; its MjData advance in place)
    start: object  # EnvState (its own MjData copies) before action CONTACT[task][0]


@functools.lru_cache(maxsize=None)
def _record(task) -> Record:
    env = make_env(task, num_worlds=1, backend="cpu", render=False, ft_noise=None)
    state, obs = env.reset(seed=2)
    reset_obs = obs
    ex = make_expert(task)
    es = ex.init(env, state, 2)
    acts, all_obs, forces, states, start = [], [], [], [], None
    for t in range(STEPS):
        if t == CONTACT[task][0]:  # the cpu state advances in place: keep a copy of the worlds' MjData
            start = dataclasses.replace(state, data=[copy.copy(d) for d in state.data])
        a, es = ex(obs, es, env.privileged(state))
        acts.append(a)
        state, obs = env.step(state, a)
        all_obs.append(obs)
        states.append(state)
        forces.append(obs["force"][:, : obs["force_count"][0]])
    return Record(reset_obs, acts, all_obs, forces, states, start)


@pytest.mark.mjx
@pytest.mark.parametrize("task", TASK_NAMES)
def test_mjx_jax_matches_mujoco_c(task):
    _check_matches_mujoco_c(task, "mjx_jax")


@pytest.mark.mjx
@pytest.mark.parametrize("task", TASK_NAMES)
def test_mjx_warp_matches_mujoco_c(task):
    _check_matches_mujoco_c(task, "mjx_warp")


def _check_matches_mujoco_c(task, backend):
    rec = _record(task)
    env = make_env(task, num_worlds=1, backend=backend, render=False, ft_noise=None, mjx_fast_compile=True)
    state, obs = env.reset(seed=2)
    cobs = rec.reset_obs
    np.testing.assert_allclose(obs["state"], cobs["state"], atol=1e-5)
    # the settle frame's compensated F/T (free space: only the grasp settling, ~0.1 N) agrees between backends
    n = obs["force_count"][0]
    np.testing.assert_allclose(obs["force"][0, :n], cobs["force"][0, :n], atol=0.02)
    assert np.abs(obs["force"][0, :n, :3]).max() < 0.2
    # head: the motion starts from reset
    for t in range(HEAD):
        state, obs = env.step(state, rec.acts[t])
        f = obs["force"][:, : obs["force_count"][0]]
        assert f.shape == rec.forces[t].shape
        np.testing.assert_allclose(f[..., :3], rec.forces[t][..., :3], atol=0.05)
        np.testing.assert_allclose(f[..., 3:], rec.forces[t][..., 3:], atol=0.005)
    err = np.abs(obs["state"] - rec.obs[HEAD - 1]["state"])[0]
    assert err[:3].max() < 1e-4 and err[3:6].max() < 1e-3, err
    # contact: continue from the MuJoCo C state a few frames before first contact
    k, end = CONTACT[task]
    state = dataclasses.replace(rec.start, data=env._mjx.put(rec.start.data))  # same state on the MJX device
    jforces = []
    for a in rec.acts[k:end]:
        state, obs = env.step(state, a)
        jforces.append(obs["force"][:, : obs["force_count"][0]])
    cforces = rec.forces[k:end]
    assert [f.shape for f in cforces] == [f.shape for f in jforces]
    cs, co = rec.states[end - 1], rec.obs[end - 1]
    pose_err = np.abs(obs["state"] - co["state"])[0]
    assert pose_err[:3].max() < 1e-3 and pose_err[3:6].max() < 1e-2, pose_err
    b = env.ids.bodies[OBJECT[task]]
    obj_err = np.abs(state.view["xpos"][0, b] - cs.view["xpos"][0, b]).max()
    assert obj_err < 1e-3, obj_err
    pc = max(float(np.linalg.norm(f[0, :, :3], axis=-1).max()) for f in cforces)
    pj = max(float(np.linalg.norm(f[0, :, :3], axis=-1).max()) for f in jforces)
    assert pc > 1.5, "the replayed piece makes contact"
    assert abs(pc - pj) < max(1.0, 0.15 * pc), (pc, pj)
    for key in ("success", "failed", "failure_reason"):
        assert state.metrics[key][0] == cs.metrics[key][0], key
    # one program for reset's settle frame, every later frame phase and a state handed over from MuJoCo C
    assert env._mjx._step._cache_size() == 1
    # what an expert reads: host arrays, the same as MuJoCo C's within the pose tolerance
    cpriv = make_env(task, num_worlds=1, backend="cpu", render=False).privileged(cs)
    priv = env.privileged(state)
    for key, want in cpriv.items():
        if isinstance(want, np.ndarray) and want.dtype.kind == "f":
            assert isinstance(priv[key], np.ndarray), key
            np.testing.assert_allclose(priv[key], want, atol=2e-2 if "yaw" in key else 2e-3, err_msg=key)
    if env.ids.held_body >= 0:  # opening the gripper releases the grasp weld inside the jitted step
        assert np.asarray(state.data.eq_active)[0, env.ids.grasp_eq]
        a = np.array(rec.acts[end - 1], np.float32)
        a[:, 6] = env.action_limits[1][6]
        state, obs = env.step(state, a)
        assert not state.held[0] and not np.asarray(state.data.eq_active)[0, env.ids.grasp_eq]


@pytest.mark.mjx
def test_mjx_sensor_noise_is_drawn_on_the_device():
    """MJX draws the F/T noise inside the jitted step (a ``jax.random`` stream seeded from the episode's Generator):
    it changes the observed force only, only on real samples (the padding stays zero), with the configured spread,
    and the same seed repeats it."""
    kw = dict(num_worlds=1, backend="mjx_jax", render=False, mjx_fast_compile=True)
    sd = (0.5, 0.02)
    quiet, noisy = make_env("usb", ft_noise=None, **kw), make_env("usb", ft_noise=sd, **kw)

    def run(env, seed):
        state, obs = env.reset(seed=seed)
        out = [obs]
        for t in range(6):
            state, obs = env.step(state, _record("usb").acts[t])
            out.append(obs)
        return out, env.metrics(state)

    q, qm = run(quiet, 2)
    a, am = run(noisy, 2)
    b, _ = run(noisy, 2)
    c, _ = run(noisy, 3)
    diffs = []
    for oq, oa, ob in zip(q, a, b):
        np.testing.assert_array_equal(oa["state"], oq["state"])  # the noise never reaches the physics
        np.testing.assert_array_equal(oa["force"], ob["force"])  # same seed, same draws
        n = oq["force_count"][0]
        np.testing.assert_array_equal(oa["force"][:, n:], 0)  # padding stays zero
        diffs.append((oa["force"] - oq["force"])[0, :n])
    d = np.concatenate(diffs)  # [samples, 6]
    assert d.shape[0] >= 40
    np.testing.assert_allclose(d[:, :3].std(), sd[0], rtol=0.25)
    np.testing.assert_allclose(d[:, 3:].std(), sd[1], rtol=0.25)
    assert not np.array_equal(a[-1]["force"], c[-1]["force"])
    for key, v in qm.items():  # metrics come from the noise-free force
        np.testing.assert_array_equal(am[key], v, err_msg=key)


@pytest.mark.mjx
def test_mjx_jax_line_search_cap():
    """MJX-JAX's device model carries its own line-search cap (``robot.MJX_JAX_LS_ITERATIONS``; the replays above run
    under it) while ``env.model``, and so the MuJoCo C path, keep the MJCF's; an explicit cap overrides it, a bad one is refused naming the field;
    on gear's contact piece the default cap gives the MJCF cap's trajectory and forces."""
    from sim_tasks import robot

    kw = dict(backend="mjx_jax", render=False)
    env = make_env("usb", **kw)
    assert env._mjx.ls_iterations == env._mjx.mx.opt.ls_iterations == robot.MJX_JAX_LS_ITERATIONS
    assert robot.MJX_JAX_LS_ITERATIONS < robot.LS_ITERATIONS == env.model.opt.ls_iterations
    for bad in (0, 2.5, True):
        with pytest.raises(ValueError, match=r"mjx_ls_iterations=.*expected None .* or an int >= 1"):
            make_env("usb", mjx_ls_iterations=bad, **kw)
    # through gear's contact piece the default cap gives the MJCF cap's trajectory and forces (a cap of 1 moves them
    # by ~3e-5 here); telling caps 2-4 apart takes more worlds and frames: experiments/gpu/ls_cap.py
    rec, (k, end) = _record("gear"), CONTACT["gear"]
    runs = []
    for cap in (None, robot.LS_ITERATIONS):
        env = make_env("gear", num_worlds=1, ft_noise=None, mjx_fast_compile=True, mjx_ls_iterations=cap, **kw)
        assert env._mjx.mx.opt.ls_iterations == (cap or robot.MJX_JAX_LS_ITERATIONS)
        state = dataclasses.replace(rec.start, data=env._mjx.put(rec.start.data))
        out = []
        for a in rec.acts[k:end]:
            state, obs = env.step(state, a)
            out.append(np.concatenate([obs["state"].ravel(), obs["force"].ravel()]))
        runs.append(np.stack(out))
    assert np.abs(runs[0][:, 7:]).max() > 1.5  # the piece is in contact
    np.testing.assert_allclose(runs[0], runs[1], rtol=0, atol=1e-6)


@pytest.mark.mjx
def test_mjx_warp_overflow_is_detected():
    from sim_tasks.mjx_backend import ContactOverflowError

    import warp

    with pytest.raises(ValueError, match=r"warp_graph_mode='graphs'; expected one of \('jax'"):
        make_env("gear", num_worlds=2, backend="mjx_warp", render=False, warp_graph_mode="graphs")
    env = make_env("gear", num_worlds=2, backend="mjx_warp", render=False, naconmax=1, njmax=8)
    # XLA's graphs, not Warp's per-address captures (MJX's GPU default), whatever the platform
    assert env._mjx.mx.opt._impl.graph_mode == warp.JaxCallableGraphMode.JAX
    from sim_tasks import robot

    assert env._mjx.ls_iterations == robot.LS_ITERATIONS  # the MJCF's: MJX-JAX's own cap is not Warp's
    state, obs = env.reset(seed=0)
    with pytest.raises(ContactOverflowError):
        for _ in range(150):
            a = np.zeros((2, 7), np.float32)
            a[:, 2] = -0.01
            a[:, 6] = 0.034
            state, obs = env.step(state, a)


@pytest.mark.mjx
def test_sim_bench_mjx_warp_row(tmp_path):
    """``python -m sim_tasks.bench`` (issue 3's throughput command): an MJX-Warp row per graph mode, in JSON and in
    the markdown table, a rejected mode as a usage error."""
    import json

    from sim_tasks import bench

    with pytest.raises(SystemExit):
        bench.main(["--tasks", "usb", "--backends", "mjx_warp", "--warp-graph-mode", "graphs"])
    with pytest.raises(SystemExit):
        bench.main(["--tasks", "usb", "--backends", "mjx_warp", "--mjx-frames", "0"])
    with pytest.raises(SystemExit):
        bench.main(["--tasks", "usb", "--backends", "mjx_warp", "--mjx-ls-iterations", "0"])
    out = tmp_path / "sb"
    assert bench.main(["--tasks", "usb", "--backends", "mjx_warp", "--mjx-worlds", "2", "--mjx-fast-compile",
                       "--mjx-frames", "4", "--out", str(out)]) == 0
    rec = json.loads((tmp_path / "sb_usb.json").read_text())
    (row,) = rec["runs"]
    assert "error" not in row, row
    assert row["warp_graph_mode"] == "jax" and row["worlds"] == 2 and row["frames"] == 4
    assert row["physics_steps_per_s"] > 0 and row["device_physics_steps_per_s"] > 0
    assert rec["mujoco_c_steps_per_s"] > 0
    assert row["ls_iterations"] == 10
    assert "| usb | mjx_warp (jax graphs, ls 10) | 2 |" in (tmp_path / "sb.md").read_text()


@pytest.mark.mjx
@pytest.mark.parametrize("task", ["gear", "wipe"])  # a push on the held object, a step of the fixture's height
def test_mjx_disturbance_matches_mujoco_c(task, monkeypatch):
    """``--variant disturb`` on MJX-JAX: handed the MuJoCo C state a few frames before first contact, the device
    step detects the same first contact, starts the disturbance at the same control step (contact + the seeded
    delay, here fixed to 3 steps so the replayed piece covers it), and follows MuJoCo C's trajectory and forces
    through it: end pose and object within 1 mm, the disturbed frames' mean F/T within 15 %, identical outcome."""
    import importlib

    from sim_tasks import core

    mod = importlib.import_module(f"sim_tasks.tasks.{task}")
    dist = dataclasses.replace(mod.SPEC.disturbance, delay=(0.1, 0.1),
                               **({"duration": (0.3, 0.3)} if mod.SPEC.disturbance.kind == "push" else {}))
    monkeypatch.setattr(mod, "SPEC", dataclasses.replace(mod.SPEC, disturbance=dist))
    k, end = CONTACT[task]
    cenv = make_env(task, num_worlds=1, backend="cpu", render=False, ft_noise=None, variant="disturb")
    state, obs = cenv.reset(seed=2)
    ex = make_expert(task)
    es = ex.init(cenv, state, 2)
    acts, cforces, start = [], [], None
    for t in range(end):
        if t == k:
            start = dataclasses.replace(state, data=[copy.copy(d) for d in state.data])
        a, es = ex(obs, es, cenv.privileged(state))
        state, obs = cenv.step(state, a)
        if t >= k:
            acts.append(a)
            cforces.append(obs["force"][:, : obs["force_count"][0]])
    cdist = state.info["disturb"]
    assert start.info["disturb"]["start"][0] == -1, "the piece begins before first contact"
    assert k < cdist["start"][0] <= end - 5, "the disturbance starts inside the replayed piece"
    env = make_env(task, num_worlds=1, backend="mjx_jax", render=False, ft_noise=None, mjx_fast_compile=True,
                   variant="disturb")
    jstate = dataclasses.replace(start, data=env._mjx.put(start.data))
    jforces = []
    for a in acts:
        jstate, jobs = env.step(jstate, a)
        jforces.append(jobs["force"][:, : jobs["force_count"][0]])
    jdist = env.privileged(jstate)["info"]["disturb"]
    assert jdist["start"][0] == cdist["start"][0]
    np.testing.assert_allclose(jdist["vec"], cdist["vec"], rtol=1e-6)
    pose_err = np.abs(jobs["state"] - obs["state"])[0]
    assert pose_err[:3].max() < 1e-3 and pose_err[3:6].max() < 1e-2, pose_err
    b = env.ids.bodies[OBJECT[task]]
    assert np.abs(jstate.view["xpos"][0, b] - state.view["xpos"][0, b]).max() < 1e-3
    if dist.kind == "lift":
        np.testing.assert_allclose(np.asarray(jstate.view["mocap_pos"])[0, 0], state.view["mocap_pos"][0, 0],
                                   atol=1e-7)
    else:  # the push is on the device model's held body while it lasts (3 + 9 steps after first contact)
        assert np.asarray(jstate.data.xfrc_applied).shape[1] == env.model.nbody
    # the disturbed frames' F/T: the same mean; frame by frame the onset is a transient the float32 step resolves
    # differently (gear: one frame's spike, 6.2 N on MuJoCo C vs 3.4 N on MJX; wipe's sliding eraser on the stepped
    # board differs by up to 6 N in single frames)
    s0 = int(cdist["start"][0]) - 1 - k
    pc = np.array([np.linalg.norm(f[0, :, :3], axis=-1).max() for f in cforces[s0:]])
    pj = np.array([np.linalg.norm(f[0, :, :3], axis=-1).max() for f in jforces[s0:]])
    assert pc.max() > 1.5, "the disturbed frames are in contact"
    assert abs(pc.mean() - pj.mean()) < max(0.3, 0.15 * pc.mean()), (pc, pj)
    for key in ("success", "failed", "failure_reason"):
        assert jstate.metrics[key][0] == state.metrics[key][0], key
    assert env._mjx._step._cache_size() == 1
    assert core.disturbance_record(dist, jdist, 0, jstate.steps)["start_step"] == int(cdist["start"][0])
