"""Fold one device call's outputs into experiments/results/gpu_full.{json,md} (issue 6's summary of the best batch-1
run) and keep the previous summary under ``history``.

    python experiments/gpu/update_gpu_full.py --call-dir DIR \
        --label call3 --command "FAVLA_COMMIT=<hash> bash experiments/gpu/call_step.sh model_train"

Reads ``roofline.json`` (card ceilings), ``bench_model_gpu*.json`` (favla.bench.model records, batch 1, one per
variant, from each bench.model process of the call) and, when present, ``bench_train_gpu.json`` (favla.bench.train records). Floors come from
``favla.bench.flops`` with this card's measured ceilings. The best run is the preset with the lowest n=4 cycle.
"""

from __future__ import annotations

import argparse
import json
import pathlib

from favla.bench import flops
from favla.io import write_text_atomic
from favla.models import config as mcfg

REPO = pathlib.Path(__file__).resolve().parents[2]
OUT = REPO / "experiments" / "results" / "gpu_full.json"
ACTIONS_TOL = 0.05  # max |actions - first variant's| (normalized units, bf16 model) for a run to count
TARGETS = {"prefill_ms": 8.0, "denoise_ms": 4.0, "train_samples_per_s": 50.0}


def _load(path: pathlib.Path):
    return json.loads(path.read_text()) if path.is_file() else None


def _variant(r: dict) -> str:
    """``preset`` or ``preset+suffix attention`` (the latter where it is not XLA's)."""
    att = r.get("suffix_attention", "xla")
    return r.get("compiler_options", "default") + ("" if att == "xla" else f"+{att}")


def _by_variant(recs: list[dict]) -> dict[str, dict]:
    """Batch-1 figures per variant; a variant timed again in a later process gets `` (run 2)`` and so on."""
    out: dict[str, dict] = {}
    for r in recs:
        key, n = _variant(r), 1
        while (key if n == 1 else f"{key} (run {n})") in out:
            n += 1
        out[key if n == 1 else f"{key} (run {n})"] = {
            "prefill_ms": r["prefill"]["median_ms"], "denoise_ms": r["denoise"]["median_ms"],
            "cycle_ms_n4": r["cycles"]["4"]["median_ms"],
            "actions_max_abs_diff_vs_first_variant": r.get("actions_max_abs_diff_vs_first_variant")}
    return out


def build(call_dir: pathlib.Path, label: str, command: str, previous: dict | None,
          train_dirs: tuple[pathlib.Path, ...] = ()) -> dict:
    roof = _load(call_dir / "roofline.json")
    tf, bw = roof["matmul"]["tflops"], roof["copy"]["tb_s"]
    # every bench.model process of the call (bench_model_gpu*.json), each with its own actions reference
    recs = [r for f in sorted(call_dir.glob("bench_model_gpu*.json")) for r in _load(f) if r["batch_size"] == 1]
    # a variant whose actions drift from the first variant's (bf16 rounding aside) cannot be the best run
    ok = [r for r in recs if r.get("actions_max_abs_diff_vs_first_variant", 0.0) <= ACTIONS_TOL]
    best = min(ok, key=lambda r: r["cycles"]["4"]["median_ms"])
    cfg = mcfg.get_model_config(best["config"], dtype=best["dtype"], param_dtype=best["dtype"])
    rep = flops.report(cfg, [1], tf, bw)["paths"]["1"]
    out = {
        "card": roof["device"], "commit": best["commit"], "date": best["date"], "command": command,
        "call": label, "params_layout": best.get("params_layout"), "compiler_options": best.get("compiler_options"),
        "suffix_attention": best.get("suffix_attention", "xla"),
        "matmul_tflops": tf, "hbm_tb_s": bw,
        "prefill_ms": best["prefill"]["median_ms"], "denoise_ms": best["denoise"]["median_ms"],
        "cycle_ms_n4": best["cycles"]["4"]["median_ms"],
        "cycle_ms": {k: v["median_ms"] for k, v in best["cycles"].items()},
        "floors_ms_this_card": {"prefill_b1": rep["prefill"]["floor_ms"], "denoise_b1": rep["denoise"]["floor_ms"],
                                **{f"cycle_n{n}_b1": rep[f"cycle_n{n}"]["floor_ms"] for n in (1, 4, 8)}},
        "presets_b1": _by_variant(recs),
        "targets": TARGETS,
    }
    # every bench.train file of the call and of --train-dirs (calls of the same session at the same commit)
    train = [r for d in (call_dir, *train_dirs) for f in sorted(d.glob("bench_train_gpu*.json")) for r in _load(f)]
    if train:
        top = max(train, key=lambda r: r["samples_per_s"])
        out["train_samples_per_s"] = top["samples_per_s"]
        out["train_best"] = {k: top.get(k) for k in ("config", "batch_size", "remat", "frozen_in_compute_dtype",
                                                     "model_overrides", "step_ms_median", "device_peak_bytes",
                                                     "commit")}
        out["train_runs"] = [{k: r.get(k) for k in ("batch_size", "remat", "frozen_in_compute_dtype",
                                                   "model_overrides", "samples_per_s", "step_ms_median",
                                                   "device_peak_bytes", "commit")}
                             for r in train]
    elif previous and "train_samples_per_s" in previous:
        out["train_samples_per_s"] = previous["train_samples_per_s"]
        out["train_note"] = f"not measured in {label}; from {previous.get('call', 'an earlier call')}: " + \
            previous.get("train_note", "")
    if previous:
        hist = previous.pop("history", {})
        hist[previous.get("call", "call2")] = previous
        out["history"] = hist
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--call-dir", type=pathlib.Path, required=True)
    ap.add_argument("--label", required=True)
    ap.add_argument("--command", required=True)
    ap.add_argument("--train-dirs", type=pathlib.Path, nargs="*", default=(),
                    help="more call directories whose bench_train_gpu*.json records count")
    a = ap.parse_args()
    summary = build(a.call_dir, a.label, a.command, _load(OUT), tuple(a.train_dirs))
    write_text_atomic(OUT, json.dumps(summary, indent=1) + "\n")
    keys = ("card", "commit", "compiler_options", "prefill_ms", "denoise_ms", "cycle_ms_n4", "train_samples_per_s",
            "matmul_tflops", "hbm_tb_s")
    print(json.dumps({k: summary.get(k) for k in keys}, indent=1))
    print("floors:", summary["floors_ms_this_card"])


if __name__ == "__main__":
    main()
