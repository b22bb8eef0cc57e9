"""Evaluation statistics: Wilson score interval, peak-force summaries, per-setting summaries."""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np


def wilson_interval(successes: int, trials: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """Wilson score interval for a binomial proportion (default 95%). Returns (low, high) in [0, 1].

    center = (p + z²/2n) / (1 + z²/n), half = z·sqrt(p(1-p)/n + z²/4n²) / (1 + z²/n); always
    ``low <= successes / trials <= high``, with ``low == 0`` exactly at 0 successes and ``high == 1`` at ``trials``.
    """
    if trials <= 0:
        raise ValueError(f"wilson_interval: trials must be > 0, got {trials}")
    if not 0 <= successes <= trials:
        raise ValueError(f"wilson_interval: successes must be in [0, {trials}], got {successes}")
    p = successes / trials
    z2 = z * z
    denom = 1.0 + z2 / trials
    center = (p + z2 / (2 * trials)) / denom
    half = z * math.sqrt(p * (1 - p) / trials + z2 / (4 * trials * trials)) / denom
    # At k = 0 (k = n) the lower (upper) bound is exactly 0 (1); in floating point center - half is then off by an
    # ulp either way (1.7e-18 at 0/100), which a plot's error bar (rate - low) turns into a negative length.
    low = 0.0 if successes == 0 else min(p, max(0.0, center - half))
    high = 1.0 if successes == trials else max(p, min(1.0, center + half))
    return low, high


def mcnemar_exact(b: int, c: int) -> float:
    """Two-sided exact McNemar p-value for paired trials: ``b`` pairs where only the first setting succeeded, ``c``
    where only the second did (the pairs that agree carry no information). Under the null each discordant pair is
    a fair coin: p = min(1, 2·P[Binomial(b + c, ½) ≤ min(b, c)])."""
    if b < 0 or c < 0:
        raise ValueError(f"mcnemar_exact: discordant counts must be >= 0, got b={b}, c={c}")
    n, k = b + c, min(b, c)
    if n == 0:
        return 1.0
    tail = sum(math.comb(n, i) for i in range(k + 1)) / 2.0 ** n
    return min(1.0, 2.0 * tail)


def mean_std(x: Sequence[float] | np.ndarray) -> tuple[float, float]:
    """Mean and sample standard deviation (ddof=1; 0 for a single value); NaN for no values."""
    x = np.asarray(x, np.float64).ravel()
    if x.size == 0:
        return float("nan"), float("nan")
    return float(x.mean()), float(x.std(ddof=1)) if x.size > 1 else 0.0


def summarize_setting(
    *,
    success: np.ndarray,
    peak_force: np.ndarray,
    safety_stop: np.ndarray,
    failure_reason: np.ndarray,
    failure_names: Sequence[str],
    ae_calls_per_cycle: np.ndarray,
    policy_s_per_episode: np.ndarray,
    episode_steps: np.ndarray | None = None,
) -> dict:
    """Summary of one evaluation setting over its trials (each array has one entry per trial).

    ``ae_calls_per_cycle``: per trial, the mean number of AE calls per visual cycle;
    ``policy_s_per_episode``: per trial, the policy's compute attributed to that episode (batch wall time / b).
    ``failure_reasons`` counts the unsuccessful trials by name; one that ended without success or failure (reason
    ``"none"``: stopped by a step cap before the task's own time limit) counts as ``"unfinished"``.
    """
    success = np.asarray(success, bool).ravel()
    n = int(success.size)
    if n == 0:
        raise ValueError("summarize_setting: no trials")
    k = int(success.sum())
    lo, hi = wilson_interval(k, n)
    pf = np.asarray(peak_force, np.float64).ravel()
    pf_mean, pf_std = mean_std(pf)
    reasons = np.asarray(failure_reason, int).ravel()
    counts: dict[str, int] = {}
    for r in reasons[~success]:
        name = failure_names[r] if 0 <= r < len(failure_names) else f"reason_{r}"
        if name == "none":  # neither success nor a failure: the episode was cut short (--max-steps)
            name = "unfinished"
        counts[name] = counts.get(name, 0) + 1
    calls_mean, calls_std = mean_std(ae_calls_per_cycle)
    pol_mean, pol_std = mean_std(policy_s_per_episode)
    out = {
        "trials": n,
        "successes": k,
        "success_rate": k / n,
        "success_ci95": [lo, hi],
        "peak_force_mean": pf_mean,
        "peak_force_std": pf_std,
        "peak_force_median": float(np.median(pf)) if pf.size else float("nan"),
        "peak_force_max": float(pf.max()) if pf.size else float("nan"),
        "safety_stop_rate": float(np.asarray(safety_stop, bool).mean()),
        "failure_reasons": dict(sorted(counts.items())),
        "ae_calls_per_cycle_mean": calls_mean,
        "ae_calls_per_cycle_std": calls_std,
        "policy_s_per_episode_mean": pol_mean,
        "policy_s_per_episode_std": pol_std,
    }
    if episode_steps is not None:
        out["episode_steps_mean"] = float(np.mean(episode_steps))
    return out
