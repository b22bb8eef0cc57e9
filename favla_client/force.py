"""Force windows on the robot side, for the openpi-compatible mode (whose requests carry no server-side history).

The model reads two windows of the wrist F/T stream (``favla.data.transforms`` builds them the same way):

- ``force_history`` [tau, 6]: the newest sample of each of the last ``tau`` control ticks, oldest first; at the start
  of an episode the first tick's value is repeated;
- ``force_latest`` [tau_latest, 6]: the last ``tau_latest`` sensor-rate samples across tick boundaries, oldest first;
  padded at the start by repeating the first sample (zeros before any sample arrived).

Both are raw (unnormalized, newtons and newton-metres); the server normalizes them with the checkpoint's stats.
"""

from __future__ import annotations

import numpy as np


class ForceWindows:
    """Keeps the two force windows of one robot; ``push`` once per control tick with the samples of that tick."""

    def __init__(self, history_len: int, latest_len: int, force_dim: int = 6):
        if history_len < 1 or latest_len < 1:
            raise ValueError(f"ForceWindows: expected history_len, latest_len >= 1, got {history_len}, {latest_len}")
        self.history_len, self.latest_len, self.force_dim = int(history_len), int(latest_len), int(force_dim)
        self.reset()

    @classmethod
    def from_metadata(cls, metadata: dict) -> "ForceWindows":
        """Window lengths from the server's metadata message."""
        return cls(int(metadata["force_history_len"]), int(metadata["force_latest_len"]),
                   int(metadata.get("force_dim", 6)))

    def reset(self) -> None:
        """Start a new episode."""
        self._hist = np.zeros((self.history_len, self.force_dim), np.float32)
        self._lat = np.zeros((self.latest_len, self.force_dim), np.float32)
        self._last = np.zeros((self.force_dim,), np.float32)
        self._started = False
        self._has_sample = False

    def push(self, samples: np.ndarray) -> None:
        """Add one control tick's F/T samples (float [k, force_dim], oldest first; k may be 0)."""
        new = np.asarray(samples, np.float32).reshape(-1, self.force_dim)
        if len(new):
            if not self._has_sample:
                self._lat[:] = new[0]
                self._has_sample = True
            self._lat = np.concatenate([self._lat, new])[-self.latest_len:]
            self._last = new[-1].copy()
        if not self._started:
            self._hist[:] = self._last
            self._started = True
        else:
            self._hist = np.concatenate([self._hist[1:], self._last[None]])

    def windows(self) -> dict[str, np.ndarray]:
        """``{"force_history": f32[tau, 6], "force_latest": f32[tau_latest, 6]}`` (copies), the request's keys."""
        return {"force_history": self._hist.copy(), "force_latest": self._lat.copy()}
