"""Serve a trained FAVLA checkpoint to a robot over a websocket (msgpack with numpy arrays; never pickle).

    python -m favla.serve --checkpoint DIR [--port 8000] [--host 127.0.0.1] [--n-max 4 | --static-n N] [--api-key K]
                          [--on-unsafe raise|hold]

On connect the server sends one metadata message (model, variant, cameras and image size, state / action / force
dims, force window lengths, normalization stats, control and sensor rates, cycle length, N_max, action limits). Then
every client message is one of (``docs/deploy.md`` has the formats and the timing model):

- **openpi-compatible**: an observation map without a ``type`` key, ``{"images": {cam: u8[h, w, 3]}, "state":
  f32[state_dim], "force_history": f32[tau, 6], "force_latest": f32[tau_latest, 6], "prompt"?: str}``, answered
  by ``{"actions": f32[H, action_dim], "nu", "n", "server_timing": {...}}``: one prefill and one AE call, the whole
  chunk (unnormalized, clipped). openpi-client's ``WebsocketClientPolicy.infer`` works unchanged.
- **FAVLA streaming, synchronous**: ``{"type": "reset", "mode": "sync", "obs": ..., "seed"?, "prompt"?}`` then
  ``{"type": "step", "obs": {"state", "force": f32[k, 6] (the tick's new samples), "images" when needed}}`` once
  per control tick, answered by ``{"type": "action", "action": f32[action_dim], "t", "needs_images", "timing"}``:
  exactly ``FastSlowPolicy.step`` (prefill per visual cycle, adaptive n, noise fixed per cycle, ensemble).
- **FAVLA streaming, real time**: ``{"type": "reset", "mode": "realtime", ...}``, then ``{"type": "obs", ...}``
  whenever inputs are read; the server's ``favla.policy.executor.RealtimeExecutor`` ticks on its own clock and
  sends one ``{"type": "action", ...}`` per control tick; ``{"type": "stop"}`` ends it with ``{"type": "stats"}``.

A message the server cannot use gets a text frame naming the field, the value and what was expected; the session
stays usable and no action is sent for it. A step whose action would be unsafe (an input far outside the training
range, a non-finite chunk or action; ``favla.policy.runtime``'s safety contract) is refused the same way under
``--on-unsafe raise`` (default); under ``--on-unsafe hold`` the reply carries the hold action and the step's
``safety_events`` instead (the metadata says which, and what the hold action is). Messages over ``--max-message-mb`` are refused by the websocket layer
(close code 1009). The server binds to 127.0.0.1 unless ``--host`` says otherwise; with ``--api-key`` a client must
send ``Authorization: Api-Key <key>``. ``GET /healthz`` answers 200.
"""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import http
import logging
import math
import os
import threading
import time
from typing import Any, Sequence

import numpy as np

from favla.policy.config import DEFAULT_ENSEMBLE, ENSEMBLE_MODES, ON_UNSAFE, RuntimeConfig, default_cycle_length
from favla.types import InputError
from favla_client import wire

log = logging.getLogger("favla.serve")

PROTOCOL_VERSION = 1
DEFAULT_MAX_MESSAGE_BYTES = 16 * 2**20
MAX_FORCE_ROWS = 256  # F/T samples per streaming message (200 Hz for > 1 s)
MAX_IMAGE_SIDE = 4096
MAX_PROMPT_CHARS = 1024
STREAM_MODES = ("sync", "realtime")
MESSAGE_TYPES = ("reset", "step", "obs", "stop")
OUT_QUEUE = 8  # real-time actions waiting for a slow client; older ones are dropped (counted)


# ---------------------------------------------------------------------------------------------------- validation
def _array(obs: dict, key: str, shape: tuple[int | None, ...], kind: str, where: str = "obs") -> np.ndarray:
    """``obs[key]`` as an array of ``shape`` (None = any size) and dtype kind ``"float"`` / ``"uint8"``, finite."""
    name = f"{where}[{key!r}]"
    x = obs[key]
    if not isinstance(x, np.ndarray):
        raise InputError(f"{name}: expected a numpy array of shape {_fmt(shape)}, got {type(x).__name__}")
    if x.ndim != len(shape) or any(e is not None and e != a for e, a in zip(shape, x.shape)):
        raise InputError(f"{name}: expected shape {_fmt(shape)}, got {tuple(x.shape)}")
    if kind == "float" and x.dtype.kind != "f":
        raise InputError(f"{name}: expected a float array (float32), got dtype {x.dtype}")
    if kind == "uint8" and x.dtype != np.uint8:
        raise InputError(f"{name}: expected uint8 pixels, got dtype {x.dtype}")
    if kind == "float" and not np.all(np.isfinite(x)):
        bad = np.argwhere(~np.isfinite(x))[0].tolist()
        raise InputError(f"{name}: contains NaN or Inf (first at index {bad}); expected finite values")
    return x


def _fmt(shape: tuple[int | None, ...]) -> str:
    return "(" + ", ".join("?" if s is None else str(s) for s in shape) + (",)" if len(shape) == 1 else ")")


def _check_keys(obs: Any, allowed: Sequence[str], required: Sequence[str], where: str = "obs") -> dict:
    if not isinstance(obs, dict):
        raise InputError(f"{where}: expected a map with keys {list(allowed)}, got {type(obs).__name__}")
    for k in obs:
        if k not in allowed:
            raise InputError(f"{where}: unexpected key {k!r}; expected keys {list(allowed)}")
    for k in required:
        if k not in obs:
            raise InputError(f"{where}: missing key {k!r}; expected keys {list(allowed)}")
    return obs


def _images(obs: dict, cameras: Sequence[str], required: bool, where: str = "obs") -> dict[str, np.ndarray]:
    imgs = obs.get("images")
    if imgs is None:
        if required:
            raise InputError(f"{where}['images']: missing; this tick starts a visual cycle and the model expects "
                             f"cameras {list(cameras)}")
        return {}
    if not isinstance(imgs, dict):
        raise InputError(f"{where}['images']: expected a map camera -> u8[h, w, 3], got {type(imgs).__name__}")
    for cam in imgs:
        if cam not in cameras:
            raise InputError(f"{where}['images']: unknown camera {cam!r}; the model expects {list(cameras)}")
    if required:
        for cam in cameras:
            if cam not in imgs:
                raise InputError(f"{where}['images']: missing camera {cam!r}; the model expects {list(cameras)}")
    out = {}
    for cam in imgs:
        img = _array(imgs, cam, (None, None, 3), "uint8", where=f"{where}['images']")
        if not (0 < img.shape[0] <= MAX_IMAGE_SIDE and 0 < img.shape[1] <= MAX_IMAGE_SIDE):
            raise InputError(f"{where}['images'][{cam!r}]: expected 1..{MAX_IMAGE_SIDE} pixels a side, got "
                             f"{img.shape[:2]}")
        out[cam] = img
    return out


def _prompt(msg: dict, key: str = "prompt") -> str | None:
    p = msg.get(key)
    if p is None:
        return None
    if not isinstance(p, str) or not 0 < len(p) <= MAX_PROMPT_CHARS:
        raise InputError(f"{key}: expected a non-empty string of at most {MAX_PROMPT_CHARS} characters, got "
                         f"{type(p).__name__} {str(p)[:40]!r}")
    return p


def _events(events: Sequence[Any]) -> list[dict]:
    """A reply's ``safety_events``: the runtime's ``SafetyEvent``s of this request (one world: no world index).
    ``kind`` is ``"input"``, ``"chunk"`` or ``"action"``; ``step`` is the control tick (-1 in openpi mode)."""
    return [{"step": int(e.step), "kind": e.kind, "detail": e.detail} for e in events]


# ---------------------------------------------------------------------------------------------------- the server
class PolicyServer:
    """The policy behind the websocket: one loaded checkpoint, one policy per session (shared compiled functions).

    Args:
        parts: ``favla.policy.loading.load_policy_parts(checkpoint)``.
        runtime: the fast–slow setting every session runs (``RuntimeConfig``; its ``cycle_length`` may be None).
        action_limits: ``(low, high)`` f32[action_dim] each that actions are clipped to, or None.
        instruction: the prompt of sessions and requests that send none.
        control_hz / sensor_hz: the rates the checkpoint was trained at (reported in the metadata; the real-time
            executor ticks at ``control_hz``).
        api_key: required ``Authorization: Api-Key <key>`` header (None: none).
        max_message_bytes: larger messages are refused (websocket close code 1009).
        hold_action: ``(raw_obs, last_safe f32[1, a]) -> f32[1, a]``, what a streaming step executes under
            ``runtime.on_unsafe="hold"`` (None: the last safe action); ``hold_action_doc`` describes it in the
            metadata.
    """

    def __init__(self, parts: Any, runtime: RuntimeConfig, *, action_limits: tuple | None, instruction: str,
                 control_hz: float = 30.0, sensor_hz: float = 200.0, api_key: str | None = None,
                 max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES, checkpoint: str | None = None,
                 step: int | None = None, hold_action: Any = None,
                 hold_action_doc: str = "the last safe action"):
        self.parts = parts
        cfg = parts.model_cfg
        self.runtime = runtime.resolved(int(cfg.action_horizon))
        self.action_limits = action_limits
        self.instruction = instruction
        self.control_hz, self.sensor_hz = float(control_hz), float(sensor_hz)
        self.api_key = api_key
        self.max_message_bytes = int(max_message_bytes)
        self.hold_action = hold_action
        self.cameras = tuple(cfg.camera_names)
        self.state_dim = int(cfg.state_dim)
        self.tau, self.tau_latest = int(cfg.force_history_len), int(cfg.force_latest_len)
        self.sessions = 0
        self.active = 0
        probe = self.make_policy(instruction)  # also checks the runtime against the model
        self.metadata = {
            "server": "favla", "protocol": PROTOCOL_VERSION, "model": str(cfg.name), "variant": str(cfg.variant),
            "checkpoint": checkpoint, "step": step, "task": parts.task, "instruction": instruction,
            "cameras": list(self.cameras), "image_size": [int(cfg.image_size), int(cfg.image_size)],
            "state_dim": self.state_dim, "action_dim": int(cfg.action_dim), "force_dim": 6,
            "force_history_len": self.tau, "force_latest_len": self.tau_latest,
            "action_horizon": int(cfg.action_horizon), "execution_horizon": probe.horizon,
            "control_hz": self.control_hz, "sensor_hz": self.sensor_hz,
            "cycle_length": int(self.runtime.cycle_length), "mode": self.runtime.mode,
            "n_max": int(self.runtime.n_max) if self.runtime.mode == "adaptive" else None,
            "static_n": int(self.runtime.static_n) if self.runtime.mode == "static" else None,
            "ensemble": self.runtime.ensemble, "has_variance_head": bool(cfg.has_variance_head),
            "on_unsafe": self.runtime.on_unsafe,
            "hold_action": hold_action_doc if self.runtime.on_unsafe == "hold" else None,
            "max_input_z": float(self.runtime.max_input_z),
            "normalization": parts.norm_stats.to_json() if hasattr(parts.norm_stats, "to_json") else None,
            "action_limits": None if action_limits is None else [np.asarray(x, np.float32) for x in action_limits],
            "max_message_bytes": self.max_message_bytes, "max_force_rows": MAX_FORCE_ROWS,
            "message_types": list(MESSAGE_TYPES), "stream_modes": list(STREAM_MODES),
        }
        self._probe = probe

    def make_policy(self, prompt: str | None):
        """A fresh one-world policy for a session (no reload, no recompile after :meth:`warmup`)."""
        return self.parts.make(self.runtime, instruction=prompt or self.instruction, action_limits=self.action_limits,
                               hold_action=self.hold_action)

    def blank_raw_obs(self) -> dict:
        """A one-world raw observation of zeros (compiles every entry point in :meth:`warmup`)."""
        s = int(self.parts.model_cfg.image_size)
        return {"images": {c: np.zeros((1, s, s, 3), np.uint8) for c in self.cameras},
                "state": np.zeros((1, self.state_dim), np.float32), "force": np.zeros((1, 1, 6), np.float32),
                "force_count": np.ones((1,), np.int32)}

    def warmup(self) -> float:
        """Compile the streaming and openpi entry points for one world; returns the seconds it took."""
        import jax

        t0 = time.perf_counter()
        self._probe.warmup(self.blank_raw_obs())
        session = Session(self)
        session.infer(self.blank_openpi_obs())
        session.infer(self.blank_openpi_obs())
        jax.block_until_ready(0)
        return time.perf_counter() - t0

    def blank_openpi_obs(self) -> dict:
        s = int(self.parts.model_cfg.image_size)
        return {"images": {c: np.zeros((s, s, 3), np.uint8) for c in self.cameras},
                "state": np.zeros((self.state_dim,), np.float32),
                "force_history": np.zeros((self.tau, 6), np.float32),
                "force_latest": np.zeros((self.tau_latest, 6), np.float32)}

    # -------------------------------------------------------------- websocket plumbing
    def process_request(self, connection, request):
        """HTTP stage: ``/healthz``, and the API key check before the websocket handshake."""
        if request.path == "/healthz":
            return connection.respond(http.HTTPStatus.OK, "OK\n")
        if self.api_key is not None:
            got = request.headers.get("Authorization")
            if got != f"Api-Key {self.api_key}":
                return connection.respond(http.HTTPStatus.UNAUTHORIZED,
                                          "Authorization: expected the header 'Api-Key <key>' with the server's "
                                          "--api-key\n")
        return None

    async def handler(self, ws) -> None:
        """One connection: metadata, then messages until the client goes away (its session ends with it)."""
        import websockets

        from favla.policy.runtime import UnsafeActionError

        self.sessions += 1
        self.active += 1
        session = Session(self)
        session.number = self.sessions
        loop = asyncio.get_running_loop()
        out: asyncio.Queue = asyncio.Queue()
        sender = asyncio.create_task(self._sender(ws, out))
        session.attach(loop, out)
        try:
            await ws.send(wire.packb(self.metadata))
            async for msg in ws:
                received = time.perf_counter()
                if isinstance(msg, str):
                    await out.put("message: expected a binary msgpack frame, got a text frame")
                    continue
                try:
                    data = wire.unpackb(msg)
                    reply = await asyncio.to_thread(session.handle, data, received)
                except (InputError, UnsafeActionError, wire.WireError) as e:
                    reply = str(e)
                except Exception as e:  # noqa: BLE001  (one session's failure must not take the server down)
                    log.exception("session %d: internal error", session.number)
                    reply = f"internal error: {type(e).__name__}: {e}"
                if reply is not None:
                    await out.put(reply)
                session.release()
        except websockets.exceptions.ConnectionClosed:
            pass
        finally:
            await asyncio.to_thread(session.close)
            sender.cancel()
            self.active -= 1

    async def _sender(self, ws, out: asyncio.Queue) -> None:
        import websockets

        try:
            while True:
                item = await out.get()
                await ws.send(item if isinstance(item, str) else wire.packb(item))
        except websockets.exceptions.ConnectionClosed:
            pass


class Session:
    """The state of one connection: its mode, its policy or real-time executor, its openpi noise counter."""

    def __init__(self, server: PolicyServer):
        self.server = server
        self.policy = None
        self.prompt: str | None = None
        self.mode: str | None = None
        self.executor = None
        self.requests = 0
        self.seed = server.runtime.seed
        self._loop = None
        self._out = None
        self.dropped_actions = 0
        self.number = 0
        self._hold = False  # real-time actions wait until the reset reply is queued
        self._pending: list = []

    def attach(self, loop, out: asyncio.Queue) -> None:
        self._loop, self._out = loop, out

    # -------------------------------------------------------------- dispatch
    def handle(self, msg: Any, received: float | None = None) -> dict | str | None:
        """One decoded client message → the reply (None: none). Raises ``InputError`` naming the bad field."""
        received = time.perf_counter() if received is None else received
        if not isinstance(msg, dict):
            raise InputError(f"message: expected a map (an observation, or {{'type': ...}}), got {type(msg).__name__}")
        kind = msg.get("type")
        if kind is None:
            return self.infer(msg, received)
        if kind not in MESSAGE_TYPES:
            raise InputError(f"type: expected one of {list(MESSAGE_TYPES)} (or no 'type': an openpi-style "
                             f"observation), got {kind!r}")
        if kind == "reset":
            return self.reset(msg)
        if kind == "step":
            if self.mode != "sync":
                raise InputError(f"type: 'step' needs a synchronous session (current: {self.mode}); send "
                                 f"{{'type': 'reset', 'mode': 'sync', 'obs': ...}} first")
            _check_keys(msg, ("type", "obs"), ("obs",), where="message")
            return self.step(msg["obs"], received)
        if kind == "obs":
            if self.mode != "realtime":
                raise InputError(f"type: 'obs' needs a real-time session (current: {self.mode}); send "
                                 f"{{'type': 'reset', 'mode': 'realtime', 'obs': ...}} first")
            _check_keys(msg, ("type", "obs"), ("obs",), where="message")
            self.executor.push(self.stream_obs(msg["obs"], images_required=False))
            return None
        if self.mode != "realtime":
            raise InputError(f"type: 'stop' ends a real-time session; this session is {self.mode}")
        return self._stop_realtime()

    # -------------------------------------------------------------- observations
    def stream_obs(self, obs: Any, *, images_required: bool) -> dict:
        """A streaming message's observation (one robot) → the runtime's raw obs batch of one world."""
        s = self.server
        _check_keys(obs, ("images", "state", "force"), ("state", "force"))
        state = _array(obs, "state", (s.state_dim,), "float")
        force = _array(obs, "force", (None, 6), "float")
        if force.shape[0] > MAX_FORCE_ROWS:
            raise InputError(f"obs['force']: expected at most {MAX_FORCE_ROWS} samples per message (the samples "
                             f"since the previous one), got {force.shape[0]}")
        images = _images(obs, s.cameras, images_required)
        return {"images": {c: img[None] for c, img in images.items()},
                "state": np.asarray(state, np.float32)[None], "force": np.asarray(force, np.float32)[None],
                "force_count": np.array([force.shape[0]], np.int32)}

    # -------------------------------------------------------------- openpi-compatible
    def infer(self, msg: dict, received: float | None = None) -> dict:
        """One openpi-style observation → the whole chunk (one prefill + one AE call)."""
        import jax

        from favla.policy.loading import jax_obs
        from favla.types import validate_observation

        received = time.perf_counter() if received is None else received
        s = self.server
        _check_keys(msg, ("images", "state", "force_history", "force_latest", "prompt"),
                    ("images", "state", "force_history", "force_latest"))
        t0 = time.perf_counter()
        images = _images(msg, s.cameras, True)
        state = _array(msg, "state", (s.state_dim,), "float")
        hist = _array(msg, "force_history", (s.tau, 6), "float")
        lat = _array(msg, "force_latest", (s.tau_latest, 6), "float")
        prompt = _prompt(msg)
        if self.policy is None:
            self.policy = s.make_policy(None)
        builder = self.policy.builder.builder
        obs = builder.build(images={c: img[None] for c, img in images.items()}, state=state[None].astype(np.float32),
                            force_history=hist[None].astype(np.float32), force_latest=lat[None].astype(np.float32),
                            instruction=prompt or s.instruction)
        obs = jax_obs(obs)
        if self.policy._validate is not None:
            validate_observation(obs, **self.policy._validate)
        rng = jax.random.fold_in(jax.random.PRNGKey(self.seed), self.requests)
        self.requests += 1
        seen = len(self.policy.safety_events)
        out = self.policy.predict_chunk(obs, rng)
        if not np.all(np.isfinite(out["actions"])):
            raise InputError("actions: the policy produced non-finite actions for this observation; none were sent")
        total = time.perf_counter() - t0
        return {"actions": out["actions"][0], "nu": float(out["nu"][0]), "n": int(out["n"][0]),
                "safety_events": _events(self.policy.safety_events[seen:]),
                "server_timing": {"infer_ms": total * 1e3, "prefill_ms": out["prefill_s"] * 1e3,
                                  "ae_ms": out["ae_s"] * 1e3, "queue_ms": (t0 - received) * 1e3}}

    # -------------------------------------------------------------- streaming
    def reset(self, msg: dict) -> dict:
        s = self.server
        _check_keys(msg, ("type", "mode", "obs", "seed", "prompt", "lookahead_ticks", "deadline_s"),
                    ("obs",), where="message")
        mode = msg.get("mode", "sync")
        if mode not in STREAM_MODES:
            raise InputError(f"mode: expected one of {list(STREAM_MODES)}, got {mode!r}")
        seed = msg.get("seed", 0)
        if not isinstance(seed, int) or isinstance(seed, bool) or not 0 <= seed < 2**31:
            raise InputError(f"seed: expected an integer in [0, 2**31), got {seed!r}")
        prompt = _prompt(msg)
        raw = self.stream_obs(msg["obs"], images_required=True)
        self._stop_realtime()
        if self.policy is None or prompt != self.prompt:
            self.policy, self.prompt = s.make_policy(prompt), prompt
        self.mode = mode
        if mode == "sync":
            self.policy.reset(raw, episode_seed=seed)
            self._first_obs = raw
            return {"type": "reset", "mode": mode, "t": 0, "needs_images": True}
        from favla.policy.executor import RealtimeExecutor

        look = msg.get("lookahead_ticks", 1)
        deadline = msg.get("deadline_s")
        if deadline is not None and not (isinstance(deadline, (int, float)) and deadline > 0):
            raise InputError(f"deadline_s: expected seconds > 0 (or none: one control tick), got {deadline!r}")
        try:
            self.executor = RealtimeExecutor(self.policy, self._emit, control_hz=s.control_hz,
                                             lookahead_ticks=look, deadline_s=deadline, on_error=self._failed)
        except ValueError as e:
            self.mode = None
            raise InputError(str(e)) from None
        self.dropped_actions = 0
        self._hold = True
        first = self.executor.start(raw, episode_seed=seed)
        self._emit(first)
        return {"type": "reset", "mode": mode, "t": 0, "needs_images": False}

    def step(self, obs: Any, received: float) -> dict:
        p = self.policy
        raw = self.stream_obs(obs, images_required=p.needs_images)
        t0 = time.perf_counter()
        seen = len(p.safety_events)
        action = p.step(raw)
        if not np.all(np.isfinite(action)):
            raise InputError(f"action: the policy produced a non-finite action at step {p.t - 1}; none was sent")
        rec = p.records[-1]
        k = (p.t - 1) - rec.start_step
        return {"type": "action", "action": action[0], "t": p.t - 1, "needs_images": p.needs_images,
                "safety_events": _events(p.safety_events[seen:]),
                "timing": {"prefill_ms": rec.prefill_wall_s * 1e3 if k == 0 else 0.0,
                           "ae_ms": float(rec.step_wall_s[k]) * 1e3, "obs_ms": float(rec.obs_wall_s[k]) * 1e3,
                           "queue_ms": (t0 - received) * 1e3, "total_ms": (time.perf_counter() - t0) * 1e3,
                           "nu": float(rec.nu[0]), "n": int(rec.n[0]), "cycle": int(rec.cycle),
                           "ae_call": bool(rec.call_mask[0, k])}}

    # -------------------------------------------------------------- real time
    def _emit(self, item: dict) -> None:
        """From the executor's thread: queue one action for the client without ever waiting on it."""
        item = {"type": "action", **item}
        if self._loop is None:
            return
        self._loop.call_soon_threadsafe(self._enqueue, item)

    def release(self) -> None:
        """On the event loop, after a reply was queued: send the real-time actions held back behind it."""
        self._hold = False
        pending, self._pending = self._pending, []
        for item in pending:
            self._enqueue(item)

    def _enqueue(self, item) -> None:
        if self._hold:
            self._pending.append(item)
            return
        q = self._out
        # a stalled client: keep the newest actions only (the executor's clock never waits on the socket)
        while q.qsize() >= OUT_QUEUE:
            q.get_nowait()
            self.dropped_actions += 1
        q.put_nowait(item)

    def _failed(self, err: BaseException) -> None:
        """The executor stopped on an error: tell the client (the session then needs a new reset)."""
        log.error("session %d: real-time executor stopped: %s: %s", self.number, type(err).__name__, err)
        if self._loop is not None:
            self._loop.call_soon_threadsafe(self._enqueue, f"executor: stopped on {type(err).__name__}: {err}; "
                                                           f"send a new reset")

    def _stop_realtime(self) -> dict | None:
        ex, self.executor = self.executor, None
        if ex is None:
            return None
        stats = ex.stop()
        self.mode = None
        return {"type": "stats", **stats, "dropped_actions": self.dropped_actions,
                "safety_events": len(self.policy.safety_events)}

    def close(self) -> None:
        self._stop_realtime()


# ---------------------------------------------------------------------------------------------------- running it
class ServerThread:
    """Runs a :class:`PolicyServer` on an asyncio loop in a daemon thread (tests, benchmarks, notebooks).

    ``with ServerThread(server, port=0) as st: PolicyClient("127.0.0.1", st.port)``: port 0 picks a free port.
    """

    def __init__(self, server: PolicyServer, host: str = "127.0.0.1", port: int = 0):
        self.server, self.host, self.port = server, host, port
        self._ready = threading.Event()
        self._thread = threading.Thread(target=lambda: asyncio.run(self._main()), name="favla-serve", daemon=True)
        self.error: BaseException | None = None

    async def _main(self) -> None:
        try:
            self._loop = asyncio.get_running_loop()
            self._done = self._loop.create_future()
            async with serve(self.server, self.host, self.port) as srv:
                self.port = srv.sockets[0].getsockname()[1]
                self._ready.set()
                await self._done
        except BaseException as e:  # noqa: BLE001  (surfaced by __enter__)
            self.error = e
            self._ready.set()

    def __enter__(self) -> "ServerThread":
        self._thread.start()
        self._ready.wait(60)
        if self.error is not None:
            raise self.error
        return self

    def close(self) -> None:
        if self._thread.is_alive():
            self._loop.call_soon_threadsafe(lambda: self._done.done() or self._done.set_result(None))
            self._thread.join(30)

    def __exit__(self, *exc) -> None:
        self.close()


def serve(server: PolicyServer, host: str, port: int):
    """The websockets server of ``server`` (an async context manager), compression off as openpi's."""
    from websockets.asyncio.server import serve as ws_serve

    return ws_serve(server.handler, host, port, compression=None, max_size=server.max_message_bytes,
                    process_request=server.process_request, ping_interval=20, ping_timeout=20)


def load_server(checkpoint: str, *, step: int | None = None, runtime: RuntimeConfig, prompt: str | None = None,
                action_limits: str | tuple = "sim", api_key: str | None = None,
                max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES) -> PolicyServer:
    """A :class:`PolicyServer` for a checkpoint directory (``action_limits``: ``"sim"`` = the simulated robot's
    limits the demonstrations were recorded with, ``None`` = no clipping, or an explicit ``(low, high)``).

    Under ``runtime.on_unsafe="hold"`` a checkpoint of a sim task holds what the evaluator holds
    (``favla.evaluate.sim_hold_action``: no motion, the gripper width it reads now; its pose actions are deltas);
    any other checkpoint repeats its last safe action."""
    from favla.policy.loading import load_policy_parts
    from favla.training.checkpoint import read_config

    parts = load_policy_parts(checkpoint, step=step)
    if action_limits == "sim":
        from sim_tasks import robot

        action_limits = (robot.ACTION_LOW.copy(), robot.ACTION_HIGH.copy())
    from sim_tasks.tasks import TASK_NAMES, get_spec

    instruction = prompt
    if instruction is None:
        instruction = get_spec(parts.task).instruction if parts.task in TASK_NAMES else "do the task"
    step_read, _ = read_config(checkpoint, step)
    hold, hold_doc = None, "the last safe action"
    if parts.task in TASK_NAMES:
        from favla.evaluate import sim_hold_action

        hold, hold_doc = sim_hold_action, "no motion (zero delta pose), the gripper width the state reads"
    return PolicyServer(parts, runtime, action_limits=action_limits, instruction=instruction, api_key=api_key,
                        max_message_bytes=max_message_bytes, checkpoint=str(checkpoint), step=int(step_read),
                        hold_action=hold, hold_action_doc=hold_doc)


def build_parser() -> argparse.ArgumentParser:
    from sim_tasks.core import positive_int

    p = argparse.ArgumentParser(prog="python -m favla.serve", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog=__doc__.split("\n\n", 1)[1])
    p.add_argument("--checkpoint", required=True, help="checkpoint directory written by favla.train")
    p.add_argument("--step", type=int, default=None, help="checkpoint step (default: latest)")
    p.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1: this machine only)")
    p.add_argument("--port", type=int, default=8000)
    g = p.add_mutually_exclusive_group()
    g.add_argument("--n-max", type=positive_int, default=None,
                   help="force-adaptive: N_max AE calls per visual cycle (default: min(4, cycle) with a variance head)")
    g.add_argument("--static-n", type=positive_int, default=None, help="static: n AE calls per visual cycle")
    p.add_argument("--cycle-length", type=positive_int, default=None, help="control ticks per visual cycle "
                   "(default: min(8, H/2))")
    p.add_argument("--ensemble", default=DEFAULT_ENSEMBLE, choices=list(ENSEMBLE_MODES))
    p.add_argument("--seed", type=int, default=0, help="base seed of the per-cycle noise")
    p.add_argument("--prompt", default=None, help="default instruction (default: the checkpoint's sim task's)")
    p.add_argument("--no-clip", action="store_true", help="do not clip actions to the simulated robot's limits")
    p.add_argument("--on-unsafe", default="raise", choices=list(ON_UNSAFE),
                   help="a step whose action would be unsafe (an input beyond RuntimeConfig.max_input_z training "
                        "std, a non-finite chunk or action): raise (default: an error reply, no action) or hold "
                        "(the hold action, with the step's safety_events in the reply)")
    p.add_argument("--api-key", default=None, help="require 'Authorization: Api-Key KEY' from clients")
    p.add_argument("--max-message-mb", type=float, default=DEFAULT_MAX_MESSAGE_BYTES / 2**20,
                   help="refuse larger messages (default: 16)")
    return p


def runtime_from_args(args: argparse.Namespace, model_cfg: Any) -> RuntimeConfig:
    cycle = args.cycle_length or default_cycle_length(int(model_cfg.action_horizon))
    if args.static_n is not None or not model_cfg.has_variance_head:
        n = args.static_n or 1
        return RuntimeConfig(mode="static", static_n=n, n_max=max(1, min(n, cycle)), cycle_length=cycle,
                             ensemble=args.ensemble, seed=args.seed, on_unsafe=args.on_unsafe)
    return RuntimeConfig(mode="adaptive", n_max=args.n_max or min(4, cycle), cycle_length=cycle,
                         ensemble=args.ensemble, seed=args.seed, on_unsafe=args.on_unsafe)


def main(argv: Sequence[str] | None = None) -> None:
    from favla.cache import enable_compilation_cache

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    args = build_parser().parse_args(argv)
    enable_compilation_cache()
    from favla.policy.loading import peek_model_config
    from favla.training.checkpoint import CheckpointError

    try:
        mcfg = peek_model_config(args.checkpoint, step=args.step)
    except CheckpointError as e:
        raise SystemExit(f"serve: --checkpoint {e}") from None
    if args.n_max is not None and not mcfg.has_variance_head:
        raise SystemExit(f"serve: --n-max {args.n_max}: {mcfg.name} has no variance head; use --static-n N")
    try:
        runtime = runtime_from_args(args, mcfg)
        runtime.horizon(int(mcfg.action_horizon))
    except ValueError as e:
        raise SystemExit(f"serve: {e}") from None
    if not (0 < args.max_message_mb < 2048 and math.isfinite(args.max_message_mb)):
        raise SystemExit(f"serve: --max-message-mb {args.max_message_mb}: expected a size in (0, 2048) MiB")
    server = load_server(args.checkpoint, step=args.step, runtime=runtime, prompt=args.prompt,
                         action_limits=None if args.no_clip else "sim", api_key=args.api_key,
                         max_message_bytes=int(args.max_message_mb * 2**20))
    log.info("warming up (compiles once per process; cached under FAVLA_CACHE_DIR)")
    log.info("warm in %.1f s", server.warmup())
    md = server.metadata
    log.info("serving %s (%s, %s) on ws://%s:%d: %s, cycle %d ticks at %.0f Hz, cameras %s, on unsafe: %s",
             md["model"], md["checkpoint"], runtime.label(), args.host, args.port, md["mode"], md["cycle_length"],
             md["control_hz"], md["cameras"], md["on_unsafe"])

    async def run() -> None:
        async with serve(server, args.host, args.port):
            await asyncio.get_running_loop().create_future()

    try:
        asyncio.run(run())
    except KeyboardInterrupt:
        pass


if __name__ == "__main__":
    main()
