"""Training-step benchmark (not a test): samples/s, step time, memory.

    python -m favla.bench.train --config demo
    python -m favla.bench.train --config gear --model-size tiny --batch-size 8
    python -m favla.bench.train --config gear_paper --batch-size 8 --out experiments/results/bench_train_h100.json
        # full-size FAVLA, LoRA on, bf16 compute on an accelerator (dtype auto): the paper's training setting

What is timed: the jitted train step of ``favla.training.trainer.Trainer`` (the exact function training runs: loss,
backward, clip, AdamW, EMA, donated state) on batches already on the device, ``--steps`` times after ``--warmup``
steps, each followed by ``block_until_ready``; the median (p10/p90) step time and ``batch_size / median`` samples/s
are reported. Compile time (first call) is reported separately, and so is the host data loader's throughput
(``loader_samples_per_s``: decoding PNGs, building observations, normalizing, on the loader's threads), which has to
exceed the step's samples/s for the accelerator to stay busy.

Data: the config's dataset when it exists, else a synthetic dataset in the contract's LeRobot layout at the model's
image size (``favla.data.synthetic``) in a temporary directory; speed does not depend on the content.

Memory: XLA's compiled memory analysis of the step (arguments, outputs, temporaries), the peak bytes in use on an
accelerator (``device.memory_stats()``), and the host process's peak RSS.

The largest batch that fits: ``--batch-size 8 max`` times batch 8, then predicts the largest batch from the
compiled memory of the sizes measured so far (:func:`predict_max_batch`: bytes linear in the batch, the line fitted
through the measured sizes, or the per-sample temporaries of the one size measured) against the device's memory
limit (or ``--memory-limit-gb``, required where the backend reports none, e.g. the CPU), times that batch, and on an
out-of-memory error retries smaller (x0.85) up to ``--max-tries`` times. One device call thus measures both rows the
speed issue asks for, without a list of guesses that each cost a compile.

Results are printed as a table and merged into ``--out`` (JSON list; a record with the same config, size, batch,
dtype, LoRA (SigLIP frozen or not) and device is replaced) plus a Markdown table next to it. Records carry device,
jax version, git commit, date and the host load average (the CPU here is shared, so CPU timings are noisy).
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import os
import pathlib
import resource
import statistics
import tempfile
import time
from typing import Any

from favla.bench import device_memory_stat, git_commit, merge_records, quantile, xla_flags


MAX_BATCH = "max"


def step_bytes(record: dict[str, Any]) -> int | None:
    """Bytes the compiled step needs at once: arguments + temporaries (outputs alias the donated state), or None
    when the record has no memory analysis."""
    mem = record.get("xla_memory_bytes") or {}
    if "argument_size_in_bytes" not in mem or "temp_size_in_bytes" not in mem:
        return None
    return int(mem["argument_size_in_bytes"]) + int(mem["temp_size_in_bytes"])


def predict_max_batch(records: list[dict[str, Any]], limit_bytes: int, *, headroom: float = 0.9,
                      multiple: int = 4) -> int:
    """The largest batch (a multiple of ``multiple``) whose step is predicted to use at most ``headroom *
    limit_bytes``, from the records' compiled step bytes (:func:`step_bytes`) taken as linear in the batch.

    Two or more measured batch sizes: least-squares line through (batch, bytes). One: the arguments are taken as
    fixed and the temporaries as proportional to the batch (an over-estimate of the per-sample cost, since part of
    the temporaries is fixed too, so the prediction errs small). Raises ValueError when no record has a memory
    analysis or the fixed part alone exceeds the budget."""
    analysed = [r for r in records if step_bytes(r) is not None]
    if not analysed:
        raise ValueError("predict_max_batch: no record has xla_memory_bytes (argument and temp sizes)")
    pts = [(r["batch_size"], step_bytes(r)) for r in analysed]
    budget = headroom * limit_bytes
    if len({b for b, _ in pts}) >= 2:
        n = len(pts)
        mb = sum(b for b, _ in pts) / n
        my = sum(y for _, y in pts) / n
        slope = sum((b - mb) * (y - my) for b, y in pts) / sum((b - mb) ** 2 for b, _ in pts)
        fixed = my - slope * mb
    else:
        r = analysed[0]
        mem = r["xla_memory_bytes"]
        fixed = float(mem["argument_size_in_bytes"])
        slope = mem["temp_size_in_bytes"] / r["batch_size"]
    if slope <= 0 or fixed >= budget:
        raise ValueError(f"predict_max_batch: cannot fit: fixed {fixed / 2**30:.2f} GiB, "
                         f"{slope / 2**20:.1f} MiB per sample, budget {budget / 2**30:.2f} GiB")
    b = int((budget - fixed) // slope)
    return max(multiple, b - b % multiple)


def _parse_batch_sizes(vals: list[str] | None) -> tuple[list[int], bool]:
    """``--batch-size`` values: integers, optionally followed by ``max``."""
    sizes, want_max = [], False
    for v in vals or []:
        if v == MAX_BATCH:
            want_max = True
        elif v.isdigit() and int(v) > 0:
            sizes.append(int(v))
        else:
            raise SystemExit(f"--batch-size: expected positive integers and optionally '{MAX_BATCH}', got {v!r}")
    return sizes, want_max


def bench(cfg, *, steps: int, warmup: int, data_dir: str | None = None, profile: bool = False) -> dict[str, Any]:
    import jax
    import numpy as np

    from favla.data.synthetic import make_synthetic_dataset
    from favla.training import state as tstate
    from favla.training.trainer import Trainer, build_configs

    model_cfg, impl_cfg, _ = build_configs(cfg)
    tmp = tempfile.TemporaryDirectory(prefix="favla-bench-train-")
    source = "dataset"
    if data_dir is not None:
        cfg = dataclasses.replace(cfg, data_dir=data_dir)
    if not (cfg.resolved_data_dir / "meta" / "info.json").is_file():
        root = make_synthetic_dataset(pathlib.Path(tmp.name) / "data", num_episodes=2,
                                      lengths=[max(cfg.batch_size, 16)] * 2, image_size=model_cfg.image_size)
        cfg = dataclasses.replace(cfg, data_dir=str(root))
        source = "synthetic"
    cfg = dataclasses.replace(cfg, checkpoint_dir=str(pathlib.Path(tmp.name) / "ckpt"), wandb_mode="disabled",
                              progress_bar=False)
    if cfg.tokenizer_path is None and cfg.init_from is None:
        # a full-size embedding from scratch: byte ids on purpose (the instruction's ids do not change a step's cost)
        from favla.data.tokenizer import BYTE

        cfg = dataclasses.replace(cfg, tokenizer_path=BYTE)

    trainer = Trainer(cfg)
    t0 = time.perf_counter()
    state = trainer.init_state()
    jax.block_until_ready(state)
    init_s = time.perf_counter() - t0

    it = trainer.data.iterator(0)
    n_batches = min(steps + warmup + 1, 8)
    batches = [next(it) for _ in range(n_batches)]
    # Host loader throughput on its own (threads, prefetch): time further batches.
    t0 = time.perf_counter()
    n_load = 8
    for _ in range(n_load):
        jax.block_until_ready(next(it))
    loader_sps = n_load * cfg.batch_size / (time.perf_counter() - t0)
    it.close()

    t0 = time.perf_counter()
    state, m = trainer.step(state, batches[0], 0)
    jax.block_until_ready(m)
    first_s = time.perf_counter() - t0
    mem = None
    try:
        lowered = trainer._jit_step.lower(trainer.abstract_state_with_shardings(),
                                          jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype,
                                                                                      sharding=x.sharding),
                                                       batches[0]), np.float32(0.0))
        ma = lowered.compile().memory_analysis()
        if ma is not None:
            mem = {k: int(getattr(ma, k)) for k in ("argument_size_in_bytes", "output_size_in_bytes",
                                                     "temp_size_in_bytes", "generated_code_size_in_bytes")
                   if hasattr(ma, k)}
    except Exception as e:  # memory analysis is best effort (not every backend implements it)
        mem = {"error": str(e)[:200]}
    times = []
    for i in range(1, warmup + steps + 1):
        t0 = time.perf_counter()
        state, m = trainer.step(state, batches[i % n_batches], i)
        jax.block_until_ready(m)
        if i > warmup:
            times.append(time.perf_counter() - t0)
    loss = float(m["loss"])
    prof = None
    if profile:  # one more step under the profiler: which kernels a training step spends its time in
        from favla.bench.profile import profile_calls

        held = {"state": state}

        def one_step():
            held["state"], mm = trainer.step(held["state"], batches[0], warmup + steps + 1)
            return mm

        try:  # the step's optimized HLO names each kernel's ops and model line; a persistent-cache hit here
            hlo = trainer.compiled_step_text(held["state"], batches[0], warmup + steps + 1)
        except Exception as e:  # noqa: BLE001 -- the kernel summary is still worth having without it
            hlo = None
            print(f"profile: no HLO text for the training step ({type(e).__name__}: {str(e)[:120]})")
        prof = profile_calls(one_step, "train_step", calls=1, top=30, hlo_text=hlo)
        prof["hlo_available"] = hlo is not None
    dev = jax.devices()[0]
    peak_dev = device_memory_stat("peak_bytes_in_use")
    med = statistics.median(times)
    n_params = int(sum(np.prod(x.shape) for x in jax.tree.leaves(state.params)))
    n_train = int(sum(np.prod(x.shape) for x in tstate.split_leaves(state.params, state.trainable)[0]))
    tmp.cleanup()
    return {
        "config": cfg.name,
        "variant": cfg.variant,
        "model_size": cfg.model_size,
        "batch_size": cfg.batch_size,
        "dtype": model_cfg.dtype,
        "lora": model_cfg.lora is not None,
        "freeze_vision": model_cfg.lora is not None and model_cfg.lora.freeze_vision,
        "ema": cfg.ema_decay is not None,
        "augment": cfg.augment,
        "remat": impl_cfg.remat,
        "model_overrides": list(cfg.model_overrides),
        "frozen_in_compute_dtype": cfg.frozen_in_compute_dtype,
        "ordered_reduction": cfg.ordered_reduction,
        "data": source,
        "params": n_params,
        "trainable_params": n_train,
        "steps_timed": len(times),
        "step_ms_median": 1e3 * med,
        "step_ms_p10": 1e3 * quantile(times, 0.1),
        "step_ms_p90": 1e3 * quantile(times, 0.9),
        "samples_per_s": cfg.batch_size / med,
        "loader_samples_per_s": loader_sps,
        "compile_plus_first_step_s": first_s,
        "init_s": init_s,
        "xla_memory_bytes": mem,
        "device_peak_bytes": peak_dev,
        "host_peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "final_loss": loss,
        "device": f"{dev.platform}:{getattr(dev, 'device_kind', '')}",
        "n_devices": len(jax.devices()),
        "jax": jax.__version__,
        "xla_flags": xla_flags(),
        "commit": git_commit(),
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "load_avg_1m": os.getloadavg()[0],
        "cpu_count": os.cpu_count(),
        **({"profile": prof} if prof is not None else {}),
    }


def _key(r: dict[str, Any]) -> tuple:
    # records written before freeze_vision existed froze SigLIP under LoRA
    return (r["config"], r["model_size"], r["batch_size"], r["dtype"], r["lora"],
            r.get("freeze_vision", r["lora"]), r.get("remat"),
            r.get("frozen_in_compute_dtype"), r["device"], r["n_devices"], r.get("xla_flags"),
            tuple(r.get("model_overrides") or ()), bool(r.get("ordered_reduction")))


def markdown(records: list[dict[str, Any]]) -> str:
    head = ("| config | size | batch | dtype | LoRA | remat | frozen in compute dtype | device | params | trainable | "
            "step ms (median) | p10-p90 | samples/s | loader samples/s | compile s | XLA temp MB | peak MB | "
            "host load (1 min) | XLA_FLAGS | model overrides | commit | date |")
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for r in records:
        mem = r.get("xla_memory_bytes") or {}
        temp = mem.get("temp_size_in_bytes")
        peak = r.get("device_peak_bytes")
        peak_mb = peak / 2**20 if peak else r.get("host_peak_rss_mb")
        lines.append(
            f"| {r['config']} | {r['model_size']} | {r['batch_size']} | {r['dtype']} | "
            f"{r['lora']}{', SigLIP frozen' if r['lora'] and r.get('freeze_vision', True) else ''} | {r.get('remat')} | "
            f"{r.get('frozen_in_compute_dtype', '-')} | "
            f"{r['device']} | "
            f"{r['params'] / 1e6:.2f}M | {r['trainable_params'] / 1e6:.2f}M | {r['step_ms_median']:.1f} | "
            f"{r['step_ms_p10']:.1f}-{r['step_ms_p90']:.1f} | {r['samples_per_s']:.1f} | "
            f"{r['loader_samples_per_s']:.0f} | {r['compile_plus_first_step_s']:.1f} | "
            f"{'' if temp is None else f'{temp / 2**20:.0f}'} | {peak_mb:.0f}{'' if peak else ' (host RSS)'} | "
            f"{r['load_avg_1m']:.1f} / {r['cpu_count']} cores | {r.get('xla_flags') or '-'} | "
            f"{' '.join(r.get('model_overrides') or ()) or '-'} | {r['commit']} | "
            f"{r['date']} |"
        )
    return "\n".join(lines) + "\n"


def write(records: list[dict[str, Any]], out: pathlib.Path) -> None:
    merge_records(out, records, _key,
                  lambda merged: "# Training-step benchmark (`python -m favla.bench.train`)\n\n" + markdown(merged),
                  indent=2)


def main(argv: list[str] | None = None) -> list[dict[str, Any]]:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--config", required=True, help="name in the configs registry")
    p.add_argument("--model-size", choices=["full", "small", "tiny"])
    p.add_argument("--batch-size", nargs="+",
                   help=f"one or more batch sizes; '{MAX_BATCH}' after them also times the largest batch predicted "
                        "to fit (see the module docstring)")
    p.add_argument("--memory-limit-gb", type=float,
                   help="device memory (GiB) for the 'max' prediction; default: the device's reported bytes_limit")
    p.add_argument("--max-tries", type=int, default=3, help="'max': attempts, each 0.85x the last on out-of-memory")
    p.add_argument("--dtype", choices=["auto", "float32", "bfloat16"])
    p.add_argument("--lora", choices=["auto", "on", "off"])
    p.add_argument("--model-overrides", nargs="*", default=None)
    p.add_argument("--fsdp-devices", type=int)
    p.add_argument("--augment", choices=["on", "off"])
    p.add_argument("--frozen-in-compute-dtype", choices=["on", "off"],
                   help="store LoRA-frozen weights in the compute dtype (TrainConfig.frozen_in_compute_dtype)")
    p.add_argument("--freeze-vision", choices=["on", "off"],
                   help="with LoRA, freeze SigLIP too (TrainConfig.freeze_vision)")
    p.add_argument("--ordered-reduction", choices=["on", "off"],
                   help="sum the devices' losses and gradients in mesh order (TrainConfig.ordered_reduction)")
    p.add_argument("--data-dir")
    p.add_argument("--steps", type=int, default=10)
    p.add_argument("--warmup", type=int, default=2)
    p.add_argument("--out", type=pathlib.Path, default=None, help="JSON results file to merge into")
    p.add_argument("--profile", action="store_true",
                   help="also record a kernel summary of one training step (favla.bench.profile)")
    a = p.parse_args(argv)

    from favla.cache import enable_compilation_cache

    enable_compilation_cache()
    import configs

    base = configs.get_config(a.config)
    repl: dict[str, Any] = {}
    for field, val in (("model_size", a.model_size), ("dtype", a.dtype), ("lora", a.lora),
                       ("fsdp_devices", a.fsdp_devices)):
        if val is not None:
            repl[field] = val
    if a.model_overrides is not None:
        repl["model_overrides"] = tuple(a.model_overrides)
    if a.augment is not None:
        repl["augment"] = a.augment == "on"
    if a.frozen_in_compute_dtype is not None:
        repl["frozen_in_compute_dtype"] = a.frozen_in_compute_dtype == "on"
    if a.freeze_vision is not None:
        repl["freeze_vision"] = a.freeze_vision == "on"
    if a.ordered_reduction is not None:
        repl["ordered_reduction"] = a.ordered_reduction == "on"
    sizes, want_max = _parse_batch_sizes(a.batch_size)
    if not sizes and not want_max:
        sizes = [base.batch_size]
    limit = None
    if want_max:  # known before any step is compiled, so a missing limit fails at once
        limit = int(a.memory_limit_gb * 2**30) if a.memory_limit_gb else device_memory_stat("bytes_limit")
        if limit is None:
            raise SystemExit("--batch-size max: the device reports no memory limit; pass --memory-limit-gb")
    records: list[dict[str, Any]] = []

    def run(b: int, note: str | None = None) -> bool:
        cfg = dataclasses.replace(base, batch_size=b, **repl)
        try:
            r = bench(cfg, steps=a.steps, warmup=a.warmup, data_dir=a.data_dir, profile=a.profile)
        except Exception as e:  # "the largest batch that fits" is found by trying: report and go on
            if not _is_out_of_memory(e):
                raise
            print(f"batch {b}: out of device memory ({str(e).splitlines()[0][:160]})", flush=True)
            return False
        if note:
            r["batch_search"] = note
        records.append(r)
        print(markdown([r]).splitlines()[-1], flush=True)
        if "profile" in r:
            from favla.bench.profile import gpu_summary_lines

            for line in gpu_summary_lines(r["profile"], "train step", top=10):
                print(line, flush=True)
        if a.out is not None:  # after every batch size: a later OOM or timeout keeps the rows measured so far
            write([r], a.out)
        return True

    for b in sizes:
        run(b)
    if want_max:
        if not records:  # the prediction needs one compiled step to measure
            run(base.batch_size)
        b = predict_max_batch(records, limit)
        measured = {r["batch_size"] for r in records}
        for _ in range(a.max_tries):
            print(f"largest batch predicted to fit {limit / 2**30:.3g} GiB: {b}", flush=True)
            if b in measured or run(b, note=f"max (predicted for {limit / 2**30:.3g} GiB)"):
                break
            b = max(1, int(b * 0.85))
    print(markdown(records))
    if a.out is not None:
        print(f"wrote {a.out} and {a.out.with_suffix('.md')}")
    return records


def _is_out_of_memory(e: BaseException) -> bool:
    msg = str(e)
    return "RESOURCE_EXHAUSTED" in msg or "out of memory" in msg.lower()


if __name__ == "__main__":
    main()
