"""Multi-rate force helpers shared by labels, transforms and the loader.

A dataset frame ``t`` carries ``force[t, :count[t]]``: the sensor-rate (200 Hz) F/T samples that arrived since the
previous frame, oldest first (zero padded at the end). Two derived views are used everywhere:

- ``per_frame_latest(force, count)`` ``[T, 6]``: the newest valid sample at each frame (the frame-rate signal, used
  for ``force_history`` and ``future_force``). A frame with no new sample repeats the previous frame's value; frames
  before the first sample are zero.
- ``flatten_samples(force, count)`` -> ``(samples [N, 6], ends [T])``: the continuous sensor-rate stream with
  ``samples[:ends[t]]`` = everything received up to and including frame ``t`` (used for ``force_latest`` and labels).
"""

from __future__ import annotations

import numpy as np
from jaxtyping import Float, Int


def per_frame_latest(force: Float[np.ndarray, "T k 6"], count: Int[np.ndarray, " T"]) -> Float[np.ndarray, "T 6"]:
    """Newest valid sample per frame (carried forward over frames without samples; zeros before the first one)."""
    T = force.shape[0]
    out = np.zeros((T, force.shape[-1]), np.float32)
    have = count > 0
    idx = np.where(have, np.arange(T), -1)
    idx = np.maximum.accumulate(idx) if T else idx  # index of the last frame with a sample, -1 if none yet
    rows = force[np.arange(T), np.maximum(count - 1, 0)]
    valid = idx >= 0
    out[valid] = rows[idx[valid]]
    return out


def flatten_samples(
    force: Float[np.ndarray, "T k 6"], count: Int[np.ndarray, " T"]
) -> tuple[Float[np.ndarray, "N 6"], Int[np.ndarray, " T"]]:
    """The sensor-rate stream of all valid samples, and the cumulative sample count at the end of each frame."""
    k = force.shape[1]
    valid = np.arange(k)[None, :] < count[:, None]
    return force[valid].astype(np.float32), np.cumsum(count).astype(np.int64)


def history_window(latest: Float[np.ndarray, "T 6"], t: int, tau: int) -> Float[np.ndarray, "tau 6"]:
    """Frames ``t-tau+1 .. t`` of the per-frame signal, padded at the episode start by repeating frame 0."""
    idx = np.maximum(np.arange(t - tau + 1, t + 1), 0)
    return latest[idx]


def latest_window(samples: Float[np.ndarray, "N 6"], end: int, n: int) -> Float[np.ndarray, "n 6"]:
    """The last ``n`` sensor-rate samples received before ``end`` (padded by repeating sample 0; zeros if none)."""
    if end <= 0 or samples.shape[0] == 0:
        return np.zeros((n, samples.shape[-1]), np.float32)
    idx = np.maximum(np.arange(end - n, end), 0)
    return samples[idx]
