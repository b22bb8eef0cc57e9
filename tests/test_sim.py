"""sim_tasks on the MuJoCo C backend: API contract, F/T sensing, task rules, experts, dataset writing."""

from __future__ import annotations

import json
import os
import pathlib
import signal
import subprocess
import sys
import time

import mujoco
import numpy as np
import pytest

from sim_tasks import FAILURE_REASONS, TASK_NAMES, make_env, robot
from sim_tasks.experts import make_expert
from sim_tasks.mjx_backend import ContactOverflowError

REPO = pathlib.Path(__file__).resolve().parent.parent


def hold(env, state, grip=None):
    """Action that keeps the controller target (zero delta) and the gripper width."""
    a = np.zeros((env.num_worlds, 7), np.float32)
    a[:, 6] = state.grip_target if grip is None else grip
    return a


@pytest.mark.parametrize("task", TASK_NAMES)
def test_api_shapes_and_metrics(task):
    env = make_env(task, num_worlds=2, backend="cpu", image_size=24)
    state, obs = env.reset(seed=3)
    assert isinstance(env.instruction, str) and env.instruction
    assert obs["images"]["head"].shape == (2, 24, 24, 3) and obs["images"]["head"].dtype == np.uint8
    assert obs["images"]["wrist"].shape == (2, 24, 24, 3)
    assert obs["state"].shape == (2, 7) and obs["state"].dtype == np.float32
    assert obs["force"].shape == (2, robot.MAX_SAMPLES, 6) and obs["force"].dtype == np.float32
    counts = []
    for _ in range(3):
        state, obs = env.step(state, hold(env, state))
        counts.append(int(obs["force_count"][0]))
        n = counts[-1]
        assert np.all(obs["force"][:, n:] == 0), "rows past force_count must be zero padding"
    assert sorted(counts) == [6, 7, 7], "200 Hz samples per 30 Hz frame follow the 6/7/7 pattern"
    m = env.metrics(state)
    assert set(m) == {"success", "failed", "failure_reason", "peak_force", "safety_stop", "done", "time"}
    assert all(v.shape == (2,) for v in m.values())
    np.testing.assert_allclose(m["time"], 3 / 30, atol=1e-6)
    assert env.failure_reasons == FAILURE_REASONS and env.failure_reasons[0] == "none"
    lo, hi = env.action_limits
    assert lo.shape == hi.shape == (7,) and np.all(lo < hi)
    env.close()


def test_reset_is_seeded():
    env = make_env("usb", num_worlds=3, backend="cpu", render=False)
    _, o1 = env.reset(seed=11)
    _, o2 = env.reset(seed=11)
    _, o3 = env.reset(seed=12)
    np.testing.assert_array_equal(o1["state"], o2["state"])
    assert not np.allclose(o1["state"], o3["state"])
    assert not np.allclose(o1["state"][0], o1["state"][1]), "worlds get different initial states"


def test_bad_inputs_raise_clear_errors():
    with pytest.raises(ValueError, match="task"):
        make_env("peg", num_worlds=1)
    with pytest.raises(ValueError, match="variant"):
        make_env("gear", variant="plaid")
    with pytest.raises(ValueError, match="backend"):
        make_env("gear", backend="gpu")
    env = make_env("gear", num_worlds=2, backend="cpu", render=False)
    state, _ = env.reset(0)
    with pytest.raises(ValueError, match=r"\(2, 7\)"):
        env.step(state, np.zeros((2, 6)))
    with pytest.raises(ValueError, match="NaN"):
        env.step(state, np.full((2, 7), np.nan))


@pytest.mark.parametrize("task", ["gear", "box"])
def test_ft_reads_zero_at_rest(task):
    """Tool (+ held gear) weight is compensated: hovering in free space reads ~0 N / ~0 N m."""
    env = make_env(task, num_worlds=2, backend="cpu", render=False, ft_noise=None)
    state, obs = env.reset(seed=0)
    for _ in range(15):
        state, obs = env.step(state, hold(env, state))
    n = int(obs["force_count"][0])
    assert np.abs(obs["force"][:, :n, :3]).max() < 0.05
    assert np.abs(obs["force"][:, :n, 3:]).max() < 0.005


def test_ft_reads_known_pressing_force():
    """Pressing the held eraser on the board: F/T fz equals the summed contact normal force and the impedance law."""
    env = make_env("wipe", num_worlds=1, backend="cpu", render=False, ft_noise=None)
    state, obs = env.reset(seed=1)
    # move over the board centre, flat, then press 6 mm below first contact
    for _ in range(60):
        p = env.privileged(state)
        a = hold(env, state)
        goal = p["board_pos"][0, :2] - (p["eraser_pos"][0, :2] - p["ee_pose"][0, :2])
        a[0, :2] = np.clip(0.3 * (goal - p["target"][0, :2]), -0.01, 0.01)
        a[0, 3:5] = np.clip(-0.3 * p["target"][0, 3:5], -0.05, 0.05)
        a[0, 2] = np.clip(0.3 * (0.02 - p["eraser_bottom"][0]), -0.01, 0.01)
        state, obs = env.step(state, a)
    for _ in range(40):
        a = hold(env, state)
        a[0, 2] = -0.0005 if obs["force"][0, 0, 2] < 6.0 else 0.0
        state, obs = env.step(state, a)
    for _ in range(20):
        state, obs = env.step(state, hold(env, state))
    d = state.data[0]
    eraser = env.ids.bodies["eraser"]
    normal = 0.0
    f6 = np.zeros(6)
    for c in range(d.ncon):
        con = d.contact[c]
        if eraser in (env.model.geom_bodyid[con.geom1], env.model.geom_bodyid[con.geom2]):
            mujoco.mj_contactForce(env.model, d, c, f6)
            normal += f6[0]
    fz = obs["force"][0, : obs["force_count"][0], 2].mean()
    assert normal > 4.0, "the eraser presses on the board"
    assert abs(fz - normal) < 0.05 * normal + 0.1
    # impedance: contact force = kp * (z - z_target) + held weight (the arm carries the eraser's weight)
    z, zt = env.privileged(state)["ee_pose"][0, 2], state.target[0, 2]
    expected = robot.KP_POS * (z - zt) + env.ids.held_mass * 9.81
    assert abs(fz - expected) < 0.1 * expected


def test_usb_opening_gripper_early_fails():
    env = make_env("usb", num_worlds=2, backend="cpu", render=False)
    state, obs = env.reset(seed=0)
    a = hold(env, state, grip=robot.MAX_GRIPPER_WIDTH)
    state, obs = env.step(state, a)
    m = env.metrics(state)
    assert m["failed"].all() and m["done"].all() and not m["success"].any()
    assert [env.failure_reasons[k] for k in m["failure_reason"]] == ["released_early"] * 2
    # the released plug falls: it is no longer carried by the gripper
    z0 = env.privileged(state)["plug_pos"][:, 2].copy()
    for _ in range(5):
        state, _ = env.step(state, a)
    assert np.all(env.privileged(state)["plug_pos"][:, 2] < z0 - 0.01)


def test_gear_excess_force_triggers_safety_stop():
    env = make_env("gear", num_worlds=1, backend="cpu", render=False)
    state, obs = env.reset(seed=0)
    for _ in range(120):  # ram straight down (misaligned: onto the pillar top / neighbour teeth) at full speed
        p = env.privileged(state)
        a = hold(env, state)
        goal = p["base_pos"][0, :2] + 0.003 - (p["gear_pos"][0, :2] - p["ee_pose"][0, :2])
        a[0, :2] = np.clip(0.3 * (goal - p["ee_pose"][0, :2]), -0.01, 0.01)
        a[0, 2] = -0.01
        state, obs = env.step(state, a)
        if env.metrics(state)["done"][0]:
            break
    m = env.metrics(state)
    assert m["safety_stop"][0] and m["failed"][0] and m["done"][0]
    assert env.failure_reasons[m["failure_reason"][0]] == "safety_stop"
    assert m["peak_force"][0] > 30.0


@pytest.mark.parametrize("task", TASK_NAMES)
def test_instruction_fits_the_models_prompt(task):
    """Every instruction fits the byte tokenizer's 48 tokens (BOS + bytes + EOS) of the model configs, so no model
    sees a truncated prompt (``TaskSpec.instruction``)."""
    from favla.data.tokenizer import ByteTokenizer
    from favla.models.config import SIZES, get_model_config
    from sim_tasks import get_spec

    text = get_spec(task).instruction
    for size in SIZES:
        limit = get_model_config(f"favla_{size}").max_token_len
        assert ByteTokenizer().encode(text, limit + 1)[1].sum() <= limit, (size, text)


def test_sample_init_is_checked():
    """A ``sample_init`` result with a misspelled key or a body / joint the scene lacks fails at reset, naming it."""
    import dataclasses

    from sim_tasks import get_spec
    from sim_tasks.env import Env

    spec = get_spec("gear")
    for bad, message in (({"mocaps": {}}, r"unknown: \['mocaps'\]"),
                         ({"free": {"gearr": ((0, 0, 0), (1, 0, 0, 0))}}, "no body 'gearr'"),
                         ({"qpos": {"hinge": 0.0}}, "no joint 'hinge'")):
        def sample(rng, variant, bad=bad):
            return {**spec.sample_init(rng, variant), **bad}
        env = Env(dataclasses.replace(spec, sample_init=sample), num_worlds=1, render=False)
        with pytest.raises(ValueError, match=message):
            env.reset(0)
        env.close()


def test_held_object_needs_its_grasp_weld():
    """A scene whose held body has no ``grasp`` weld is refused when the env is built (the grasp toggle would
    otherwise index equality -1: the last constraint, or none)."""
    env = make_env("gear", num_worlds=1, backend="cpu", render=False)
    xml = env.xml
    env.close()
    with pytest.raises(ValueError, match="held_body='gear': the scene has no equality constraint named 'grasp'"):
        make_env("gear", num_worlds=1, backend="cpu", render=False, model_xml=xml.replace('name="grasp"', 'name="g"'))


def test_threads_step_the_same_physics():
    """``num_threads`` (``--sim-threads``) splits the worlds over threads: every world's physics, force and outcome
    are bit-identical to one thread's (only the images' tile places differ, see tests/test_render.py)."""
    runs = []
    for threads in (1, 2):
        env = make_env("gear", num_worlds=3, backend="cpu", render=False, num_threads=threads)
        state, obs = env.reset(seed=2)
        expert = make_expert("gear")
        es = expert.init(env, state, 2)
        forces = []
        for _ in range(60):  # through the approach into first contact
            action, es = expert(obs, es, env.privileged(state))
            state, obs = env.step(state, action)
            forces.append(obs["force"])
        runs.append((np.stack([d.qpos.copy() for d in state.data]), np.stack(forces), env.metrics(state)))
        env.close()
    (q1, f1, m1), (q2, f2, m2) = runs
    np.testing.assert_array_equal(q1, q2)
    np.testing.assert_array_equal(f1, f2)
    assert np.abs(f1).max() > 0.5  # contact happened, so the comparison covers it
    for k in m1:
        np.testing.assert_array_equal(m1[k], m2[k], err_msg=k)


@pytest.mark.parametrize("task", TASK_NAMES)
def test_expert_solves_task(task):
    env = make_env(task, num_worlds=4, backend="cpu", render=False)
    state, obs = env.reset(seed=5)
    expert = make_expert(task)
    es = expert.init(env, state, 5)
    for _ in range(env.max_episode_steps):
        action, es = expert(obs, es, env.privileged(state))
        state, obs = env.step(state, action)
        if env.metrics(state)["done"].all():
            break
    m = env.metrics(state)
    assert m["success"].sum() >= 3, (task, m)


def test_contact_buffer_overflow_raises(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # MuJoCo writes its warning log (MUJOCO_LOG.TXT) to the working directory
    env0 = make_env("gear", num_worlds=1, backend="cpu", render=False)
    tiny = env0.xml.replace('<compiler angle="radian" autolimits="true"/>',
                            '<compiler angle="radian" autolimits="true"/><size memory="8K"/>')
    env = make_env("gear", num_worlds=1, backend="cpu", render=False, model_xml=tiny)
    state, obs = env.reset(seed=0)
    with pytest.raises(ContactOverflowError, match="buffer full"):
        for _ in range(200):  # descend onto the pillar until contacts need more memory than the arena holds
            a = hold(env, state)
            a[0, 2] = -0.01
            state, obs = env.step(state, a)


# ---------------------------------------------------------------------------- dataset
def _read_dataset(root: pathlib.Path):
    import pyarrow.parquet as pq

    info = json.loads((root / "meta" / "info.json").read_text())
    eps = [json.loads(x) for x in (root / "meta" / "episodes.jsonl").read_text().splitlines()]
    tables = [pq.read_table(root / info["data_path"].format(episode_chunk=0, episode_index=e["episode_index"]))
              for e in eps]
    return info, eps, tables


def test_scene_cli_errors_are_one_line_and_write_nothing(tmp_path, monkeypatch, capsys):
    """A variant the task does not define, a task without a scripted expert, or an --out that holds data: collect /
    view / expert_success stop with one line (exit 2) before any scene is built or any file is written."""
    import dataclasses

    from sim_tasks import collect, experts, expert_success, view
    from sim_tasks.tasks import gear

    out = tmp_path / "data"
    monkeypatch.setattr(gear, "SPEC", dataclasses.replace(gear.SPEC, variants=("default", "size")))
    for main, argv in ((collect.main, ["--task", "gear", "--episodes", "1", "--out", str(out)]),
                       (view.main, ["--task", "gear", "--out", str(tmp_path / "v.png")]),
                       (expert_success.main, ["--tasks", "gear", "--variants", "color", "--out", str(out)])):
        with pytest.raises(SystemExit) as e:
            main(argv + (["--variant", "color"] if main is not expert_success.main else []))
        assert e.value.code == 2
        assert "--variant color: task 'gear' defines ['default', 'size']" in capsys.readouterr().err
    monkeypatch.setattr(experts, "_EXPERTS", {k: v for k, v in experts._EXPERTS.items() if k != "gear"})
    with pytest.raises(SystemExit) as e:
        collect.main(["--task", "gear", "--episodes", "1", "--out", str(out)])
    assert e.value.code == 2 and "--task gear: no scripted expert" in capsys.readouterr().err
    with pytest.raises(ValueError, match="no scripted expert for task='gear'"):
        collect.collect("gear", 1, out, progress=False)  # the library call, too, fails before the writer
    assert not out.exists()
    monkeypatch.undo()
    out.mkdir()
    (out / "keep.txt").write_text("data")
    with pytest.raises(SystemExit) as e:
        collect.main(["--task", "gear", "--episodes", "1", "--out", str(out)])
    assert e.value.code == 2 and "exists and is not empty (pass --overwrite" in capsys.readouterr().err
    assert sorted(p.name for p in out.iterdir()) == ["keep.txt"]


def test_collect_writes_lerobot_v21(tmp_path):
    from sim_tasks import collect

    out = tmp_path / "gear"
    summary = collect.collect("gear", 1, out, seed=0, image_size=16, progress=False)
    assert summary["episodes"] == 1
    info, eps, (table,) = _read_dataset(out)
    assert info["codebase_version"] == "v2.1" and info["fps"] == 30 and info["total_episodes"] == 1
    assert info["total_frames"] == eps[0]["length"] == table.num_rows
    assert info["favla"]["sensor_rate_hz"] == 200 and info["favla"]["task"] == "gear"
    assert abs(info["favla"]["physics_dt"] - 1 / 600) < 1e-12
    feats = info["features"]
    assert feats["observation.force"]["shape"] == [7, 6] and feats["observation.images.head"]["dtype"] == "image"
    assert eps[0]["success"] is True and eps[0]["peak_force"] > 0
    tasks = [json.loads(x) for x in (out / "meta" / "tasks.jsonl").read_text().splitlines()]
    assert tasks == [{"task_index": 0, "task": eps[0]["tasks"][0]}]
    stats = [json.loads(x) for x in (out / "meta" / "episodes_stats.jsonl").read_text().splitlines()]
    assert np.array(stats[0]["stats"]["observation.images.head"]["mean"]).shape == (3, 1, 1)
    cols = table.to_pydict()
    assert set(cols) == set(feats)
    n = table.num_rows
    assert np.allclose(cols["timestamp"], np.arange(n) / 30, atol=1e-4)
    assert cols["frame_index"] == list(range(n)) and cols["index"] == list(range(n))
    force = np.array(cols["observation.force"], np.float32)
    count = np.array(cols["observation.force_count"])
    assert force.shape == (n, 7, 6) and set(count.tolist()) <= {6, 7}
    for k in range(n):
        assert np.all(force[k, count[k]:] == 0)
    assert np.array(cols["observation.state"]).shape == (n, 7)
    act = np.array(cols["action"])
    assert act.shape == (n, 7)
    lo, hi = robot.ACTION_LOW, robot.ACTION_HIGH
    assert np.all(act >= lo - 1e-6) and np.all(act <= hi + 1e-6)
    img = collect._decode_png(cols["observation.images.wrist"][0]["bytes"])
    assert img.shape == (16, 16, 3) and img.dtype == np.uint8
    # LeRobot's loader (lerobot 0.3.3 through datasets.load_dataset) types the columns from this metadata alone:
    # without it, images load as plain {bytes, path} structs and dataset[i] fails
    from favla.data.hf_features import check_hf_metadata

    hf = check_hf_metadata(out / "data" / "chunk-000" / "episode_000000.parquet", feats)
    assert hf["observation.images.head"] == {"_type": "Image"}
    assert hf["observation.state"] == {"feature": {"dtype": "float32", "_type": "Value"}, "length": 7,
                                       "_type": "Sequence"}
    assert hf["observation.force"] == {"shape": [7, 6], "dtype": "float32", "_type": "Array2D"}
    assert hf["timestamp"] == {"dtype": "float32", "_type": "Value"}
    with pytest.raises(FileExistsError, match="--overwrite"):
        collect.collect("gear", 1, out, progress=False)


def test_collect_interrupted_leaves_no_partial_episode(tmp_path):
    out = tmp_path / "ds"
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = subprocess.Popen([sys.executable, "-m", "sim_tasks.collect", "--task", "box", "--episodes", "5", "--out",
                             str(out), "--image-size", "16"], env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    try:
        deadline = time.time() + 120
        eps_file = out / "meta" / "episodes.jsonl"
        while time.time() < deadline:
            if eps_file.exists() and len(eps_file.read_text().splitlines()) >= 1:
                break
            time.sleep(0.05)
        else:
            pytest.fail("collect did not finish an episode in time")
        time.sleep(1.0)  # now inside a later episode
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
    info, eps, tables = _read_dataset(out)
    assert info["total_episodes"] == len(eps) >= 1
    assert info["total_frames"] == sum(e["length"] for e in eps)
    for e, t in zip(eps, tables):
        assert t.num_rows == e["length"]
    listed = {f"episode_{e['episode_index']:06d}.parquet" for e in eps}
    for f in (out / "data" / "chunk-000").iterdir():
        # only listed episodes, hidden temp files, or (killed between rename and meta update) a complete next one
        assert f.name in listed or f.name.startswith(".") or f.name == f"episode_{len(eps):06d}.parquet"


@pytest.mark.parametrize("task", ["gear", "wipe"])
def test_finish_frame_numpy_and_jitted_agree(task):
    """``core.finish_frame`` is the post-physics step of both backends: NumPy with a static sample count on the
    MuJoCo C path, jnp with the count and the settle flag traced inside the MJX step. Same inputs, same frame
    statistics, task info, metrics and observation (float32 vs float64 rounding), whatever the sample count."""
    import jax
    import jax.numpy as jnp

    from sim_tasks import core

    env = make_env(task, num_worlds=3, backend="cpu", render=False, ft_noise=None)
    state, _ = env.reset(seed=1)
    rng = np.random.default_rng(0)
    base = {k: v for k, v in state.view.items() if k in env._view_keys}
    info = {k: v for k, v in state.info.items() if k != "init"}
    metrics = {**state.metrics, "peak_force": np.array([0.0, 50.0, 0.0], np.float32)}
    jitted = jax.jit(lambda view, ft, n, held, info, metrics, settle: core.finish_frame(
        jnp, env.spec, env.ids, env.params, view=view, ft=ft, n=n, held=held, info=info, metrics=metrics,
        time=jnp.float32(0.5), settle=settle, max_time=env._max_time))
    stopped = False
    for n, settle in ((6, False), (7, False), (7, True)):
        ft = np.zeros((3, robot.MAX_SAMPLES, 6), np.float32)
        ft[:, :n] = rng.normal(0, 5, (3, n, 6))
        ft[0, n - 1, 2] = 40.0  # world 0 presses past gear's 30 N safety limit on the frame's last sample
        held = np.array([True, False, True])
        want = core.finish_frame(np, env.spec, env.ids, env.params, view=base, ft=ft, n=n, held=held, info=info,
                                 metrics=metrics, time=np.float32(0.5), settle=settle, max_time=env._max_time)
        got = jax.device_get(jitted(base, ft, np.int32(n), held, info, metrics, np.bool_(settle)))
        wview, winfo, wmetrics, wvec, wforce = want
        gview, ginfo, gmetrics, gvec, gforce = got
        for key in ("frame_peak", "frame_force", "frame_fz", "ee_pose"):
            np.testing.assert_allclose(gview[key], wview[key], rtol=1e-5, atol=1e-6, err_msg=key)
        np.testing.assert_allclose(wview["frame_force"], np.linalg.norm(ft[:, n - 1, :3], axis=-1), rtol=1e-6)
        for key, v in wmetrics.items():
            np.testing.assert_allclose(gmetrics[key], v, rtol=1e-5, err_msg=key)
        assert wmetrics is metrics if settle else set(wmetrics) == set(metrics)
        wl, gl = jax.tree_util.tree_leaves(winfo), jax.tree_util.tree_leaves(ginfo)  # incl. the fixture's tuple
        assert len(wl) == len(gl) and sorted(winfo) == sorted(ginfo)
        for w, g in zip(wl, gl):
            np.testing.assert_allclose(np.asarray(g, float), np.asarray(w, float), rtol=1e-5, atol=1e-6)
        stopped |= (not settle) and bool(wmetrics["safety_stop"].any())
        np.testing.assert_allclose(gvec, wvec, rtol=1e-6, atol=1e-7)
        np.testing.assert_array_equal(gforce, wforce)
        assert not np.shares_memory(wforce, ft)
    assert stopped == (env.spec.safety_limit is not None)  # gear's 30 N stop latched in a merged frame; wipe has none


# ---------------------------------------------------------------------------- disturb variant
def _expert_rollout(task, variant, seed, worlds, steps=None):
    """The scripted expert's episode (noise-free F/T); per step the observation, the frame peak force (what the
    disturbance's contact detection reads) and the push force written into the held body's ``xfrc_applied``."""
    env = make_env(task, num_worlds=worlds, backend="cpu", render=False, variant=variant, ft_noise=None)
    state, obs = env.reset(seed)
    ex = make_expert(task)
    es = ex.init(env, state, seed)
    out = {"state": [], "force": [], "peak": [], "xfrc": [], "mocap": []}
    body = env.disturb_index if env.disturbance is not None and env.disturbance.kind == "push" else 0
    for _ in range(steps or env.max_episode_steps):
        a, es = ex(obs, es, env.privileged(state))
        state, obs = env.step(state, a)
        out["state"].append(obs["state"])
        out["force"].append(obs["force"])
        out["peak"].append(state.view["frame_peak"])
        out["xfrc"].append(np.stack([d.xfrc_applied[body, :3].copy() for d in state.data]))
        out["mocap"].append(state.view["mocap_pos"][:, 0].copy())
        if steps is None and env.metrics(state)["done"].all():
            break
    out = {k: np.stack(v) for k, v in out.items()}  # [T, B, ...]; row t is control step t + 1
    return env, state, out


def test_disturbance_schedule_by_hand():
    """``disturbance_vector`` / ``track_disturbance`` on hand-built states: on for ``duration`` steps from ``start``
    with a linear rise over ``rise`` steps; the start is fixed on the first frame above the contact force, to that
    step + delay, never on the settle frame, and then never moves."""
    from sim_tasks import core

    vec = np.array([[1.0, 2.0, 0.0], [0.0, 0.0, -0.004], [3.0, 0.0, 0.0]])
    st = {"start": np.array([-1, 5, 5], np.int32), "duration": np.array([3, 3, 3], np.int32),
          "rise": np.array([1, 1, 2], np.int32), "delay": np.array([2, 2, 2], np.int32), "vec": vec}
    want = {4: [0, 0, 0], 5: [0, 1, 0.5], 6: [0, 1, 1], 7: [0, 1, 1], 8: [0, 0, 0]}  # scale per world
    for steps, scale in want.items():
        np.testing.assert_array_equal(core.disturbance_vector(np, st, steps), vec * np.array(scale)[:, None])
    dist = core.Disturbance(kind="push", body="gear", magnitude=(1, 2), delay=(0, 1), duration=(0, 1))
    peak = np.array([3.0, 3.0, 1.0])
    fresh = {**st, "start": np.array([-1, 4, -1], np.int32)}
    assert core.track_disturbance(np, dist, fresh, peak, 10, True) is fresh  # settle frame: nothing
    np.testing.assert_array_equal(core.track_disturbance(np, dist, fresh, peak, 10, False)["start"], [12, 4, -1])


@pytest.mark.parametrize("task", TASK_NAMES)
def test_disturbance_fires_after_first_contact(task):
    """``--variant disturb``: the scene is the default one of the same seed and the episode is bit-identical to the
    default variant's until the disturbance starts, at first contact (first frame peak force above the
    disturbance's ``contact_force``) + the seeded delay; it then pushes the held object (``xfrc_applied`` = the
    recorded force, horizontal, within the heading range) or steps the fixture's height by the recorded offset,
    for the recorded duration. The draw repeats with the seed and differs between worlds."""
    from sim_tasks import core

    env, state, dis = _expert_rollout(task, "disturb", 4, 3)
    dist = env.disturbance
    assert dist is not None and env.spec.disturbance is dist
    info = env.privileged(state)["info"]["disturb"]
    start, delay, duration, vec = info["start"], info["delay"], info["duration"], info["vec"]
    lo, hi = dist.magnitude
    mags = np.linalg.norm(vec, axis=-1)
    assert np.all((mags >= lo) & (mags <= hi)) and len(set(mags.round(9))) == 3  # one draw per world
    assert np.all((delay >= round(dist.delay[0] * 30)) & (delay <= round(dist.delay[1] * 30) + 1))
    _, _, ref = _expert_rollout(task, "default", 4, 3, steps=len(dis["state"]))
    for w in range(3):
        contact = np.flatnonzero(dis["peak"][:, w] > dist.contact_force)
        assert contact.size, "the expert makes contact"
        assert start[w] == contact[0] + 1 + delay[w]  # row t is step t + 1
        rec = core.disturbance_record(dist, info, w, state.steps)
        assert rec["contact_step"] == contact[0] + 1 and rec["start_step"] == start[w] and rec["applied"]
        first = start[w] - 1  # the row of the first disturbed step
        assert first < len(dis["state"]), "the disturbance starts within the episode"
        np.testing.assert_array_equal(dis["state"][:first, w], ref["state"][:first, w])
        np.testing.assert_array_equal(dis["force"][:first, w], ref["force"][:first, w])
        steps = np.arange(1, len(dis["state"]) + 1)
        on = (steps >= start[w]) & (steps < start[w] + duration[w])
        ramp = np.minimum((steps - start[w] + 1) / info["rise"][w], 1.0)[:, None]
        if dist.kind == "push":
            assert vec[w, 2] == 0
            np.testing.assert_array_equal(dis["xfrc"][on, w], np.broadcast_to(vec[w] * ramp[on], (on.sum(), 3)))
            np.testing.assert_array_equal(dis["xfrc"][~on, w], 0)
            frame_yaw = 0.0
            if dist.frame is not None:
                frame_yaw = core.quat_to_yaw(np, np.asarray(state.info["init"][w]["mocap"][dist.frame][1]))
            rel = core.wrap_angle(np, np.arctan2(vec[w, 1], vec[w, 0]) - frame_yaw - dist.heading[0])
            assert 0 <= rel % (2 * np.pi) <= dist.heading[1] - dist.heading[0] + 1e-9
        else:
            assert duration[w] > env.max_episode_steps and np.all(vec[w, :2] == 0) and vec[w, 2] != 0
            np.testing.assert_allclose(dis["mocap"][:, w] - dis["mocap"][0, w], vec[w] * (on[:, None] * ramp),
                                       atol=1e-12)
    again = make_env(task, num_worlds=3, backend="cpu", render=False, variant="disturb")
    s1, _ = again.reset(4)
    s2, _ = again.reset(5)
    np.testing.assert_array_equal(s1.info["disturb"]["vec"], vec)
    np.testing.assert_array_equal(s1.info["disturb"]["delay"], delay)
    assert not np.array_equal(s2.info["disturb"]["vec"], vec)


# sha256[:16] of the scripted expert's 3-world default-variant episodes (seed 7: action, state and F/T of every
# step, then the metrics), measured on the commit before the disturb variant existed (bac17ff): the default
# variant must stay bit-identical (MuJoCo C on x86-64; regenerate with _default_digest on that commit if a
# platform's floating point differs)
DEFAULT_DIGEST = {"usb": "9fa153577db99f50", "gear": "4d5a65a9cd28a64e", "box": "871d542289d28a7b",
                  "wipe": "c8521a96f40207df"}


def _default_digest(task):
    import hashlib

    h = hashlib.sha256()
    env = make_env(task, num_worlds=3, backend="cpu", render=False)
    state, obs = env.reset(7)
    ex = make_expert(task)
    es = ex.init(env, state, 7)
    for _ in range(env.max_episode_steps):
        a, es = ex(obs, es, env.privileged(state))
        state, obs = env.step(state, a)
        for x in (a, obs["state"], obs["force"]):
            h.update(np.ascontiguousarray(x).tobytes())
        if env.metrics(state)["done"].all():
            break
    m = env.metrics(state)
    for k in sorted(m):
        h.update(np.asarray(m[k]).tobytes())
    assert "disturb" not in state.info and env.disturbance is None
    assert all(not d.xfrc_applied.any() for d in state.data)
    return h.hexdigest()[:16]


@pytest.mark.parametrize("task", TASK_NAMES)
def test_default_variant_is_unchanged(task):
    assert _default_digest(task) == DEFAULT_DIGEST[task]


def test_disturbance_bad_inputs_name_the_field():
    import dataclasses

    from sim_tasks import core
    from sim_tasks.tasks import gear, wipe

    kw = dict(body="gear", magnitude=(1.0, 2.0), delay=(0.1, 0.2), duration=(0.1, 0.2))
    with pytest.raises(ValueError, match=r"^Disturbance.kind='shake'; expected one of \('push', 'lift'\)$"):
        core.Disturbance(kind="shake", **kw)
    with pytest.raises(ValueError, match=r"^Disturbance.magnitude=\(3.0, 1.0\): expected 0 <= lo <= hi$"):
        core.Disturbance(kind="push", **{**kw, "magnitude": (3.0, 1.0)})
    with pytest.raises(ValueError, match=r"^Disturbance.rise=-1.0: expected seconds >= 0$"):
        core.Disturbance(kind="push", rise=-1.0, **kw)
    with pytest.raises(ValueError, match="variant='disturbed' unknown for task 'gear'"):
        make_env("gear", variant="disturbed", render=False)
    bare = dataclasses.replace(gear.SPEC, disturbance=None)
    with pytest.raises(ValueError, match=r"^variant='disturb': task 'gear' has no TaskSpec.disturbance; give it"):
        core.disturbance_of(bare, "disturb")
    from sim_tasks.env import Env

    with pytest.raises(ValueError, match=r"^gear: Disturbance.body='cog': the scene has no body of that name$"):
        Env(dataclasses.replace(gear.SPEC, disturbance=core.Disturbance(kind="push", **{**kw, "body": "cog"})),
            variant="disturb", render=False)
    lift_gear = core.Disturbance(kind="lift", **kw)  # the gear is a free body, not a mocap fixture
    with pytest.raises(ValueError, match=r"^gear: Disturbance.body='gear' must be a mocap fixture"):
        Env(dataclasses.replace(gear.SPEC, disturbance=lift_gear), variant="disturb", render=False)
    assert core.disturbance_of(wipe.SPEC, "default") is None and core.disturbance_of(wipe.SPEC, "disturb").kind == "lift"


def test_collect_records_the_disturbance(tmp_path):
    """``collect --variant disturb``: info.json describes the disturbance's distribution, every episode entry says
    when and how that episode was disturbed (the env's own record of it)."""
    from sim_tasks import collect

    out = tmp_path / "wipe"
    assert collect.main(["--task", "wipe", "--episodes", "2", "--out", str(out), "--image-size", "16",
                         "--variant", "disturb"]) == 0
    info, eps, tables = _read_dataset(out)
    assert info["favla"]["variant"] == "disturb"
    assert info["favla"]["disturbance"] == {"kind": "lift", "body": "board", "magnitude_m": [0.005, 0.01],
                                            "delay_s": [0.2, 1.2], "duration_s": None, "contact_force_n": 2.5,
                                            "rise_s": 0.2}
    env = make_env("wipe", num_worlds=1, backend="cpu", render=False, variant="disturb")
    for e in eps:
        d = e["disturbance"]
        state, _ = env.reset(e["seed"])
        assert d["kind"] == "lift" and d["delay_steps"] == int(state.info["disturb"]["delay"][0])
        assert d["offset_m"] == state.info["disturb"]["vec"][0].tolist()
        if d["applied"]:
            assert d["start_step"] == d["contact_step"] + d["delay_steps"] <= e["length"]
            assert d["start_time_s"] == pytest.approx(d["start_step"] / 30)
