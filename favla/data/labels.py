"""Force-variance supervision labels (paper, "Force Variance Head"), computed once and stored next to the data.

For frame ``t`` of an episode with future force window ``f_{t:t+W-1}`` (W = action chunk size, 32 frames):

    nu_t      = sum_j w_j Var(f^{(j)}_{t:t+W-1})        (population variance per axis j = fx, fy, fz, tx, ty, tz)
    nubar_t   = alpha * nu_t + (1 - alpha) * nubar_{t-1},   nubar_0 = nu_0      (causal EMA over time)
    nutilde_t = tanh(sqrt(nubar_t) / sigma)  in [0, 1)

Window content: by default (``sensor_rate=True``) ALL 200 Hz samples received during frames ``t .. t+W-1`` (about
213 samples for W = 32), i.e. the exact stream the robot sees, which resolves contact vibration that the 30 Hz
per-frame latest value aliases away. ``sensor_rate=False`` uses the per-frame latest sample instead (W values).
Near the episode end the window is truncated to the frames that exist; windows with fewer than 2 samples have
variance 0.

Defaults (``LabelConfig``) and why:

- ``window=32``: the paper's chunk size.
- ``weights=(1, 1, 1, 1, 1, 1)``: the paper gives no weights; forces (N) dominate torques (N·m, ~20x smaller at a
  5 cm lever) which matches the intent that contact force volatility drives the scheduler.
- ``alpha=0.2``: EMA time constant ~1/alpha = 5 frames (0.17 s), removing frame-to-frame noise while lagging far
  less than the 32-frame (1.07 s) window it smooths.
- ``sigma=2.0`` (N): a 2 N force standard deviation over the window maps to tanh(1) = 0.76; sensor noise in free
  space (~0.05 N/axis) gives ~0.04, i.e. ~0. ``pick_sigma`` calibrates sigma on a dataset instead (the
  ``percentile``-th percentile of sqrt(nubar) maps to ``target``); ``sigma=None`` in the config does this
  automatically and stores the chosen value with the labels.

Storage: ``labels_<hash>.parquet`` in the dataset's cache folder (``LeRobotDataset.derived_dir``, keyed by its
fingerprint; never inside the dataset), columns episode_index, frame_index, raw_variance, ema_variance,
variance_target, the config and sigma in the file metadata, written atomically. ``<hash>`` covers the label config
and the dataset fingerprint, so changing either recomputes. If the cache folder is not writable the labels are
computed and used without being kept.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import pathlib
import tempfile
from typing import TYPE_CHECKING, Sequence

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from jaxtyping import Bool, Float, Int

from favla.data import force as force_lib

if TYPE_CHECKING:
    from favla.data.lerobot import LeRobotDataset


@dataclasses.dataclass(frozen=True)
class LabelConfig:
    """Settings of the force-variance labels (see the module docstring for the defaults' rationale)."""

    window: int = 32
    weights: tuple[float, ...] = (1.0, 1.0, 1.0, 1.0, 1.0, 1.0)
    alpha: float = 0.2
    sigma: float | None = 2.0  # None: calibrate on the dataset with pick_sigma(percentile, target)
    sensor_rate: bool = True
    percentile: float = 90.0
    target: float = float(np.tanh(1.0))

    def __post_init__(self):
        if self.window < 1:
            raise ValueError(f"LabelConfig.window must be >= 1, got {self.window}")
        if len(self.weights) != 6 or any(w < 0 for w in self.weights):
            raise ValueError(f"LabelConfig.weights must be 6 non-negative values, got {self.weights}")
        if not 0.0 < self.alpha <= 1.0:
            raise ValueError(f"LabelConfig.alpha must be in (0, 1], got {self.alpha}")
        if self.sigma is not None and self.sigma <= 0:
            raise ValueError(f"LabelConfig.sigma must be > 0 or None, got {self.sigma}")
        if not 0.0 < self.target < 1.0:
            raise ValueError(f"LabelConfig.target must be in (0, 1), got {self.target}")


def _as_windows(force: np.ndarray, count: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    force = np.asarray(force, np.float32)
    if force.ndim == 2:  # a per-frame sequence [T, 6]: one sample per frame
        force = force[:, None, :]
    if force.ndim != 3 or force.shape[-1] != 6:
        raise ValueError(f"force: expected shape [T, 6] or [T, K, 6], got {list(force.shape)}")
    if count is None:
        count = np.full(force.shape[0], force.shape[1], np.int64)
    count = np.asarray(count, np.int64)
    if count.shape != (force.shape[0],) or np.any(count < 0) or np.any(count > force.shape[1]):
        raise ValueError(f"count: expected shape [{force.shape[0]}] with values in 0..{force.shape[1]}")
    return force, count


def raw_variance(
    force: Float[np.ndarray, "T ..."],
    count: Int[np.ndarray, " T"] | None = None,
    *,
    window: int = 32,
    weights: Sequence[float] = (1.0,) * 6,
    sensor_rate: bool = True,
) -> Float[np.ndarray, " T"]:
    """``nu_t = sum_j w_j Var(f_{t:t+W-1}^{(j)})`` for every frame (population variance, truncated at the end)."""
    force, count = _as_windows(force, count)
    T = force.shape[0]
    if sensor_rate:
        samples, ends = force_lib.flatten_samples(force, count)
        starts = ends - count
    else:
        samples = force_lib.per_frame_latest(force, count)
        starts, ends = np.arange(T), np.arange(1, T + 1)
    lo = starts  # first sample of frame t
    hi = ends[np.minimum(np.arange(T) + window - 1, T - 1)]  # one past the last sample of frame t+W-1
    x = samples.astype(np.float64)
    x = x - (x.mean(0) if len(x) else 0.0)  # centring keeps the cumulative-sum variance well conditioned
    c1 = np.concatenate([np.zeros((1, 6)), np.cumsum(x, 0)])
    c2 = np.concatenate([np.zeros((1, 6)), np.cumsum(x * x, 0)])
    n = (hi - lo).astype(np.float64)[:, None]
    safe = np.maximum(n, 1.0)
    mean = (c1[hi] - c1[lo]) / safe
    var = np.maximum((c2[hi] - c2[lo]) / safe - mean**2, 0.0)
    var = np.where(n >= 2, var, 0.0)
    return (var @ np.asarray(weights, np.float64)).astype(np.float32)


def ema(x: Float[np.ndarray, " T"], alpha: float) -> Float[np.ndarray, " T"]:
    """Causal exponential moving average ``y_t = alpha x_t + (1 - alpha) y_{t-1}``, ``y_0 = x_0``."""
    y = np.empty(len(x), np.float64)
    acc = 0.0
    for t, v in enumerate(np.asarray(x, np.float64)):
        acc = v if t == 0 else alpha * v + (1.0 - alpha) * acc
        y[t] = acc
    return y.astype(np.float32)


def force_variance_labels(
    force: Float[np.ndarray, "T ..."],
    count: Int[np.ndarray, " T"] | None = None,
    *,
    window: int = 32,
    weights: Sequence[float] = (1.0,) * 6,
    alpha: float = 0.2,
    sigma: float = 2.0,
    sensor_rate: bool = True,
) -> Float[np.ndarray, " T"]:
    """Normalized force-variance labels ``nutilde_t`` in [0, 1) for one episode.

    ``force`` is the dataset's per-frame windows ``[T, K, 6]`` with valid-row ``count`` ``[T]`` (or a per-frame
    sequence ``[T, 6]``); see the module docstring for the formula and the window convention.
    """
    nu = raw_variance(force, count, window=window, weights=weights, sensor_rate=sensor_rate)
    return np.tanh(np.sqrt(ema(nu, alpha)) / sigma).astype(np.float32)


def pick_sigma(ema_variance: Float[np.ndarray, " N"], *, percentile: float = 90.0, target: float = float(np.tanh(1.0))) -> float:
    """sigma such that the ``percentile``-th percentile of ``sqrt(nubar)`` maps to ``target`` (= atanh scaling)."""
    s = np.sqrt(np.maximum(np.asarray(ema_variance, np.float64), 0.0))
    ref = float(np.percentile(s, percentile)) if s.size else 0.0
    if ref <= 0.0:
        raise ValueError("pick_sigma: the force variance is zero at that percentile; set LabelConfig.sigma explicitly")
    return ref / float(np.arctanh(target))


def future_force_chunk(
    latest: Float[np.ndarray, "T 6"], t: int, horizon: int
) -> tuple[Float[np.ndarray, "H 6"], Bool[np.ndarray, " H"]]:
    """Per-frame force at frames ``t .. t+H-1`` (aligned with the action chunk; TA-VLA's target) and its mask.

    Past the episode end the last frame is repeated and the mask is False (same mask as the action chunk).
    """
    T = latest.shape[0]
    idx = np.arange(t, t + horizon)
    return latest[np.minimum(idx, T - 1)], idx < T


@dataclasses.dataclass(frozen=True)
class Labels:
    """Stored labels of a dataset: per-episode arrays (dataset episode order) and the sigma used."""

    variance_target: list[np.ndarray]
    raw_variance: list[np.ndarray]
    ema_variance: list[np.ndarray]
    sigma: float
    config: LabelConfig
    path: pathlib.Path | None


def _config_hash(cfg: LabelConfig, fingerprint: str) -> str:
    blob = json.dumps({"cfg": dataclasses.asdict(cfg), "data": fingerprint, "v": 1}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:12]


def compute_labels(dataset: "LeRobotDataset", cfg: LabelConfig = LabelConfig()) -> Labels:
    """Compute labels for every episode of ``dataset`` (no storage)."""
    raws, emas = [], []
    for ep in range(dataset.num_episodes):
        ld = dataset.lowdim(ep)
        nu = raw_variance(ld.force, ld.force_count, window=cfg.window, weights=cfg.weights, sensor_rate=cfg.sensor_rate)
        raws.append(nu)
        emas.append(ema(nu, cfg.alpha))
    sigma = cfg.sigma if cfg.sigma is not None else pick_sigma(np.concatenate(emas), percentile=cfg.percentile, target=cfg.target)
    targets = [np.tanh(np.sqrt(e) / sigma).astype(np.float32) for e in emas]
    return Labels(targets, raws, emas, float(sigma), cfg, None)


def _atomic_write_table(table: pa.Table, path: pathlib.Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        pq.write_table(table, tmp)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise


def label_path(dataset: "LeRobotDataset", cfg: LabelConfig) -> pathlib.Path:
    """Where the labels of ``dataset`` under ``cfg`` are stored (its cache folder, outside the dataset)."""
    return dataset.derived_dir / f"labels_{_config_hash(cfg, dataset.fingerprint())}.parquet"


def load_or_compute_labels(dataset: "LeRobotDataset", cfg: LabelConfig = LabelConfig()) -> Labels:
    """Load stored labels for ``(dataset, cfg)``, or compute and store them (atomically)."""
    path = label_path(dataset, cfg)
    if path.is_file():
        try:
            return _read_labels(path, dataset, cfg)
        except (pa.ArrowException, OSError, KeyError, ValueError):
            pass  # unreadable or stale: recompute below
    labels = compute_labels(dataset, cfg)
    lengths = dataset.episode_lengths
    table = pa.table({
        "episode_index": np.repeat([int(e["episode_index"]) for e in dataset.episodes], lengths).astype(np.int64),
        "frame_index": np.concatenate([np.arange(n) for n in lengths]).astype(np.int64),
        "raw_variance": np.concatenate(labels.raw_variance),
        "ema_variance": np.concatenate(labels.ema_variance),
        "variance_target": np.concatenate(labels.variance_target),
    }).replace_schema_metadata({"favla_label_config": json.dumps(dataclasses.asdict(cfg)), "sigma": repr(labels.sigma)})
    try:
        _atomic_write_table(table, path)
    except OSError:
        return labels  # read-only cache: used without being kept
    return dataclasses.replace(labels, path=path)


def _read_labels(path: pathlib.Path, dataset: "LeRobotDataset", cfg: LabelConfig) -> Labels:
    table = pq.read_table(path)
    meta = table.schema.metadata or {}
    if json.loads(meta[b"favla_label_config"]) != json.loads(json.dumps(dataclasses.asdict(cfg))):
        raise ValueError("label config mismatch")
    if table.num_rows != dataset.total_frames:
        raise ValueError("label rows mismatch")
    splits = np.cumsum(dataset.episode_lengths)[:-1]
    col = lambda name: np.split(table.column(name).to_numpy().astype(np.float32), splits)  # noqa: E731
    return Labels(col("variance_target"), col("raw_variance"), col("ema_variance"), float(meta[b"sigma"]), cfg, path)
