"""Turn the device calls' JSON (call1.json from experiments/gpu/call1.py, train.json from train_harness.py) into
experiments/results/gpu_full.{json,md}: measured vs floor per path, card, commit, date, command.

    python experiments/gpu/report.py --call1 DIR/call1.json --train DIR/train.json [--commit abc123] [--date ...]
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import subprocess

TARGETS = {"prefill": 8.0, "denoise": 4.0}
TRAIN_TARGET = 50.0
CALL_CMD = ("PYTHONUNBUFFERED=1 XLA_PYTHON_CLIENT_MEM_FRACTION=.95 JOBSET=short BUDGET_S=215 "
            "python experiments/gpu/call1.py; python -m experiments.gpu.train_harness --runs 8:1")


def _commit() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    except OSError:
        return "unknown"


def build(call1: dict, train: dict | None, commit: str, date: str, cmd: str = CALL_CMD) -> tuple[dict, str]:
    roof = call1["roofline"]
    tf, bw = roof["matmul"]["tflops"], roof["copy"]["tb_s"]
    floors = call1["floors"]["paths"]
    tim = call1.get("timings", {})
    cyc = call1.get("cycles", {})
    best = call1.get("best", {})
    card = call1.get("device", roof.get("device"))
    lines = [
        f"# favla_full speed on one GPU — {card}",
        "",
        f"- card: **{card}** (jax {roof.get('jax')}); commit `{commit}`; date {date}",
        f"- command: `{cmd}`",
        f"- ceilings measured on this card (`python -m favla.bench.roofline`): bf16 matmul 8192^3 "
        f"**{tf:.0f} TFLOP/s** (median), device copy **{bw:.2f} TB/s** (read+write, median)",
        "- floors: `favla.bench.flops` FLOPs / matmul rate and min bytes / bandwidth; the larger is the floor.",
        "- bf16 compute, bf16-stored params for inference (f32 params for training, as the trainer stores them), random "
        "weights, LoRA on (favla_full's default ranks). Median of 20 timed calls after 3 warm-ups, "
        "`block_until_ready`.",
        "",
        "## Inference",
        "",
        "| path | batch | unchanged model ms | best variant | best ms | floor ms (bound) | best / floor | target |",
        "|---|---|---|---|---|---|---|---|",
    ]
    out: dict = {"card": card, "commit": commit, "date": date, "matmul_tflops": tf, "hbm_tb_s": bw,
                 "best_variants": best, "command": cmd}
    for path in ("prefill", "denoise"):
        for b in (1, 8):
            f = floors[str(b)][path]
            base = tim.get(f"base/{path}/{b}", {}).get("median_ms")
            cands = {k.split("/")[0]: v["median_ms"] for k, v in tim.items()
                     if k.endswith(f"/{path}/{b}") and not k.startswith("base_f32")}
            bn = min(cands, key=cands.get) if cands else None
            bm = cands.get(bn) if bn else None
            tgt = TARGETS[path] if b == 1 else None
            ratio = f"{bm / f['floor_ms']:.2f}" if bm else "-"
            lines.append(
                f"| {path} | {b} | {base:.2f} | {bn} | {bm:.2f} | {f['floor_ms']:.2f} ({f['bound']}) | {ratio} | "
                f"{'<= %.0f ms: %s' % (tgt, 'met' if bm and bm <= tgt else 'missed') if tgt else ''} |"
                if base and bm else f"| {path} | {b} | - | - | - | {f['floor_ms']:.2f} | - | |")
            out.setdefault("inference", {})[f"{path}_b{b}"] = {"unchanged_ms": base, "best_ms": bm, "best_variant": bn,
                                                                 "floor_ms": f["floor_ms"], "bound": f["bound"]}
    # The committed code path (model.prepare_inference_params) is the `full_unroll` variant (no cuDNN attention).
    out["committed_variant"] = "full_unroll"
    out["committed_denoise_ms"] = tim.get("full_unroll/denoise/1", {}).get("median_ms")
    out["committed_denoise_ms_b8"] = tim.get("full_unroll/denoise/8", {}).get("median_ms")
    out["committed_prefill_ms"] = None  # not timed without cuDNN in the short call: between best and unchanged
    out["prefill_ms"] = out["inference"]["prefill_b1"]["best_ms"]
    out["denoise_ms"] = out["inference"]["denoise_b1"]["best_ms"]
    lines += ["", "## Fast–slow cycle (one prefill + n denoise calls)", "",
              "`sync`: every re-plan's actions are copied to the host before the next call (a control loop); "
              "`async`: calls queued, one sync at the end.", "",
              "| variant | batch | n | sync ms | async ms | floor ms | sync / floor |", "|---|---|---|---|---|---|---|"]
    for label in ("base", "best"):
        for b in (1, 8):
            for n in (1, 4, 8):
                s = cyc.get(f"{label}/{b}/n{n}/sync")
                a = cyc.get(f"{label}/{b}/n{n}/async")
                if not s:
                    continue
                fl = floors[str(b)][f"cycle_n{n}"]["floor_ms"]
                lines.append(f"| {label} | {b} | {n} | {s['median_ms']:.2f} | {a['median_ms']:.2f} | {fl:.2f} | "
                             f"{s['median_ms'] / fl:.2f} |")
                out.setdefault("cycles", {})[f"{label}_b{b}_n{n}"] = {"sync_ms": s["median_ms"],
                                                                       "async_ms": a["median_ms"], "floor_ms": fl}
    # The best variant's cycle was not timed as one loop (the call ran out of time): estimate it as the sum of the
    # measured parts (the unchanged model's measured cycles equal the sum of its parts within 1%: see the table).
    est = {}
    for b in (1, 8):
        pm = min((v["median_ms"] for k, v in tim.items() if k.endswith(f"/prefill/{b}") and not k.startswith("base_f32")),
                 default=None)
        dm = min((v["median_ms"] for k, v in tim.items() if k.endswith(f"/denoise/{b}") and not k.startswith("base_f32")),
                 default=None)
        if pm and dm:
            for n in (1, 4, 8):
                fl = floors[str(b)][f"cycle_n{n}"]["floor_ms"]
                est[f"b{b}_n{n}"] = {"ms": pm + n * dm, "floor_ms": fl}
                lines.append(f"| best parts, summed (estimate) | {b} | {n} | {pm + n * dm:.2f} | - | {fl:.2f} | "
                             f"{(pm + n * dm) / fl:.2f} |")
    out["cycle_estimates_best_parts"] = est
    c4 = cyc.get("best/1/n4/sync")
    out["cycle_ms_n4"] = c4["median_ms"] if c4 else (est["b1_n4"]["ms"] if "b1_n4" in est else None)
    out["cycle_ms_n4_note"] = ("measured" if c4 else "estimate: best prefill + 4 x best denoise (measured parts); "
                               "unchanged model measured: %.2f ms" % cyc["base/1/n4/sync"]["median_ms"])
    f32 = {k: v["median_ms"] for k, v in tim.items() if k.startswith("base_f32params")}
    if f32:
        lines += ["", "float32-STORED params with bf16 compute (a policy that keeps the training checkpoint's f32 "
                  "params): " + ", ".join(f"{k}: {v:.2f} ms" for k, v in sorted(f32.items()))]
        out["f32_params_ms"] = f32
    lines += ["", "All variants (ms, rel. error vs unchanged model):", ""]
    lines += [f"- `{k}`: {v['median_ms']:.3f} (min {v['min_ms']:.3f}), err {v.get('rel_err_vs_base')}"
              for k, v in sorted(tim.items())]
    if train:
        lines += ["", "## LoRA training step (own harness: grads w.r.t. trainable leaves only, AdamW, donated state)",
                  "", "| batch | remat | ms/step | samples/s | TFLOP/step | achieved TFLOP/s | floor ms | step / floor "
                  "| peak GiB |", "|---|---|---|---|---|---|---|---|---|"]
        best_sps = None
        for spec, r in train.get("runs", {}).items():
            if not isinstance(r, dict) or "median_ms" not in r:
                lines.append(f"| {spec} | | failed or skipped: {str(r)[:120]} | | | | | | |")
                continue
            fl = r["flops"] / (tf * 1e12) * 1e3
            pk = (r.get("peak_bytes") or 0) / 2**30
            lines.append(f"| {r['batch']} | {r['remat']} | {r['median_ms']:.1f} | {r['samples_per_s']:.1f} | "
                         f"{r['flops'] / 1e12:.1f} | {r['achieved_tflops']:.0f} | {fl:.1f} | {r['median_ms'] / fl:.2f} | "
                         f"{pk:.1f} |")
            out.setdefault("train", {})[spec] = {k: r[k] for k in ("batch", "remat", "median_ms", "samples_per_s",
                                                                   "achieved_tflops", "peak_bytes")}
            if r["batch"] == 8 and (best_sps is None or r["samples_per_s"] > best_sps):
                best_sps = r["samples_per_s"]
        out["train_samples_per_s"] = best_sps
        lines.append(f"\nTarget >= {TRAIN_TARGET:.0f} samples/s: "
                     f"{'met' if best_sps and best_sps >= TRAIN_TARGET else 'missed'} (batch 8: {best_sps}).")
    out["peak_gib_inference_process"] = call1.get("peak_gib_after_inference")
    extra = os.path.join(os.path.dirname(__file__), "summary.md")
    if os.path.exists(extra):  # hand-written analysis of the profiles (changes, targets, gaps)
        lines.append(open(extra).read())
    return out, "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--call1", required=True)
    ap.add_argument("--train", default=None)
    ap.add_argument("--commit", default=None)
    ap.add_argument("--date", default=None)
    ap.add_argument("--out-dir", default="experiments/results")
    args = ap.parse_args()
    call1 = json.load(open(args.call1))
    train = json.load(open(args.train)) if args.train and os.path.exists(args.train) else None
    date = args.date or datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    out, md = build(call1, train, args.commit or _commit(), date)
    os.makedirs(args.out_dir, exist_ok=True)
    for name, text in (("gpu_full.json", json.dumps(out, indent=1, default=str)), ("gpu_full.md", md)):
        tmp = os.path.join(args.out_dir, name + ".tmp")
        with open(tmp, "w") as f:
            f.write(text)
        os.replace(tmp, os.path.join(args.out_dir, name))
    print(md)


if __name__ == "__main__":
    main()
