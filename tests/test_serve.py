"""The policy server, its client and the real-time executor, over real localhost sockets with the tiny checkpoint."""

from __future__ import annotations

import socket
import threading
import time
import urllib.error
import urllib.request

import msgpack
import numpy as np
import pytest

from favla_client import ForceWindows, PolicyClient, RobotLoop, ServerError, WireError, packb, sim_obs_to_wire, unpackb


# ---------------------------------------------------------------------------------------------------- no model
def test_wire_is_openpi_msgpack_numpy_and_refuses_what_is_not_plain_data():
    x = np.arange(6, dtype=np.float32).reshape(2, 3)
    raw = msgpack.unpackb(packb({"a": x, "s": np.int16(3)}))  # the maps on the wire, as openpi-client writes them
    assert raw["a"] == {b"__ndarray__": True, b"data": x.tobytes(), b"dtype": "<f4", b"shape": [2, 3]}
    assert raw["s"] == {b"__npgeneric__": True, b"data": 3, b"dtype": "<i2"}
    back = unpackb(packb({"a": x, "e": np.zeros((0, 6)), "b": np.array([True, False])}))
    np.testing.assert_array_equal(back["a"], x)
    assert back["a"].dtype == np.float32 and back["e"].shape == (0, 6) and back["b"].dtype == bool
    with pytest.raises(WireError, match="dtype object cannot be sent"):
        packb({"o": np.array([object()])})
    bad = [({b"__ndarray__": True, b"data": b"\0" * 8, b"dtype": "|O", b"shape": [1]}, r"array dtype '\|O'"),
           ({b"__ndarray__": True, b"data": b"\0" * 7, b"dtype": "<f4", b"shape": [2]},
            r"7 bytes do not match dtype <f4 and shape \[2\] \(8 bytes expected\)"),
           ({b"__ndarray__": True, b"data": b"", b"dtype": "<f4", b"shape": [-1]}, "shape .* non-negative"),
           ({b"__ndarray__": True, b"data": b"", b"dtype": "V8", b"shape": [0]}, "array dtype 'V8'")]
    for m, match in bad:
        with pytest.raises(WireError, match=match):
            unpackb(msgpack.packb(m))
    with pytest.raises(WireError, match="not a valid msgpack message"):
        unpackb(b"\xc1")


def test_robot_loop_keeps_its_grid_and_skips_what_an_overrun_passed():
    now = [0.0]
    ran = []

    def tick(t):
        ran.append((t, now[0]))
        now[0] += 0.35 if t == 2 else 0.01  # tick 2 overruns by 2.5 periods

    stats = RobotLoop(10.0, clock=lambda: now[0], sleep=lambda s: now.__setitem__(0, now[0] + s)).run(tick, steps=8)
    assert [t for t, _ in ran] == [0, 1, 2, 5, 6, 7]  # 3 and 4 were due while 2 ran
    assert [round(at, 6) for t, at in ran if t != 5] == [0.0, 0.1, 0.2, 0.6, 0.7]
    assert stats.overruns == 1 and stats.skipped == 2 and stats.ticks == 6
    assert RobotLoop(10.0).run(lambda t: t < 2, steps=10).ticks == 3


def test_client_imports_without_jax_or_favla():
    """The robot-side package needs numpy, websockets and msgpack only."""
    import subprocess
    import sys

    code = ("import sys, favla_client, favla_client.client; "
            "bad = [m for m in ('jax', 'favla', 'sim_tasks', 'mujoco') if m in sys.modules]; "
            "assert not bad, bad")
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)


# ---------------------------------------------------------------------------------------------------- with a server
@pytest.fixture(scope="module")
def served(tiny_favla_checkpoint):
    """The tiny checkpoint behind a localhost server (adaptive N_max = 2; cycle 4), warmed up once."""
    from favla.policy.config import RuntimeConfig
    from favla.serve import ServerThread, load_server

    server = load_server(str(tiny_favla_checkpoint["checkpoint"]), runtime=RuntimeConfig(mode="adaptive", n_max=2),
                         max_message_bytes=2**20)
    server.warmup()
    with ServerThread(server) as st:
        yield server, st


def _env(server):
    import sim_tasks

    return sim_tasks.make_env(server.parts.task, num_worlds=1, backend="cpu", image_size=server.parts.image_size)


def test_sim_through_the_socket_gives_the_in_process_outcomes(served):
    """The same seeded episodes, stepped synchronously through the client over a real socket, end exactly as
    ``favla.evaluate`` ends them in-process: success, peak force, failure reason, steps and AE calls per trial."""
    from favla import evaluate

    server, st = served
    seed, trials, cap = 3, 2, 12
    setting = evaluate.make_settings((), (2,), cycle_length=4)[0]
    assert setting.runtime == server.runtime
    env = _env(server)
    make_policy, _ = evaluate.policy_factory(server.metadata["checkpoint"])
    ref = evaluate.evaluate_setting(lambda b: env, make_policy, setting, trials=trials, num_worlds=1, seed=seed,
                                    max_steps=cap, log=lambda m: None)["summary"]["per_trial"]
    got = {k: [] for k in ("success", "peak_force", "failure_reason", "steps", "ae_calls_per_episode")}
    with PolicyClient("127.0.0.1", st.port) as client:
        assert client.metadata["cycle_length"] == 4 and client.metadata["n_max"] == 2
        for j in range(trials):
            state, obs = env.reset(seed + j)
            client.reset(sim_obs_to_wire(obs), seed=seed + j)
            ae = 0
            for t in range(cap):
                out = client.step(sim_obs_to_wire(obs, images=client.needs_images))
                assert out["t"] == t and out["action"].shape == (7,) and np.all(np.isfinite(out["action"]))
                ae += out["timing"]["ae_call"]
                state, obs = env.step(state, out["action"][None], render=client.needs_images)
                if env.metrics(state)["done"].all():
                    break
            m = env.metrics(state)
            got["success"].append(bool(m["success"][0]))
            got["peak_force"].append(float(m["peak_force"][0]))
            got["failure_reason"].append(int(m["failure_reason"][0]))
            got["steps"].append(t + 1)
            got["ae_calls_per_episode"].append(ae)
    env.close()
    assert got == {k: np.asarray(ref[k]).tolist() for k in got}


def test_openpi_mode_and_force_windows(served, tiny_favla_checkpoint):
    """An openpi-style request gets the whole chunk within the action limits; ``ForceWindows`` (the robot side of
    openpi mode) builds the force windows the streaming mode builds on the server, sample for sample."""
    server, st = served
    env = _env(server)
    _, obs = env.reset(0)
    stream = server.parts.make(server.runtime, instruction="x").builder.builder.stream(1)
    windows = ForceWindows.from_metadata(server.metadata)
    low, high = server.metadata["action_limits"]
    with PolicyClient("127.0.0.1", st.port) as client:
        state = None
        for t in range(12):  # the first pushes pad the windows; later ones shift them
            stream.push(obs, instruction="x")
            windows.push(sim_obs_to_wire(obs)["force"])
            w = windows.windows()
            np.testing.assert_array_equal(w["force_history"], stream._hist[0])
            np.testing.assert_array_equal(w["force_latest"], stream._lat[0])
            if state is None:
                state, _ = env.reset(0)
            state, obs = env.step(state, np.zeros((1, 7), np.float32) + (low + high) / 2)
        req = {"images": {c: obs["images"][c][0] for c in server.cameras}, "state": obs["state"][0], **w,
               "prompt": "mesh the gear onto the central pillar"}
        out = client.infer(req)
        H, a = server.metadata["action_horizon"], server.metadata["action_dim"]
        assert out["actions"].shape == (H, a) and np.all(np.isfinite(out["actions"]))
        assert np.all(out["actions"] >= low) and np.all(out["actions"] <= high)
        assert 0 <= out["nu"] <= 1 and 1 <= out["n"] <= 2 and out["server_timing"]["infer_ms"] > 0
    env.close()


def test_openpi_client_loop_works_unchanged(served):
    """openpi-client's own ``WebsocketClientPolicy`` (when installed) reads the metadata and gets chunks."""
    wcp = pytest.importorskip("openpi_client.websocket_client_policy")
    server, st = served
    policy = wcp.WebsocketClientPolicy("127.0.0.1", st.port)
    assert policy.get_server_metadata()["model"] == server.metadata["model"]
    assert policy.infer(server.blank_openpi_obs())["actions"].shape == (server.metadata["action_horizon"], 7)
    with pytest.raises(RuntimeError, match=r"obs\['state'\]: expected shape \(7,\), got \(6,\)"):
        policy.infer({**server.blank_openpi_obs(), "state": np.zeros(6, np.float32)})
    policy._ws.close()  # openpi-client has no close(); a session left open would count in later tests' server.active


def test_bad_input_names_the_field_and_the_server_stays_up(served):
    server, st = served
    env = _env(server)
    _, obs = env.reset(1)
    env.close()
    good = sim_obs_to_wire(obs)
    f0 = np.zeros((0, 6), np.float32)
    s7 = np.zeros(7, np.float32)
    cases = [
        ({"type": "step", "obs": {"state": s7, "force": f0}}, r"type: 'step' needs a synchronous session"),
        ({"type": "reset", "obs": good, "mode": "fast"}, r"mode: expected one of \['sync', 'realtime'\], got 'fast'"),
        ({"type": "bogus"}, r"type: expected one of \['reset', 'step', 'obs', 'stop'\].*got 'bogus'"),
        ({"type": "reset", "obs": {**good, "observation/state": s7}}, r"obs: unexpected key 'observation/state'"),
        ({"type": "reset", "obs": {"images": good["images"], "force": f0}}, r"obs: missing key 'state'"),
        ({"type": "reset", "obs": {**good, "images": {"head": good["images"]["head"]}}},
         r"obs\['images'\]: missing camera 'wrist'; the model expects \['head', 'wrist'\]"),
        ({"type": "reset", "obs": {**good, "images": {**good["images"], "side": good["images"]["head"]}}},
         r"obs\['images'\]: unknown camera 'side'"),
        ({"type": "reset", "obs": {**good, "images": {**good["images"], "head": good["images"]["head"] / 255.0}}},
         r"obs\['images'\]\['head'\]: expected uint8 pixels, got dtype float64"),
        ({"type": "reset", "obs": {**good, "state": np.zeros(7, np.int64)}},
         r"obs\['state'\]: expected a float array \(float32\), got dtype int64"),
        ({"type": "reset", "obs": {**good, "state": np.zeros((1, 7), np.float32)}},
         r"obs\['state'\]: expected shape \(7,\), got \(1, 7\)"),
        ({"type": "reset", "obs": {**good, "state": s7 + np.array([0, 0, np.nan, 0, 0, 0, 0], np.float32)}},
         r"obs\['state'\]: contains NaN or Inf \(first at index \[2\]\)"),
        ({"type": "reset", "obs": {**good, "force": np.full((3, 6), np.inf, np.float32)}},
         r"obs\['force'\]: contains NaN or Inf"),
        ({"type": "reset", "obs": {**good, "force": np.zeros((3, 5), np.float32)}},
         r"obs\['force'\]: expected shape \(\?, 6\), got \(3, 5\)"),
        ({"type": "reset", "obs": good, "seed": -1}, r"seed: expected an integer in \[0, 2\*\*31\), got -1"),
        ({**server.blank_openpi_obs(), "force_latest": np.zeros((3, 6), np.float32)},
         r"obs\['force_latest'\]: expected shape \(10, 6\), got \(3, 6\)"),
        ({**server.blank_openpi_obs(), "prompt": 5}, r"prompt: expected a non-empty string"),
    ]
    with PolicyClient("127.0.0.1", st.port) as client:
        for msg, match in cases:
            with pytest.raises(ServerError, match=match):
                client._call(msg)
        client._ws.send("hello")  # a text frame
        with pytest.raises(ServerError, match="message: expected a binary msgpack frame, got a text frame"):
            client._recv()
        client._ws.send(msgpack.packb({"state": {b"__ndarray__": True, b"data": b"\0", b"dtype": "<f4",
                                                  b"shape": [7]}}))
        with pytest.raises(ServerError, match="1 bytes do not match dtype <f4 and shape"):
            client._recv()
        # after all that, the same connection still serves: a reset then a step without images between cycles
        client.reset(good, seed=1)
        first = client.step(good)
        second = client.step({"state": good["state"], "force": good["force"]})
        assert first["t"] == 0 and second["t"] == 1 and np.all(np.isfinite(second["action"]))
        with pytest.raises(ServerError, match=r"obs\['images'\]: missing; this tick starts a visual cycle"):
            for _ in range(4):
                client.step({"state": good["state"], "force": good["force"]})


def test_oversized_message_key_and_healthz(served):
    """A message over the size limit closes that connection with 1009 (others carry on); with an API key the
    handshake needs it; /healthz answers 200."""
    import websockets.exceptions

    server, st = served
    with PolicyClient("127.0.0.1", st.port) as client:
        client._ws.send(packb({"blob": np.zeros(server.max_message_bytes + 1, np.uint8)}))
        with pytest.raises(websockets.exceptions.ConnectionClosed) as e:
            client._recv(timeout=10)
        assert e.value.rcvd.code == 1009
    with urllib.request.urlopen(f"http://127.0.0.1:{st.port}/healthz", timeout=10) as r:
        assert r.status == 200 and r.read() == b"OK\n"
    server.api_key = "sesame"
    try:
        with pytest.raises(websockets.exceptions.InvalidStatus, match="401"):
            PolicyClient("127.0.0.1", st.port, api_key="wrong")
        with PolicyClient("127.0.0.1", st.port, api_key="sesame") as client:
            assert client.metadata["model"] == server.metadata["model"]
    finally:
        server.api_key = None
    assert server.metadata.get("max_message_bytes") == 2**20


def test_realtime_session_a_stalled_client_and_a_dropped_one(served):
    """A real-time session delivers one action per tick on the server's clock; a client that stops reading does
    not stall the server (another client is served meanwhile); a dropped connection ends its session and threads."""
    server, st = served
    env = _env(server)
    _, obs = env.reset(2)
    env.close()
    good = sim_obs_to_wire(obs)
    stalled = PolicyClient("127.0.0.1", st.port)
    stalled.reset(good, mode="realtime")  # then never reads nor sends again
    with PolicyClient("127.0.0.1", st.port) as client:
        client.reset(good, mode="realtime")
        actions = []
        t_end = time.monotonic() + 0.8
        while time.monotonic() < t_end:
            client.send_obs({"state": good["state"], "force": good["force"][:1]})
            m = client.recv(timeout=0.01)
            if m is not None:
                actions.append(m)
        with pytest.raises(ServerError, match=r"obs\['state'\]: expected shape \(7,\)"):
            client.send_obs({"state": np.zeros(3, np.float32), "force": good["force"]})
            while True:
                client.recv(timeout=5)
        stats = client.stop()
        ts = [a["t"] for a in actions]
        assert ts[0] == 0 and ts == sorted(set(ts)) and len(ts) >= 5
        assert all(np.all(np.isfinite(a["action"])) for a in actions)
        assert stats["ticks"] >= len(ts) and stats["actions"] == stats["ticks"]
        assert stats["prefills"] >= 2 and stats["ae_calls"] >= stats["prefills"] and stats["error"] is None
        assert stats["achieved_ae_hz"] > 0 and stats["prefill_ms_p50"] > 0
        # the stalled session still ticks on the server, and the sync mode works on this connection meanwhile
        client.reset(good)
        assert client.step(good)["t"] == 0
    assert server.active >= 1
    stalled._ws.socket.shutdown(socket.SHUT_RDWR)  # the robot computer goes away without a close frame
    stalled._ws.socket.close()
    deadline = time.monotonic() + 15
    while time.monotonic() < deadline and (server.active > 0 or _executor_threads()):
        time.sleep(0.05)
    assert server.active == 0 and not _executor_threads()


def _executor_threads() -> list[str]:
    return [t.name for t in threading.enumerate() if t.name in ("favla-fast", "favla-slow")]


def test_executor_double_buffer_serves_the_old_cycle_while_a_slow_prefill_runs(served):
    """With a prefill slower than a cycle, every tick still gets an action on time from the old cache (its
    schedule repeated), the late prefills are counted, and each new cache is installed when it lands."""
    from favla.policy.executor import RealtimeExecutor

    server, _ = served
    env = _env(server)
    _, obs = env.reset(4)
    env.close()
    policy = server.make_policy(None)
    fast = policy.prefill

    def slow_prefill(o, cycle):
        time.sleep(0.3)  # ~9 ticks at 30 Hz, against a cycle of 4
        return fast(o, cycle)

    got = []
    ex = RealtimeExecutor(policy, got.append, control_hz=30.0, lookahead_ticks=1, max_ticks=30)
    ex.start(obs, episode_seed=0)  # cycle 0's prefill runs here, at full speed
    policy.prefill = slow_prefill
    assert ex.finished.wait(20)
    stats = ex.stop()
    assert stats["error"] is None and stats["prefill_late"] >= 1 and stats["prefills"] >= 2
    ages = [m["timing"]["cache_age_ticks"] for m in got]
    assert max(ages) > 4  # the expert served a cache older than a cycle
    assert stats["ae_calls"] > stats["prefills"]  # the old cycle's schedule repeated while waiting
    assert len(got) + stats["deadline_misses"] == 29 and all(np.all(np.isfinite(m["action"])) for m in got)


def test_bench_serve_writes_its_table(served, tmp_path):
    """``python -m favla.bench.serve`` on the tiny checkpoint, cut short: every row, the real-time counters, the
    record of where it ran."""
    import json

    from favla.bench import serve as bench

    server, _ = served
    out = tmp_path / "serve.json"
    bench.main(["--checkpoint", server.metadata["checkpoint"], "--calls", "2", "--realtime-s", "0.4",
                "--json", str(out)])
    data = json.loads(out.read_text())
    assert {"openpi infer", "stream tick: prefill + AE"} <= set(data["rows"])
    assert data["rows"]["openpi infer"]["round_trip"]["n"] == 2
    assert data["realtime"]["executor"]["ticks"] >= 3 and data["commit"] and data["machine"]["cpus"] >= 1
    md = out.with_suffix(".md").read_text()
    assert "| openpi infer | 2 |" in md and "deadline misses" in md


def test_on_unsafe_hold_sends_the_hold_action_and_a_safety_event(served):
    """``--on-unsafe hold`` (issue 41): a finite 1e38 N force sample, which once made every action NaN, gets the hold
    action (sim robot: no motion, the gripper width the state reads) and the step's safety event instead of an error,
    in both the streaming and the openpi modes; under ``raise`` (the fixture's server) the same step is refused in
    one line naming the field and the flag. The connect metadata says which."""
    from favla.serve import ServerThread, build_parser, load_server, runtime_from_args

    server, st = served
    args = build_parser().parse_args(["--checkpoint", server.metadata["checkpoint"], "--n-max", "2",
                                      "--on-unsafe", "hold"])
    runtime = runtime_from_args(args, server.parts.model_cfg)
    assert runtime.on_unsafe == "hold" and build_parser().parse_args(["--checkpoint", "x"]).on_unsafe == "raise"
    with pytest.raises(SystemExit):
        build_parser().parse_args(["--checkpoint", "x", "--on-unsafe", "stop"])
    hold_server = load_server(server.metadata["checkpoint"], runtime=runtime, max_message_bytes=2**20)
    env = _env(server)
    _, obs = env.reset(1)
    env.close()
    good = sim_obs_to_wire(obs)
    spiked = good["force"].copy()
    spiked[-1, 0] = 1e38  # finite, so the wire check passes; 1e37+ training std once normalized
    bad_openpi = {**server.blank_openpi_obs(), "force_latest": np.zeros((10, 6), np.float32) + [[1e38, 0, 0, 0, 0, 0]]}
    assert server.metadata["on_unsafe"] == "raise" and server.metadata["hold_action"] is None
    with PolicyClient("127.0.0.1", st.port) as client:
        client.reset(good, seed=1)
        client.step(good)
        with pytest.raises(ServerError, match=r"^step 1: force_latest of world 0 is .* training std .*beyond "
                                              r"RuntimeConfig.max_input_z=10000.*on_unsafe='hold'"):
            client.step({"state": good["state"], "force": spiked})
        with pytest.raises(ServerError, match=r"force_latest of world 0 is .* training std"):
            client.infer(bad_openpi)
    with ServerThread(hold_server) as hst, PolicyClient("127.0.0.1", hst.port) as client:
        md = client.metadata
        assert md["on_unsafe"] == "hold" and md["hold_action"].startswith("no motion")
        client.reset(good, seed=1)
        first = client.step(good)
        assert first["safety_events"] == [] and np.any(first["action"][:6] != 0)
        out = client.step({"state": good["state"], "force": spiked})
        want = np.zeros(7, np.float32)
        want[6] = good["state"][6]
        np.testing.assert_array_equal(out["action"], want)
        ((event,),) = [out["safety_events"]]
        assert event["step"] == 1 and event["kind"] == "input" and "force_latest" in event["detail"]
        later = client.step({"state": good["state"], "force": good["force"]})
        assert later["t"] == 2 and np.all(np.isfinite(later["action"]))
        chunk = client.infer(bad_openpi)
        assert np.all(np.isfinite(chunk["actions"])) and [e["kind"] for e in chunk["safety_events"]] == ["input"]
        assert client.infer(server.blank_openpi_obs())["safety_events"] == []
