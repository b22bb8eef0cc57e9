"""Simulator throughput benchmark (not a test): batched API vs plain MuJoCo C on the same scenes.

    python -m sim_tasks.bench [--tasks gear usb box wipe] [--worlds 1 16 256] [--mjx-worlds 1 16]
        [--out experiments/results/sim_bench]

Per task it measures, on this machine:
- ``mujoco_c``: plain ``mujoco.mj_step`` in a Python loop on one thread, from states visited by the expert
  (so contacts are included), physics steps/s;
- ``cpu`` backend through the batched API (``env.step``, rendering off) at each world count: physics steps/s
  (= worlds x 20 substeps x control steps / s) and the ratio to ``mujoco_c``; rendering separately: rendered camera
  images/s (both cameras, ``image_size``) through the same API;
- ``mjx_jax`` (and ``mjx_warp`` when warp is installed): compile time of the control step, physics steps/s;
- peak resident memory (RSS) of the benchmark process so far (cumulative: later rows include earlier ones).
Writes ``OUT_<task>.json`` per task and ``OUT.md`` (a table) and prints the table.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import resource
import sys
import time

import numpy as np


def _rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _expert_actions(task, worlds, steps, seed=0):
    """Expert action sequence [steps, worlds, 7] (recorded on the cpu backend, not timed)."""
    from sim_tasks import make_env
    from sim_tasks.experts import make_expert

    env = make_env(task, num_worlds=worlds, backend="cpu", render=False)
    state, obs = env.reset(seed)
    ex = make_expert(task)
    es = ex.init(env, state, seed)
    acts, snaps = [], []
    for t in range(steps):
        a, es = ex(obs, es, env.privileged(state))
        acts.append(a)
        snaps.append(_snapshot(env, state.data[0]))
        state, obs = env.step(state, a)
    return np.stack(acts), snaps, env.model


def _snapshot(env, d):
    import mujoco

    size = mujoco.mj_stateSize(env.model, mujoco.mjtState.mjSTATE_INTEGRATION)
    s = np.empty(size)
    mujoco.mj_getState(env.model, d, s, mujoco.mjtState.mjSTATE_INTEGRATION)
    return s


def bench_mujoco_c(model, snaps, steps_per_snap=20, repeat=3) -> float:
    import mujoco

    d = mujoco.MjData(model)
    total, t = 0, 0.0
    for _ in range(repeat):
        for s in snaps:
            mujoco.mj_setState(model, d, s, mujoco.mjtState.mjSTATE_INTEGRATION)
            mujoco.mj_forward(model, d)
            t0 = time.perf_counter()
            for _ in range(steps_per_snap):  # one control frame's worth of substeps from each visited state
                mujoco.mj_step(model, d)
            t += time.perf_counter() - t0
            total += steps_per_snap
    return total / t


def bench_api(task, backend, worlds, actions, *, frames, render=False, image_size=96, fast_compile=False):
    from sim_tasks import make_env
    from sim_tasks.robot import SUBSTEPS

    t0 = time.perf_counter()
    kw = {"mjx_fast_compile": True} if fast_compile else {}
    env = make_env(task, num_worlds=worlds, backend=backend, render=render, image_size=image_size, **kw)
    state, obs = env.reset(0)
    env.render_enabled = False  # physics timing without rendering; rendering is timed separately below
    setup = time.perf_counter() - t0
    reps = int(np.ceil(worlds / actions.shape[1]))
    acts = np.concatenate([actions] * reps, axis=1)[:, :worlds]
    compile_s = None
    if backend != "cpu":  # reset's settle frame already compiled (or loaded from the persistent cache) the step
        compile_s = setup
        state, obs = env.step(state, acts[0])
    t0 = time.perf_counter()
    n = 0
    for k in range(1, frames + 1):
        state, obs = env.step(state, acts[k % len(acts)])
        n += 1
    dt = time.perf_counter() - t0
    out = {"backend": backend, "worlds": worlds, "frames": n, "seconds": dt,
           "physics_steps_per_s": worlds * SUBSTEPS * n / dt, "control_steps_per_s": worlds * n / dt,
           "setup_s": setup, "rss_mb": _rss_mb()}
    if compile_s is not None:
        out["reset_incl_compile_s"] = compile_s
    if render:
        t0 = time.perf_counter()
        reps_r = max(1, 32 // worlds)
        for _ in range(reps_r):
            env._render(state)
        dt = time.perf_counter() - t0
        out["rendered_images_per_s"] = 2 * worlds * reps_r / dt
        out["rendered_world_frames_per_s"] = worlds * reps_r / dt
        out["image_size"] = image_size
    env.close()
    return out


def write_table(rows, meta, image_size, out) -> str:
    """Markdown table of the per-task results (also written to ``OUT.md``)."""
    lines = [f"# Simulator benchmark ({meta['date']})", "", f"Commit `{meta['commit']}`, machine {meta['machine']}. "
             "Physics steps/s count every world's 1/600 s substeps; `vs C` = batched-API physics throughput / plain "
             "single-thread `mj_step` on the same scene and states, measured right before each run (the CPU is "
             "shared, so absolute numbers drift with load). Rendering: both cameras at "
             f"{image_size}px through the API (EGL).", "",
             "| task | backend | worlds | physics steps/s | vs C | control steps/s | rendered images/s | reset+compile s | "
             "RSS MB |", "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for res in rows:
        lines.append(f"| {res['task']} | mujoco_c (1 thread) | 1 | {res['mujoco_c_steps_per_s']:.0f} | 1.00 | | | | |")
        for r in res["runs"]:
            lines.append(f"| {res['task']} | {r['backend']} | {r['worlds']} | {r['physics_steps_per_s']:.0f} | "
                         f"{r['ratio_to_mujoco_c']:.2f} (C {r['mujoco_c_steps_per_s_same_time']:.0f}) | "
                         f"{r['control_steps_per_s']:.1f} | "
                         f"{r.get('rendered_images_per_s', float('nan')):.0f} | "
                         f"{r.get('reset_incl_compile_s', r.get('first_step_compile_s', float('nan'))):.1f} | "
                         f"{r['rss_mb']:.0f} |")
    table = "\n".join(lines) + "\n"
    pathlib.Path(f"{out}.md").write_text(table)
    return table


def main(argv=None) -> int:
    from sim_tasks.expert_success import machine_info

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--tasks", nargs="+", default=["gear", "usb", "box", "wipe"])
    p.add_argument("--worlds", nargs="+", type=int, default=[1, 16, 256])
    p.add_argument("--mjx-worlds", nargs="+", type=int, default=[1, 16])
    p.add_argument("--frames", type=int, default=60)
    p.add_argument("--image-size", type=int, default=96)
    p.add_argument("--out", default="experiments/results/sim_bench")
    p.add_argument("--skip-cpu", action="store_true", help="only the MJX backends (e.g. on a GPU machine)")
    p.add_argument("--mjx-fast-compile", action="store_true",
                   help="XLA opt level 0 for MJX (minutes less compile on a small CPU, slower steps)")
    a = p.parse_args(argv)
    from favla.cache import enable_compilation_cache

    enable_compilation_cache()
    meta = machine_info()
    rows = []
    for task in a.tasks:
        actions, snaps, model = _expert_actions(task, 16, 150)
        res = {"task": task, **meta, "mujoco_c_steps_per_s": bench_mujoco_c(model, snaps), "runs": []}
        import jax

        res["jax_devices"] = [str(d) for d in jax.devices()]
        for w in ([] if a.skip_cpu else a.worlds):
            frames = a.frames if w <= 16 else a.frames // 2
            # the C baseline is re-measured right before each run: on a shared CPU the load changes over minutes
            c_now = bench_mujoco_c(model, snaps[: frames + 1])  # the same frames of the same episodes
            r = bench_api(task, "cpu", w, actions, frames=frames, render=True, image_size=a.image_size)
            r["mujoco_c_steps_per_s_same_time"] = c_now
            r["ratio_to_mujoco_c"] = r["physics_steps_per_s"] / c_now
            res["runs"].append(r)
            print(json.dumps({"task": task, **r}), flush=True)
        backends = ["mjx_jax"]
        try:
            import warp  # noqa: F401

            backends.append("mjx_warp")
        except ImportError:
            res["mjx_warp"] = "not run: warp-lang not installed (pip install -e .[warp])"
        for be in backends:
            for w in a.mjx_worlds:
                c_now = bench_mujoco_c(model, snaps[:4])
                r = bench_api(task, be, w, actions, frames=3 if jax.default_backend() == "cpu" else 10,
                              fast_compile=a.mjx_fast_compile)
                r["mujoco_c_steps_per_s_same_time"] = c_now
                r["fast_compile"] = a.mjx_fast_compile
                r["ratio_to_mujoco_c"] = r["physics_steps_per_s"] / c_now
                res["runs"].append(r)
                print(json.dumps({"task": task, **r}), flush=True)
        out = pathlib.Path(f"{a.out}_{task}.json")
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(res, indent=2))
        rows.append(res)
    print(write_table(rows, meta, a.image_size, a.out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
