"""Report writers: atomic JSON, markdown tables, and matplotlib plots (success with 95% CI, peak-force bars)."""

from __future__ import annotations

import json
import math
import os
import pathlib
from typing import Any, Sequence

import numpy as np
from favla.io import write_text_atomic  # noqa: F401  (re-exported: callers import it from here)


def _to_jsonable(x: Any) -> Any:
    if isinstance(x, dict):
        return {str(k): _to_jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_to_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return _to_jsonable(x.tolist())
    if isinstance(x, (np.floating, float)):
        v = float(x)
        return None if math.isnan(v) or math.isinf(v) else v
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, np.bool_):
        return bool(x)
    return x


def write_json(path: str | os.PathLike, obj: Any) -> pathlib.Path:
    """Atomic JSON write (NaN/Inf become null so the file is strict JSON)."""
    return write_text_atomic(path, json.dumps(_to_jsonable(obj), indent=2, allow_nan=False) + "\n")


def markdown_table(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    """A GitHub markdown table; floats are printed as given (format them before)."""
    lines = ["| " + " | ".join(str(h) for h in header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    for r in rows:
        lines.append("| " + " | ".join(str(c) for c in r) + " |")
    return "\n".join(lines) + "\n"


def fmt_rate(s: dict) -> str:
    """``80.0% [49.0, 94.3]`` from a summary dict (success rate with its 95% Wilson interval)."""
    lo, hi = s["success_ci95"]
    return f"{100 * s['success_rate']:.1f}% [{100 * lo:.1f}, {100 * hi:.1f}]"


def fmt_force(s: dict) -> str:
    """``7.7 ± 1.2`` (mean ± std of the per-trial peak contact force, N)."""
    return f"{s['peak_force_mean']:.1f} ± {s['peak_force_std']:.1f}"


def settings_table(results: dict[str, dict]) -> str:
    """Markdown table of per-setting summaries (``results[label] = summarize_setting(...)``)."""
    header = ["setting", "success [95% CI]", "peak force N (mean ± std)", "safety stops", "AE calls / cycle",
              "policy s / episode", "failures"]
    rows = []
    for label, s in results.items():
        fails = ", ".join(f"{k}: {v}" for k, v in s["failure_reasons"].items()) or "-"
        if s.get("policy_unsafe_steps"):  # the runtime held instead of executing an unsafe action
            fails += f"; policy held {s['policy_unsafe_steps']} unsafe steps"
        rows.append([
            label, f"{fmt_rate(s)} ({s['successes']}/{s['trials']})", fmt_force(s),
            f"{100 * s['safety_stop_rate']:.1f}%", f"{s['ae_calls_per_cycle_mean']:.2f}",
            f"{s['policy_s_per_episode_mean']:.3f}", fails,
        ])
    return markdown_table(header, rows)


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_success(results: dict[str, dict], path: str | os.PathLike, title: str = "Success rate") -> pathlib.Path:
    """Bar chart of success rate per setting with 95% Wilson intervals as error bars."""
    plt = _plt()
    labels = list(results)
    rate = np.array([results[k]["success_rate"] for k in labels]) * 100
    lo = np.array([results[k]["success_ci95"][0] for k in labels]) * 100
    hi = np.array([results[k]["success_ci95"][1] for k in labels]) * 100
    fig, ax = plt.subplots(figsize=(max(4.0, 1.2 * len(labels) + 1), 3.2))
    colors = ["tab:orange" if "adaptive" in k else "tab:blue" for k in labels]
    # error bars are lengths: never negative, whatever rounding the interval's bounds carry
    yerr = [np.maximum(rate - lo, 0.0), np.maximum(hi - rate, 0.0)]
    ax.bar(range(len(labels)), rate, yerr=yerr, capsize=4, color=colors)
    ax.set_xticks(range(len(labels)), labels, rotation=20, ha="right", fontsize=8)
    ax.set_ylabel("success rate (%)")
    ax.set_ylim(0, 105)
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    return _save(fig, path)


def plot_peak_force(results: dict[str, dict], path: str | os.PathLike, title: str = "Average peak contact force"
                    ) -> pathlib.Path:
    """Bar chart of the mean peak contact force per setting (error bar: std over trials)."""
    plt = _plt()
    labels = list(results)
    mean = np.array([results[k]["peak_force_mean"] for k in labels], float)
    std = np.array([results[k]["peak_force_std"] for k in labels], float)
    fig, ax = plt.subplots(figsize=(max(4.0, 1.2 * len(labels) + 1), 3.2))
    ax.bar(range(len(labels)), mean, yerr=np.nan_to_num(std), capsize=4, color="tab:red")
    ax.set_xticks(range(len(labels)), labels, rotation=20, ha="right", fontsize=8)
    ax.set_ylabel("peak contact force (N)")
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    return _save(fig, path)


def plot_grouped(
    values: dict[str, dict[str, float]], path: str | os.PathLike, *, ylabel: str, title: str,
    errors: dict[str, dict[str, tuple[float, float]]] | None = None,
) -> pathlib.Path:
    """Grouped bars: ``values[group][series]`` (e.g. group = task, series = method); optional (low, high) errors."""
    plt = _plt()
    groups = list(values)
    series = list(dict.fromkeys(s for g in groups for s in values[g]))
    width = 0.8 / max(1, len(series))
    # The legend sits right of the axes: inside, it covered the tallest bars' error caps.
    fig, ax = plt.subplots(figsize=(max(5.0, 1.6 * len(groups) + 2) + 1.6, 3.4))
    x = np.arange(len(groups))
    for i, s in enumerate(series):
        v = np.array([values[g].get(s, np.nan) for g in groups], float)
        yerr = None
        if errors is not None:
            lo = np.array([errors[g].get(s, (np.nan, np.nan))[0] for g in groups], float)
            hi = np.array([errors[g].get(s, (np.nan, np.nan))[1] for g in groups], float)
            yerr = [np.nan_to_num(v - lo), np.nan_to_num(hi - v)]
        ax.bar(x + (i - (len(series) - 1) / 2) * width, v, width, yerr=yerr, capsize=3, label=s)
    ax.set_xticks(x, groups)
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=7, loc="center left", bbox_to_anchor=(1.01, 0.5), frameon=False)
    fig.tight_layout()
    return _save(fig, path)


def plot_n_max_sweep(n_max: Sequence[int], results: Sequence[dict], path: str | os.PathLike, *,
                     reference: dict | None = None, reference_label: str = "static n=1",
                     title: str = "Force-adaptive inference over N_max") -> pathlib.Path:
    """Success rate (95% Wilson band) and mean AE calls per cycle against N_max, one point per adaptive setting;
    ``reference`` (a static setting) is drawn as a horizontal line with its own band."""
    plt = _plt()
    x = np.asarray(n_max, float)
    rate = np.array([r["success_rate"] for r in results]) * 100
    lo, hi = (np.array([r["success_ci95"][i] for r in results]) * 100 for i in (0, 1))
    fig, ax = plt.subplots(figsize=(5.0, 3.2))
    ax.errorbar(x, rate, yerr=[rate - lo, hi - rate], marker="o", capsize=4, color="tab:orange",
                label="adaptive: success")
    if reference is not None:
        r0 = 100 * reference["success_rate"]
        ax.axhline(r0, color="tab:blue", lw=1, label=f"{reference_label}: success")
        ax.axhspan(*(100 * np.asarray(reference["success_ci95"])), color="tab:blue", alpha=0.12)
    ax.set_xlabel("N_max")
    ax.set_xticks(x)
    ax.set_ylabel("success rate (%)")
    ax.set_ylim(0, 105)
    calls = ax.twinx()
    calls.plot(x, [r["ae_calls_per_cycle_mean"] for r in results], "s--", color="tab:olive",
               label="adaptive: AE calls / cycle")
    calls.plot(x, x, ":", color="0.6", lw=1, label="N_max (static n = N_max's calls)")
    calls.set_ylabel("AE calls per cycle")
    calls.set_ylim(0, max(x) + 0.5)
    handles = ax.get_legend_handles_labels()[0] + calls.get_legend_handles_labels()[0]
    ax.legend(handles, [h.get_label() for h in handles], fontsize=7, loc="upper left")
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    return _save(fig, path)


def plot_frequency_trace(
    trace: dict[str, np.ndarray], path: str | os.PathLike, title: str = "Adaptive frequency (one episode)"
) -> pathlib.Path:
    """Three stacked panels: (a) raw force, (b) future force variance from the recorded force, (c) predicted
    frequency ratio n_t (and ν̃_t). ``trace`` keys: ``time`` [T], ``force`` [T, 6] (per-frame latest sample),
    ``future_variance`` [T], ``n`` [T], ``nu`` [T], optional ``ae_call`` [T] bool."""
    plt = _plt()
    t = np.asarray(trace["time"])
    fig, axes = plt.subplots(3, 1, figsize=(7, 6), sharex=True)
    f = np.asarray(trace["force"])
    for i, name in enumerate(["fx", "fy", "fz"]):
        axes[0].plot(t, f[:, i], lw=1, label=name)
    axes[0].plot(t, np.linalg.norm(f[:, :3], axis=-1), "k--", lw=0.8, label="|F|")  # dashed: often overlaps fz
    axes[0].set_ylabel("force (N)")
    axes[0].legend(fontsize=7, ncol=4)
    axes[0].set_title("(a) raw force", fontsize=9, loc="left")
    axes[1].plot(t, trace["future_variance"], color="tab:purple", lw=1.2)
    axes[1].set_ylabel("future force var")
    axes[1].set_title("(b) force variance computed from the recorded future force", fontsize=9, loc="left")
    axes[2].step(t, trace["n"], where="post", color="tab:orange", lw=1.5, label="n_t (AE calls / cycle)")
    ax2 = axes[2].twinx()
    ax2.plot(t, trace["nu"], color="tab:gray", lw=1, ls="--", label="ν̃_t")
    ax2.set_ylim(-0.05, 1.05)
    ax2.set_ylabel("ν̃", fontsize=8)
    if "ae_call" in trace:
        calls = np.asarray(trace["ae_call"], bool)
        axes[2].plot(t[calls], np.zeros(calls.sum()) + 0.25, "|", color="tab:green", ms=6, label="AE call")
    axes[2].set_ylim(0, float(np.max(trace["n"])) + 1 if len(trace["n"]) else 2)
    axes[2].set_ylabel("frequency ratio")
    axes[2].set_xlabel("time (s)")
    axes[2].legend(fontsize=7, loc="upper left")
    axes[2].set_title("(c) predicted frequency ratio", fontsize=9, loc="left")
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return _save(fig, path)


def _save(fig, path) -> pathlib.Path:
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp{path.suffix}")
    fig.savefig(tmp, dpi=120)
    os.replace(tmp, path)
    import matplotlib.pyplot as plt

    plt.close(fig)
    return path
