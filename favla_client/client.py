"""The connection to a FAVLA policy server (``python -m favla.serve``).

Three ways to use one connection (``docs/deploy.md`` has the message formats and the timing model):

- openpi-compatible: ``infer(obs)`` sends one observation and returns ``{"actions": f32[H, action_dim], ...}``,
  the call an openpi-client loop makes (``obs`` holds ``images``, ``state``, ``force_history``, ``force_latest``
  and optionally ``prompt``; :class:`favla_client.ForceWindows` keeps the force windows);
- FAVLA streaming, synchronous: ``reset(obs)`` then ``step(obs)`` once per control tick returns the action to
  execute at that tick (``obs`` holds ``state``, the tick's new F/T samples ``force`` [k, 6] and, when
  ``needs_images``, ``images``);
- FAVLA streaming, real time: ``reset(obs, mode="realtime")``, then ``send_obs(obs)`` whenever new state / force
  (at up to the sensor rate) or images (at the visual rate) are read, and ``recv()`` for the actions the server's
  clock produces; ``stop()`` returns the executor's counters (deadline misses, late actions, AE rate).

Errors come back as text frames and raise :class:`ServerError` (the connection stays usable).
"""

from __future__ import annotations

import inspect
from typing import Any

import numpy as np
import websockets.exceptions
import websockets.sync.client

from favla_client import wire

DEFAULT_MAX_MESSAGE_BYTES = 64 * 2**20
# websockets >= 17 warns unless a directly used connection says so (its future default is a context manager)
_CONNECT_KW = {"legacy": True} if "legacy" in inspect.signature(websockets.sync.client.connect).parameters else {}


class ServerError(RuntimeError):
    """The server refused a message; ``str(err)`` names the field, the value and what was expected."""


class PolicyClient:
    """A websocket connection to a policy server; reads the server's metadata message on connect.

    Args:
        host: host name or address, or a full ``ws://`` URI.
        port: TCP port (ignored when ``host`` is a URI that has one).
        api_key: sent as ``Authorization: Api-Key <key>`` (the header openpi-client sends).
        open_timeout: seconds to wait for the connection and the metadata message.
        max_size: the largest reply accepted, bytes.
    """

    def __init__(self, host: str = "127.0.0.1", port: int | None = 8000, *, api_key: str | None = None,
                 open_timeout: float = 30.0, max_size: int = DEFAULT_MAX_MESSAGE_BYTES):
        uri = host if host.startswith("ws") else f"ws://{host}"
        if port is not None and not host.startswith("ws"):
            uri += f":{port}"
        self.uri = uri
        headers = {"Authorization": f"Api-Key {api_key}"} if api_key else None
        self._ws = websockets.sync.client.connect(uri, compression=None, max_size=max_size,
                                                  open_timeout=open_timeout, additional_headers=headers,
                                                  **_CONNECT_KW)
        self.metadata: dict = self._recv(timeout=open_timeout)
        self.needs_images = True

    # ------------------------------------------------------------------ plumbing
    def _recv(self, timeout: float | None = None) -> Any:
        msg = self._ws.recv(timeout=timeout)
        if isinstance(msg, str):
            raise ServerError(msg)
        return wire.unpackb(msg)

    def _call(self, message: dict) -> dict:
        self._ws.send(wire.packb(message))
        return self._recv()

    # ------------------------------------------------------------------ openpi-compatible
    def infer(self, obs: dict) -> dict:
        """One observation → ``{"actions": f32[H, action_dim], "nu", "n", "server_timing": {...}}``."""
        return self._call(obs)

    # ------------------------------------------------------------------ streaming
    def reset(self, obs: dict, *, mode: str = "sync", seed: int = 0, prompt: str | None = None,
              **options: Any) -> dict:
        """Start an episode on ``obs`` (with images). ``mode``: ``"sync"`` (``step`` per tick) or ``"realtime"``
        (the server's clock ticks; ``options``: ``lookahead_ticks``, ``deadline_s``, ``control_hz``)."""
        msg = {"type": "reset", "mode": mode, "seed": int(seed), "obs": obs, **options}
        if prompt is not None:
            msg["prompt"] = prompt
        out = self._call(msg)
        self.needs_images = bool(out.get("needs_images", True))
        return out

    def step(self, obs: dict) -> dict:
        """Synchronous streaming: ``{"action": f32[action_dim], "t", "needs_images", "timing": {...}}`` for this
        tick. ``obs`` must carry ``images`` when :attr:`needs_images` (the tick starts a visual cycle)."""
        out = self._call({"type": "step", "obs": obs})
        self.needs_images = bool(out.get("needs_images", False))
        return out

    def send_obs(self, obs: dict) -> None:
        """Real-time streaming: hand the server the newest state / force samples (and images, when read)."""
        self._ws.send(wire.packb({"type": "obs", "obs": obs}))

    def recv(self, timeout: float | None = None) -> dict | None:
        """Real-time streaming: the next message from the server (``{"type": "action", ...}``), or None after
        ``timeout`` seconds."""
        try:
            return self._recv(timeout=timeout)
        except TimeoutError:
            return None

    def stop(self, timeout: float = 10.0) -> dict:
        """End a real-time session; returns its counters (``{"type": "stats", ...}``), skipping queued actions."""
        self._ws.send(wire.packb({"type": "stop"}))
        while True:
            msg = self._recv(timeout=timeout)
            if msg.get("type") == "stats":
                return msg

    def close(self) -> None:
        try:
            self._ws.close()
        except websockets.exceptions.WebSocketException:
            pass

    def __enter__(self) -> "PolicyClient":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def sim_obs_to_wire(obs: dict, world: int = 0, *, images: bool = True) -> dict:
    """One world of a ``sim_tasks`` observation batch as a streaming request's ``obs`` (the F/T samples of the
    tick cut to their count). A helper for driving the server from the simulator as if it were the robot."""
    k = int(np.asarray(obs["force_count"])[world])
    out = {"state": np.asarray(obs["state"][world]), "force": np.asarray(obs["force"][world, :k])}
    if images and "images" in obs:
        out["images"] = {cam: np.asarray(img[world]) for cam, img in obs["images"].items()}
    return out
