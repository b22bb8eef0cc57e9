"""Rendering benchmark: :class:`sim_tasks.render.BatchRenderer` against one ``mujoco.Renderer`` call per image.

    python -m sim_tasks.bench_render --tasks gear wipe --worlds 1 16 50 --image-size 32 96 --threads 1 2

Per (task, worlds, image size) row: milliseconds per rendered frame of all worlds (both cameras) by the reference
path and by the batch renderer at each thread count (best of ``--reps``), the speed-up, and how many pixels differ
from the reference (the batch renderer's tiles sit at other places of the framebuffer, which moves a few edge pixels).
Writes ``OUT.json`` and ``OUT.md``.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
import time

import numpy as np

from sim_tasks.core import positive_int
from sim_tasks.tasks import TASK_NAMES


def _best_ms(fn, reps: int) -> float:
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return 1e3 * min(times)


def bench_row(task: str, worlds: int, image_size: int, threads: list[int], reps: int) -> dict:
    """One row: reference and batch-renderer timings on the states of ``worlds`` worlds 3 frames after reset."""
    from sim_tasks import make_env, robot
    from sim_tasks.render import BatchRenderer, OneByOneRenderer

    env = make_env(task, num_worlds=worlds, backend="cpu", image_size=image_size, render=False)
    state, _ = env.reset(0)
    hold = np.zeros((worlds, 7), np.float32)
    hold[:, 6] = robot.ACTION_HIGH[6]
    for _ in range(3):
        state, *_ = env.step(state, hold)
    hook = None
    if env.spec.render_hook is not None:
        def hook(model, world):
            env.spec.render_hook(model, env.ids, state.info, world)
    renderers = [OneByOneRenderer(env.model, worlds, image_size, robot.CAMERAS)]
    renderers += [BatchRenderer(env.model, worlds, image_size, robot.CAMERAS, num_threads=n) for n in threads]
    timed = []
    for r in renderers:
        try:
            timed.append((r.render(state.data, hook), _best_ms(lambda: r.render(state.data, hook), reps)))
        finally:
            r.close()
    (ref, ref_ms), timed = timed[0], timed[1:]
    row = {"task": task, "worlds": worlds, "image_size": image_size, "reference_ms": ref_ms, "batch": []}
    for n, (imgs, ms) in zip(threads, timed):
        differ = [(imgs[c] != ref[c]).any(-1).reshape(worlds, -1).sum(-1) for c in robot.CAMERAS]
        row["batch"].append({"threads": n, "ms": ms, "speedup": row["reference_ms"] / ms,
                             "max_pixels_differing_per_image": int(max(d.max() for d in differ)),
                             "fraction_pixels_differing": float(np.mean([d.mean() for d in differ])
                                                                / image_size ** 2)})
    env.close()
    return row


def write_table(rows: list[dict], meta: dict, out: str) -> str:
    """Markdown table of ``rows`` (also written to ``OUT.md``)."""
    threads = sorted({b["threads"] for r in rows for b in r["batch"]})
    lines = [f"# Rendering benchmark ({meta['date']})", "",
             f"Commit `{meta['commit']}`, machine {meta['machine']}. Command: `{meta['command']}`.", "",
             "Milliseconds per frame of all worlds, both cameras (best of the repeats). `reference`: one "
             "`mujoco.Renderer` call per image; `batch, k threads`: `sim_tasks.render.BatchRenderer`. `differing px`: "
             "the most pixels of one image that differ from the reference, at any thread count.", "",
             "| task | worlds | px | reference ms | " + " | ".join(f"batch, {n} thread{'s' * (n > 1)} ms (x)"
                                                            for n in threads) + " | differing px |",
             "| --- | --- | --- | --- | " + " | ".join("---" for _ in threads) + " | --- |"]
    for r in rows:
        by = {b["threads"]: b for b in r["batch"]}
        cells = [f"{by[n]['ms']:.1f} ({by[n]['speedup']:.2f}x)" if n in by else "" for n in threads]
        worst = max(b["max_pixels_differing_per_image"] for b in r["batch"])
        lines.append(f"| {r['task']} | {r['worlds']} | {r['image_size']} | {r['reference_ms']:.1f} | "
                     + " | ".join(cells) + f" | {worst} of {r['image_size'] ** 2} |")
    table = "\n".join(lines) + "\n"
    pathlib.Path(f"{out}.md").write_text(table)
    return table


def main(argv=None) -> int:
    from sim_tasks.expert_success import machine_info

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--tasks", nargs="+", default=["gear", "wipe"], choices=TASK_NAMES)
    p.add_argument("--worlds", nargs="+", type=positive_int, default=[1, 16, 50])
    p.add_argument("--image-size", nargs="+", type=positive_int, default=[32, 96])
    p.add_argument("--threads", nargs="+", type=positive_int, default=[1, 2])
    p.add_argument("--reps", type=positive_int, default=5)
    p.add_argument("--out", default="experiments/results/render_cpu")
    a = p.parse_args(argv)
    meta = {**machine_info(), "command": "python -m sim_tasks.bench_render "
                                         + " ".join(sys.argv[1:] if argv is None else argv)}
    rows = []
    pathlib.Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    for task in a.tasks:
        for size in a.image_size:
            for w in a.worlds:
                rows.append(bench_row(task, w, size, a.threads, a.reps))
                print(json.dumps(rows[-1]), flush=True)
                pathlib.Path(f"{a.out}.json").write_text(json.dumps({**meta, "rows": rows}, indent=2))
    print(write_table(rows, meta, a.out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
