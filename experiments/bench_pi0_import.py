"""Host RAM of the pi0 import (``--init-from``): the peak RSS of importing a synthetic checkpoint in openpi's pi0
layout, streamed (``load_pi0_params``, what the trainer runs) against the whole checkpoint in memory (the path the
trainer ran before: ``load_openpi_flat`` + ``import_pi0`` + ``device_put``).

    python -m experiments.bench_pi0_import [--depth 1 2] [--paths streamed in_memory] [--out-dir experiments/results]

The checkpoint: pi0's parameter tree (``pi0_full``: SigLIP So400m/14, Gemma 2B, Gemma 300M) at ``--depth`` of its 18
decoder layers, SigLIP at ``round(1.5 * depth)`` of its 27 and the token embedding at ``depth / 18`` of its 257152
rows, so that each array's share of the checkpoint stays near pi0's (the largest, the VLM's MLP ``gating_einsum``,
~37% in pi0, is printed). float32 (as the model stores it), random values (zstd cannot shrink them), written by orbax
as openpi does (``{"params": ...}``, OCDBT). Depth 1 is 0.72 GiB, depth 2 1.44 GiB. The whole-checkpoint path runs
only at the smallest depth given (it needs ~3.3x the checkpoint).

Each path runs in a fresh Python subprocess, on the CPU backend: the parameters the import places are host memory
here, so they count (on an accelerator they would be device memory). The child imports jax, orbax and the model code
and reads its RSS: the baseline. It then builds the fresh parameters as the trainer does on a CPU (eager
``init_params``; the streamed path then frees the leaves pi0 replaces with ``without_pi0_leaves``), resets its peak
RSS (``/proc/self/clear_refs``), imports, and reports ``VmHWM``: peak = VmHWM - baseline, with the ratio to the
checkpoint's array bytes. Before the reset, glibc's ``malloc_trim`` returns the heap pages of the freed init
temporaries (and, streamed, of the freed fresh leaves) to the OS: without it their fragments, which the import's
large arrays (mmap'd) do not reuse, count as part of the import's peak. The peak of the fresh init itself (before
the reset) is reported apart; it is the trainer's, not the import's. Results: ``<out-dir>/pi0_import_ram.{json,md}``, with the command, commit, machine and date.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import pathlib
import shutil
import subprocess
import sys
import tempfile
import time

REPO = pathlib.Path(__file__).resolve().parent.parent
PATHS = ("streamed", "in_memory")


def model_config(depth: int | str):
    """``pi0_full`` with ``depth`` of its 18 decoder layers (SigLIP and the vocabulary scaled alike), float32; a
    string names a model config instead (``"pi0_small"``: the 131 MiB checkpoint of the test)."""
    from favla.models import config as mcfg

    if isinstance(depth, str) and not depth.isdigit():
        return mcfg.get_model_config(depth, dtype="float32", param_dtype="float32", lora=None)
    depth = int(depth)
    return mcfg.get_model_config(
        "pi0_full", vlm={"depth": depth}, expert={"depth": depth}, vision={"depth": max(1, round(1.5 * depth))},
        vocab_size=round(257152 * depth / 18), dtype="float32", param_dtype="float32", lora=None)


def _status_mb() -> dict[str, float]:
    out = {}
    with open("/proc/self/status") as f:
        for line in f:
            key, _, value = line.partition(":")
            if key in ("VmRSS", "VmHWM"):
                out[key] = int(value.split()[0]) / 1024
    return out


def _trim_heap() -> None:
    """Return the heap pages freed arrays left to the OS (glibc ``malloc_trim``; a no-op elsewhere), so that the
    peak after it counts what the import holds, not the fragments of the init before it."""
    import ctypes

    try:
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):
        pass


def _reset_peak() -> None:
    """VmHWM := VmRSS (Linux >= 4.0)."""
    with open("/proc/self/clear_refs", "w") as f:
        f.write("5")


def build_checkpoint(ckpt: pathlib.Path, depth: int | str) -> dict:
    """Write the synthetic pi0 of :func:`model_config` ``(depth)`` at ``ckpt`` in openpi's layout; its sizes."""
    import jax
    import numpy as np

    from favla.models import model as fmodel
    from favla.training import pi0_import

    src = pi0_import.flatten(jax.device_get(fmodel.init_params(model_config(depth), jax.random.PRNGKey(11))))
    names = pi0_import.to_our_layout(src)
    flat = {k: np.asarray(src[v]) for k, v in names.items()}
    sizes = {k: int(v.nbytes) for k, v in flat.items()}
    pi0_import.save_openpi_flat(ckpt, flat)
    largest = max(sizes, key=sizes.get)
    return {"array_bytes": sum(sizes.values()), "n_arrays": len(sizes), "largest_array": largest,
            "largest_array_bytes": sizes[largest],
            "on_disk_bytes": sum(f.stat().st_size for f in ckpt.rglob("*") if f.is_file())}


def measure_import(ckpt: pathlib.Path, depth: int | str, path: str) -> dict:
    """Build the fresh parameters and import ``ckpt`` by ``path`` (``streamed`` or ``in_memory``) in THIS process,
    reporting RSS figures in MiB relative to the RSS at the call (run it in a fresh process: :func:`run_child`)."""
    import jax
    import numpy as np

    from favla.models import model as fmodel
    from favla.training import pi0_import

    cfg = model_config(depth)
    dev = jax.sharding.SingleDeviceSharding(jax.devices("cpu")[0])
    base = _status_mb()["VmRSS"]
    params = fmodel.init_params(cfg, jax.random.PRNGKey(0))  # the trainer's eager CPU init
    jax.block_until_ready(params)
    init_peak = _status_mb()["VmHWM"] - base
    if path == "streamed":
        params = pi0_import.without_pi0_leaves(params)
    _trim_heap()
    before = _status_mb()["VmRSS"] - base
    _reset_peak()
    t0 = time.perf_counter()
    if path == "streamed":
        params = pi0_import.load_pi0_params(ckpt, params, shardings=dev)
    else:  # the trainer's import before streaming: whole checkpoint, host copy of the fresh tree, then device_put
        new, _ = pi0_import.import_pi0(pi0_import.load_openpi_flat(ckpt), jax.device_get(params))
        params = jax.device_put(new, dev)
        del new
    jax.block_until_ready(params)
    wall = time.perf_counter() - t0
    st = _status_mb()
    n_bytes = int(sum(np.prod(x.shape) * x.dtype.itemsize for x in jax.tree.leaves(params)))
    return {"path": path, "baseline_rss_mb": base, "init_peak_mb": init_peak, "rss_before_import_mb": before,
            "peak_mb": st["VmHWM"] - base, "rss_after_mb": st["VmRSS"] - base, "params_bytes": n_bytes,
            "wall_s": wall}


def run_child(*args: str) -> dict:
    """``python -m experiments.bench_pi0_import --child build CKPT DEPTH`` (write the synthetic checkpoint) or
    ``--child import CKPT DEPTH PATH`` (measure one import) in a fresh process; its JSON result."""
    env = dict(os.environ, JAX_PLATFORMS="cpu", PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    r = subprocess.run([sys.executable, "-m", "experiments.bench_pi0_import", "--child", *args], cwd=REPO, env=env,
                       capture_output=True, text=True)
    if r.returncode != 0:
        raise SystemExit(f"bench_pi0_import: child {args} failed (exit {r.returncode}):\n{r.stderr[-4000:]}")
    return json.loads(r.stdout.strip().splitlines()[-1])


def markdown(rec: dict) -> str:
    m = rec["machine"]
    lines = [
        "# Host RAM of the pi0 import (`python -m experiments.bench_pi0_import`)",
        "",
        f"Command: `{rec['command']}`  ",
        f"Commit: {rec['commit']}; date {rec['date']}; machine: {m['note']} ({m['cpu_model']}, {m['cpus']} cores, "
        f"{m['platform']}).",
        "",
        "Checkpoints: synthetic, openpi's pi0 layout (`pi0_full` at the decoder depth below, SigLIP and vocabulary "
        "scaled alike), float32, random values, written by orbax (OCDBT).",
        "",
        "| depth | SigLIP depth | vocabulary | arrays | GiB of arrays | GiB on disk | largest array | its share |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for depth, ck in rec["checkpoints"].items():
        lines.append(f"| {depth} | {ck['vision_depth']} | {ck['vocab_size']} | {ck['n_arrays']} | "
                     f"{ck['array_bytes'] / 2**30:.3f} | {ck['on_disk_bytes'] / 2**30:.3f} | "
                     f"`{ck['largest_array']}` | {100 * ck['largest_array_bytes'] / ck['array_bytes']:.1f}% |")
    lines += [
        "",
        "Peak = VmHWM during the import minus the interpreter baseline (RSS after importing jax, orbax and the model "
        "code). The imported parameters are host memory on this CPU backend, so 1.0x is the floor. 'RSS before "
        "import' is what the child held when the import started (the fresh leaves it keeps, XLA's runtime), after "
        "`malloc_trim`; 'init peak' is the trainer's eager init of the fresh parameters (before the peak is reset).",
        "",
        "| depth | path | peak (GiB) | peak / checkpoint | RSS after (GiB) | RSS before import (GiB) | init peak (GiB) "
        "| import s |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rec["runs"]:
        lines.append(f"| {r['depth']} | {r['path']} | {r['peak_mb'] / 1024:.3f} | **{r['peak_over_checkpoint']:.2f}x** "
                     f"| {r['rss_after_mb'] / 1024:.3f} | {r['rss_before_import_mb'] / 1024:.3f} | "
                     f"{r['init_peak_mb'] / 1024:.3f} | {r['wall_s']:.1f} |")
    lines += [
        "",
        "Reading the table: the whole-checkpoint path holds the restored checkpoint, a host copy of the fresh "
        "parameters and the converted copy at once, then the placed copy. Streamed, the peak is the placed parameters"
        " plus ~0.2 GiB (XLA's runtime, tensorstore): each array's read costs about twice the array (compressed bytes"
        " + decoded array) but the arrays come largest first, while little is placed yet. On an accelerator (not "
        "measured here) the placed parameters are device memory, so the host holds about one array's read at a time. "
        "On a CPU the trainer's eager init of the fresh parameters ('init peak', unchanged by the import) is now the "
        "larger of the two peaks.",
    ]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> dict | None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--depth", type=int, nargs="+", default=[1, 2],
                   help="decoder layers of the synthetic pi0s (pi0: 18); one checkpoint each")
    p.add_argument("--paths", nargs="+", choices=PATHS, default=list(PATHS))
    p.add_argument("--out-dir", type=pathlib.Path, default=REPO / "experiments" / "results",
                   help="where pi0_import_ram.{json,md} go")
    p.add_argument("--note", default="2-core CPU VM (shared with other jobs)", help="machine description")
    p.add_argument("--child", nargs="+", help=argparse.SUPPRESS)
    a = p.parse_args(argv)
    if any(d < 1 for d in a.depth):
        raise SystemExit(f"--depth: expected integers >= 1 (decoder layers; pi0 has 18), got {a.depth}")
    if a.child:
        kind, ckpt, depth = a.child[0], pathlib.Path(a.child[1]), a.child[2]
        out = build_checkpoint(ckpt, depth) if kind == "build" else measure_import(ckpt, depth, a.child[3])
        print(json.dumps(out))
        return None

    from favla.bench import git_commit, host_info

    checkpoints, runs = {}, []
    for depth in sorted(set(a.depth)):
        tmp = pathlib.Path(tempfile.mkdtemp(prefix="pi0_import_ram_"))
        try:
            cfg = model_config(depth)
            ck = run_child("build", str(tmp / "pi0"), str(depth))
            ck.update(vision_depth=cfg.vision.depth, vocab_size=cfg.vocab_size)
            checkpoints[depth] = ck
            print(f"depth {depth}: {ck['array_bytes'] / 2**30:.3f} GiB of arrays, largest {ck['largest_array']} "
                  f"({100 * ck['largest_array_bytes'] / ck['array_bytes']:.1f}%)", flush=True)
            for path in a.paths:
                if path == "in_memory" and depth != min(a.depth):
                    continue
                r = run_child("import", str(tmp / "pi0"), str(depth), path)
                r.update(depth=depth, peak_over_checkpoint=r["peak_mb"] * 2**20 / ck["array_bytes"])
                runs.append(r)
                print(f"  {path}: peak {r['peak_mb'] / 1024:.3f} GiB = {r['peak_over_checkpoint']:.2f}x the "
                      f"checkpoint ({r['wall_s']:.1f} s)", flush=True)
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
    args = sys.argv[1:] if argv is None else list(argv)
    rec = {"command": " ".join(["python -m experiments.bench_pi0_import", *args]),
           "commit": git_commit(), "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
           "machine": dict(host_info(), note=a.note), "checkpoints": checkpoints, "runs": runs}
    a.out_dir.mkdir(parents=True, exist_ok=True)
    (a.out_dir / "pi0_import_ram.json").write_text(json.dumps(rec, indent=1) + "\n")
    (a.out_dir / "pi0_import_ram.md").write_text(markdown(rec))
    print(markdown(rec))
    return rec


if __name__ == "__main__":
    main()
