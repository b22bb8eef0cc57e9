"""Normalization statistics for state, actions and force; JSON storage; (un)normalize for numpy and jax.

``NormStats.keys`` holds ``"state"`` [7], ``"actions"`` [7] and ``"force"`` [6] ``KeyStats`` (mean, std, q01, q99,
count). Force statistics are over every valid sensor-rate sample (the same samples ``force_latest`` and
``force_history`` are built from). Two modes, a field of the stats so training and inference agree:

- ``"zscore"`` (default, pi0): ``(x - mean) / max(std, min_std)``.
- ``"quantile"``: ``2 (x - q01) / max(q99 - q01, min_std) - 1`` (q01..q99 -> [-1, 1]).

``min_std`` (default 1e-4, in the data's units: 0.1 mm, 0.006 deg, 0.1 mN) keeps constant dimensions (e.g. an
unused rotation axis) from dividing by ~0. The gripper width is an ordinary dimension here (z-scored like the
others): for a binary open/closed gripper that maps the two widths to roughly +-1. Arrays wider than the stats
(a model's zero-padded action dims, e.g. 7 -> 32) are normalized on the first ``D`` dims and the rest passes
through unchanged, so padding stays zero.

Default file location: ``favla.data.lerobot.derived_dir(fingerprint)/norm_stats.json`` (``default_path``), a
cache folder keyed by the dataset's fingerprint, never inside the dataset; writes are atomic. A dataset without F/T
data (``LeRobotDataset.has_force`` False) gets identity force stats (mean 0, std 1): its force inputs are zeros.
"""

from __future__ import annotations

import dataclasses
import json
import os
import pathlib
from typing import TYPE_CHECKING, Any

import jax
import jax.numpy as jnp
import numpy as np

from favla.data import force as force_lib
from favla.io import write_text_atomic

if TYPE_CHECKING:
    from favla.data.lerobot import LeRobotDataset

STATS_FILENAME = "norm_stats.json"
MODES = ("zscore", "quantile")


@dataclasses.dataclass(frozen=True)
class KeyStats:
    """Per-dimension statistics of one key."""

    mean: np.ndarray
    std: np.ndarray
    q01: np.ndarray
    q99: np.ndarray
    count: int = 0

    @staticmethod
    def from_samples(x: np.ndarray) -> "KeyStats":
        x = np.asarray(x, np.float64).reshape(-1, np.shape(x)[-1])
        if x.shape[0] == 0:
            raise ValueError("KeyStats.from_samples: no samples")
        q01, q99 = np.quantile(x, [0.01, 0.99], axis=0)
        return KeyStats(x.mean(0).astype(np.float32), x.std(0).astype(np.float32), q01.astype(np.float32),
                        q99.astype(np.float32), int(x.shape[0]))

    def to_json(self) -> dict:
        return {"mean": self.mean.tolist(), "std": self.std.tolist(), "q01": self.q01.tolist(),
                "q99": self.q99.tolist(), "count": self.count}

    @staticmethod
    def from_json(d: dict) -> "KeyStats":
        arrs = {k: np.asarray(d[k], np.float32) for k in ("mean", "std", "q01", "q99")}
        shapes = {a.shape for a in arrs.values()}
        if len(shapes) != 1 or len(next(iter(shapes))) != 1:
            raise ValueError(f"norm stats: mean/std/q01/q99 must be 1-D of equal length, got {shapes}")
        return KeyStats(**arrs, count=int(d.get("count", 0)))  # checked by NormStats, which names the key

    def check(self, key: str = "") -> None:
        """Raise ``ValueError`` naming the field and dims when a statistic is NaN/Inf, a std is negative or
        q01 > q99: such stats turn every normalized input or unnormalized action into NaN or garbage, silently."""
        where = f"norm stats{f' {key!r}' if key else ''}"
        for name in ("mean", "std", "q01", "q99"):
            v = getattr(self, name)
            if not np.all(np.isfinite(v)):
                bad = np.flatnonzero(~np.isfinite(v)).tolist()
                raise ValueError(f"{where}: {name} is not finite at dims {bad} ({v[bad].tolist()}); recompute "
                                 f"them from the data (python -m favla.data.stats)")
        if np.any(self.std < 0):
            raise ValueError(f"{where}: std is negative at dims {np.flatnonzero(self.std < 0).tolist()}")
        if np.any(self.q01 > self.q99):
            raise ValueError(f"{where}: q01 > q99 at dims {np.flatnonzero(self.q01 > self.q99).tolist()}")


@dataclasses.dataclass(frozen=True)
class NormStats:
    """Statistics per key (``state``, ``actions``, ``force``), the normalization mode and the std floor."""

    keys: dict[str, KeyStats]
    mode: str = "zscore"
    min_std: float = 1e-4
    fingerprint: str | None = None  # LeRobotDataset.fingerprint() of the data they were computed from

    def __post_init__(self):
        if self.mode not in MODES:
            raise ValueError(f"NormStats.mode must be one of {MODES}, got {self.mode!r}")
        if not (np.isfinite(self.min_std) and self.min_std > 0):
            raise ValueError(f"NormStats.min_std: expected a finite number > 0, got {self.min_std!r}")
        for key, ks in self.keys.items():
            ks.check(key)

    def __getitem__(self, key: str) -> KeyStats:
        if key not in self.keys:
            raise KeyError(f"norm stats have no key {key!r}; available: {sorted(self.keys)}")
        return self.keys[key]

    def to_json(self) -> dict:
        return {"version": 1, "mode": self.mode, "min_std": self.min_std, "fingerprint": self.fingerprint,
                "keys": {k: v.to_json() for k, v in self.keys.items()}}

    @staticmethod
    def from_json(d: dict) -> "NormStats":
        return NormStats({k: KeyStats.from_json(v) for k, v in d["keys"].items()}, mode=d.get("mode", "zscore"),
                         min_std=float(d.get("min_std", 1e-4)), fingerprint=d.get("fingerprint"))

    # Aliases (the dict is what training stores in checkpoints).
    def to_dict(self) -> dict:
        return self.to_json()

    @staticmethod
    def from_dict(d: dict) -> "NormStats":
        return NormStats.from_json(d)

    def _scale_shift(self, key: str) -> tuple[np.ndarray, np.ndarray]:
        s = self[key]
        if self.mode == "zscore":
            return np.maximum(s.std, self.min_std), s.mean
        half = np.maximum(s.q99 - s.q01, self.min_std) / 2.0
        return half, s.q01 + half  # x_norm = (x - centre) / half


def _xp(x: Any):
    return jnp if isinstance(x, (jax.Array, jax.core.Tracer)) else np


def normalize(x: Any, stats: NormStats, key: str) -> Any:
    """Normalize the last axis of ``x`` (numpy or jax) with ``stats[key]``; extra (padded) dims pass through."""
    scale, shift = stats._scale_shift(key)
    return _apply(x, scale, shift, inverse=False, key=key)


def unnormalize(x: Any, stats: NormStats, key: str) -> Any:
    """Inverse of :func:`normalize`."""
    scale, shift = stats._scale_shift(key)
    return _apply(x, scale, shift, inverse=True, key=key)


def _apply(x: Any, scale: np.ndarray, shift: np.ndarray, *, inverse: bool, key: str) -> Any:
    xp = _xp(x)
    d = scale.shape[0]
    if x.shape[-1] < d:
        raise ValueError(f"{key}: last axis has {x.shape[-1]} dims, norm stats have {d}")
    dtype = x.dtype if xp.issubdtype(x.dtype, xp.floating) else xp.float32
    scale, shift = xp.asarray(scale, dtype), xp.asarray(shift, dtype)
    head = xp.asarray(x[..., :d], dtype)
    head = head * scale + shift if inverse else (head - shift) / scale
    if x.shape[-1] == d:
        return head
    return xp.concatenate([head, xp.asarray(x[..., d:], dtype)], axis=-1)


def compute_norm_stats(dataset: "LeRobotDataset", *, mode: str = "zscore", min_std: float = 1e-4) -> NormStats:
    """Statistics of state, actions (per frame) and force (every valid sensor-rate sample) over ``dataset``."""
    states, actions, forces = [], [], []
    for ep in range(dataset.num_episodes):
        ld = dataset.lowdim(ep)
        states.append(ld.state)
        actions.append(ld.actions)
        forces.append(force_lib.flatten_samples(ld.force, ld.force_count)[0])
    samples = np.concatenate(forces)
    if getattr(dataset, "has_force", True) and len(samples):
        force = KeyStats.from_samples(samples)
    else:  # no F/T data: the force inputs are zeros, identity stats keep them zeros
        z, o = np.zeros(6, np.float32), np.ones(6, np.float32)
        force = KeyStats(z, o, -o, o, 0)
    return NormStats({"state": KeyStats.from_samples(np.concatenate(states)),
                      "actions": KeyStats.from_samples(np.concatenate(actions)),
                      "force": force}, mode=mode, min_std=min_std, fingerprint=dataset.fingerprint())


def default_path(dataset: "LeRobotDataset") -> pathlib.Path:
    """Where ``load_or_compute`` keeps the stats of ``dataset``: its cache folder (``dataset.derived_dir``)."""
    return dataset.derived_dir / STATS_FILENAME


def save(stats: NormStats, path: str | os.PathLike) -> pathlib.Path:
    """Write ``stats`` as JSON atomically (temp file in the same directory, then rename)."""
    return write_text_atomic(path, json.dumps(stats.to_json(), indent=1))


def load(path: str | os.PathLike) -> NormStats:
    """Read stats written by :func:`save`; errors name the file."""
    path = pathlib.Path(path)
    try:
        return NormStats.from_json(json.loads(path.read_text()))
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: norm stats not found (create them with `python -m favla.data.stats`)") from None
    except (KeyError, ValueError, TypeError) as e:
        raise ValueError(f"{path}: invalid norm stats file ({e})") from None


def load_or_compute(dataset: "LeRobotDataset", path: str | os.PathLike | None = None, **kw) -> NormStats:
    """Load stats from ``path`` (default :func:`default_path`, outside the dataset) or compute and save them there.

    Stored stats whose ``fingerprint`` differs from the dataset's (episodes added or rewritten since) are recomputed;
    a file without a fingerprint (hand-made, or from another dataset on purpose) is used as is.
    """
    path = pathlib.Path(path) if path is not None else default_path(dataset)
    if path.is_file():
        stats = load(path)
        if stats.fingerprint is None or stats.fingerprint == dataset.fingerprint():
            return stats
    stats = compute_norm_stats(dataset, **kw)
    try:
        save(stats, path)
    except OSError:
        pass  # read-only cache: the stats still work, they just are not kept
    return stats
