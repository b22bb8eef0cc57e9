"""Measure scripted-expert success over many seeded episodes (no rendering) and record it.

    python -m sim_tasks.expert_success --episodes 100 [--tasks usb gear box wipe] [--variants default ...]
        [--out experiments/results/sim_expert_success]

Episodes run batched (``--batch`` worlds per env; batch k is reset with seed 1000 + k). Writes ``OUT.json`` and
``OUT.md`` with the command, git commit, machine, date, per-task/variant success rate, failure reasons, mean
episode length and peak force.
"""

from __future__ import annotations

import argparse
import collections
import datetime
import json
import os
import pathlib
import platform
import sys
import time

import numpy as np

from sim_tasks.cli import VARIANTS, positive_int, scene_error
from sim_tasks.tasks import TASK_NAMES


def run_task(task: str, episodes: int, *, variant: str = "default", batch: int = 50, seed: int = 1000) -> dict:
    from sim_tasks import make_env
    from sim_tasks.experts import make_expert

    succ, reasons, lengths, peaks, disturbed = [], collections.Counter(), [], [], []
    t0 = time.time()
    k = 0
    while len(succ) < episodes:
        b = min(batch, episodes - len(succ))
        env = make_env(task, num_worlds=b, backend="cpu", render=False, variant=variant)
        state, obs = env.reset(seed + k)
        expert = make_expert(task)
        es = expert.init(env, state, seed + k)
        length = np.zeros(b, int)
        ended = np.zeros(b, bool)
        for _ in range(env.max_episode_steps):
            action, es = expert(obs, es, env.privileged(state))
            state, obs = env.step(state, action)
            m = env.metrics(state)
            length += ~ended
            ended |= m["done"]
            if ended.all():
                break
        m = env.metrics(state)
        succ += m["success"].tolist()
        reasons.update(env.failure_reasons[r] for r in m["failure_reason"] if r)
        lengths += length.tolist()
        peaks += m["peak_force"].tolist()
        if env.disturbance is not None:  # the disturbance started before the world's episode ended
            start = np.asarray(env.privileged(state)["info"]["disturb"]["start"])
            disturbed += ((start >= 0) & (start <= length)).tolist()
        env.close()
        k += 1
    return {"task": task, "variant": variant, "episodes": len(succ), "success_rate": float(np.mean(succ)),
            "failures": dict(reasons), "mean_length_frames": float(np.mean(lengths)),
            "mean_peak_force_n": float(np.mean(peaks)), "max_peak_force_n": float(np.max(peaks)),
            "wall_s": time.time() - t0,
            **({"disturbed_fraction": float(np.mean(disturbed))} if disturbed else {})}


def _commit() -> str:
    from favla.bench import git_commit

    return git_commit() or "unknown (no git)"


def machine_info() -> dict:
    """Commit, machine, Python and date for a result file."""
    return {"commit": _commit(), "machine": f"{platform.node()} {platform.processor() or platform.machine()} "
            f"({os.cpu_count()} cores)", "python": platform.python_version(),
            "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m sim_tasks.expert_success", description=__doc__.split("\n\n")[0])
    p.add_argument("--episodes", type=positive_int, default=100, help="seeded episodes per task (default variant)")
    p.add_argument("--tasks", nargs="+", default=list(TASK_NAMES), choices=TASK_NAMES)
    p.add_argument("--variants", nargs="+", default=["default"], choices=VARIANTS)
    p.add_argument("--variant-episodes", type=positive_int, default=None, help="episodes for non-default variants")
    p.add_argument("--batch", type=positive_int, default=50, help="worlds stepped together (default: 50)")
    p.add_argument("--out", default="experiments/results/sim_expert_success", help="writes OUT.json and OUT.md")
    a = p.parse_args(argv)
    for task in a.tasks:
        for v in a.variants:
            if (why := scene_error(task, v, expert=True)) is not None:
                p.error(why)
    rows = []
    for task in a.tasks:
        for v in a.variants:
            n = a.episodes if v == "default" else (a.variant_episodes or a.episodes)
            r = run_task(task, n, variant=v, batch=a.batch)
            rows.append(r)
            print(json.dumps(r), flush=True)
    result = {"command": "python -m sim_tasks.expert_success " + " ".join(argv or sys.argv[1:]), **machine_info(),
              "results": rows}
    out = pathlib.Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix(".json").write_text(json.dumps(result, indent=2))
    lines = [f"# Scripted-expert success ({result['date']})", "",
             f"Command: `{result['command']}`  ", f"Commit: `{result['commit']}`  ", f"Machine: {result['machine']}", "",
             "| task | variant | episodes | success | failures | mean length (frames) | mean / max peak force (N) |",
             "| --- | --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        lines.append(f"| {r['task']} | {r['variant']} | {r['episodes']} | {r['success_rate']:.1%} | "
                     f"{r['failures'] or '-'} | {r['mean_length_frames']:.0f} | "
                     f"{r['mean_peak_force_n']:.1f} / {r['max_peak_force_n']:.1f} |")
    out.with_suffix(".md").write_text("\n".join(lines) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
