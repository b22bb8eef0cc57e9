"""Simulator throughput benchmark (not a test): batched API vs plain MuJoCo C on the same scenes.

    python -m sim_tasks.bench [--tasks gear usb box wipe] [--backends cpu mjx_jax mjx_warp] [--worlds 1 16 256]
        [--mjx-worlds 1 16] [--rounds 3] [--max-seconds-per-task S] [--out experiments/results/sim_bench]
    # GPU machine, MJX rows only (no MuJoCo C-backend rows, no rendering):
    python -m sim_tasks.bench --tasks usb gear box wipe --backends mjx_jax --mjx-worlds 1024 4096 \\
        --max-seconds-per-task 75 --out experiments/results/sim_bench_gpu

Per task it measures, on this machine:
- ``mujoco_c``: plain ``mujoco.mj_step`` in a Python loop on one thread, from states visited by the expert
  (so contacts are included), physics steps/s;
- ``cpu`` backend through the batched API (``env.step``, rendering off) at each ``--worlds`` count: physics steps/s
  (= worlds x 20 substeps x control steps / s) and the ratio to ``mujoco_c``. On a shared CPU the load changes
  within seconds, so each row runs ``--rounds`` interleaved rounds of [C baseline on the same frames, API on
  those frames] and reports the median round (all rounds are in the JSON). Rendering separately: rendered camera
  images/s (both cameras, ``image_size``) through the same API;
- ``mjx_jax`` / ``mjx_warp`` (``mjx_warp`` only when warp is installed) at each ``--mjx-worlds`` count: the JAX
  device (platform, device_kind), compile time of the control step (first reset - second reset: the same work
  minus the compile; a persistent-cache hit shows as a small number), physics steps/s through ``env.step``
  (each step waits for its observation on the host) and of the jitted control step alone, dispatched back to back
  on the same inputs (``device_physics_steps_per_s``, timed after compile with ``block_until_ready``), and the
  device's peak memory (``memory_stats``, GPU only);
- peak resident memory (RSS) of the benchmark process so far (cumulative: later rows include earlier ones).

``--max-seconds-per-task``: a task's next row is skipped (recorded with the reason) when the time the task has used
plus the duration of its previous row of that backend (compile dominated for MJX) exceeds the budget, so a task
overruns it by at most its first row; a row that fails (e.g. out of memory, contact overflow) is recorded with its error and the run goes on.
Writes ``OUT_<task>.json`` per task (after every row) and ``OUT.md`` (a table) and prints the table.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import resource
import sys
import time

import numpy as np

from sim_tasks.mjx_backend import WARP_GRAPH_MODES
from sim_tasks.tasks import TASK_NAMES

BACKENDS = ("cpu", "mjx_jax", "mjx_warp")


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


def jax_device_info() -> dict:
    import jax

    dev = jax.devices()[0]
    return {"platform": dev.platform, "device_kind": dev.device_kind, "device_count": jax.device_count()}


def _device_peak_mb():
    from favla.bench import device_memory_stat

    peak = device_memory_stat("peak_bytes_in_use")
    return None if peak is None else peak / 2**20


def _tile(actions, worlds):
    reps = int(np.ceil(worlds / actions.shape[1]))
    return np.concatenate([actions] * reps, axis=1)[:, :worlds]


def bench_cpu(task, worlds, actions, model, snaps, *, frames, rounds=3, render=False, image_size=96):
    """``cpu`` backend row: ``rounds`` interleaved rounds of [C on the same frames' states, API on those frames]."""
    from sim_tasks import make_env
    from sim_tasks.robot import SUBSTEPS

    t0 = time.perf_counter()
    env = make_env(task, num_worlds=worlds, backend="cpu", render=render, image_size=image_size)
    state, obs = env.reset(0)
    setup = time.perf_counter() - t0
    env.render_enabled = False  # physics timing without rendering; rendering is timed separately below
    acts = _tile(actions, worlds)
    per_round = []
    for r in range(rounds):
        c_now = bench_mujoco_c(model, snaps[: frames + 1])  # the same frames of the same episodes
        if r:
            state, obs = env.reset(0)
        t0 = time.perf_counter()
        for k in range(1, frames + 1):
            state, obs = env.step(state, acts[k % len(acts)])
        dt = time.perf_counter() - t0
        api = worlds * SUBSTEPS * frames / dt
        per_round.append({"seconds": dt, "physics_steps_per_s": api, "mujoco_c_steps_per_s": c_now,
                          "ratio": api / c_now})
    med = sorted(per_round, key=lambda x: x["ratio"])[len(per_round) // 2]
    out = {"backend": "cpu", "worlds": worlds, "frames": frames, "rounds": per_round, "seconds": med["seconds"],
           "physics_steps_per_s": med["physics_steps_per_s"], "control_steps_per_s": worlds * frames / med["seconds"],
           "mujoco_c_steps_per_s_same_time": med["mujoco_c_steps_per_s"], "ratio_to_mujoco_c": med["ratio"],
           "setup_s": setup, "rss_mb": _rss_mb()}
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


def bench_mjx(task, backend, worlds, actions, *, frames, fast_compile=False, device_frames=None, profile=False,
              warp_graph_mode="jax", ls_iterations=None):
    """MJX row: compile time, API and device-only physics steps/s, device peak memory; with ``profile``, also the
    kernel summary of one jitted control step (``favla.bench.profile``: kernel count, busy vs span, top kernels).
    ``warp_graph_mode``: MJX-Warp's CUDA-graph mode (:mod:`sim_tasks.mjx_backend`); ``ls_iterations``: the device
    model's line-search cap (None: the backend's default, ``robot.MJX_JAX_LS_ITERATIONS`` for impl jax)."""
    import jax

    from sim_tasks import make_env
    from sim_tasks.robot import SUBSTEPS

    kw = {"mjx_fast_compile": True} if fast_compile else {}
    if ls_iterations is not None:
        kw["mjx_ls_iterations"] = ls_iterations
    if backend == "mjx_warp":
        kw["warp_graph_mode"] = warp_graph_mode
    t0 = time.perf_counter()
    env = make_env(task, num_worlds=worlds, backend=backend, render=False, **kw)
    make_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    state, obs = env.reset(0)  # its settle frame compiles the control step (or loads it from the persistent cache)
    reset1 = time.perf_counter() - t0
    t0 = time.perf_counter()
    state, obs = env.reset(0)  # the same work without the compile
    reset2 = time.perf_counter() - t0
    acts = _tile(actions, worlds)
    state, obs = env.step(state, acts[0])  # warm (a step's host-side path once)
    t0 = time.perf_counter()
    for k in range(1, frames + 1):
        state, obs = env.step(state, acts[k % len(acts)])  # host copies of the state block on the device
    dt = time.perf_counter() - t0
    # the jitted control step alone (controller, physics, task logic), on the same device inputs each call, with
    # nothing copied back: the device's throughput without env.step's per-step wait for the observation
    stepper = env._mjx
    args = stepper.step_inputs(state, np.zeros((worlds, 6)), np.asarray(state.grip_target))
    jax.block_until_ready(stepper.raw_step(*args))
    nd = device_frames or frames
    t0 = time.perf_counter()
    for _ in range(nd):
        res = stepper.raw_step(*args)
    jax.block_until_ready(res)
    ddt = time.perf_counter() - t0
    out = {"backend": backend, "worlds": worlds, "frames": frames, "seconds": dt, "device": jax_device_info(),
           "physics_steps_per_s": worlds * SUBSTEPS * frames / dt, "control_steps_per_s": worlds * frames / dt,
           "device_frames": nd, "device_physics_steps_per_s": worlds * SUBSTEPS * nd / ddt,
           "make_env_s": make_s, "reset_incl_compile_s": reset1, "reset_s": reset2,
           "compile_s": max(reset1 - reset2, 0.0), "fast_compile": fast_compile,
           "device_peak_mb": _device_peak_mb(), "rss_mb": _rss_mb(), "ls_iterations": stepper.ls_iterations}
    if backend == "mjx_jax":
        out["contact_slots_per_world"] = stepper.ncon
    else:
        out["warp_graph_mode"] = warp_graph_mode
    if profile:
        from favla.bench.profile import profile_calls

        out["profile"] = profile_calls(lambda: stepper.raw_step(*args), f"{task}_frame", calls=1)
    env.close()
    return out


def _label(r: dict) -> str:
    opts = [f"{r['warp_graph_mode']} graphs"] if r.get("warp_graph_mode") else []
    opts += [f"ls {r['ls_iterations']}"] if r.get("ls_iterations") is not None else []
    return r["backend"] + (f" ({', '.join(opts)})" if opts else "")


def write_table(rows, meta, image_size, out) -> str:
    """Markdown table of the per-task results (also written to ``OUT.md``)."""
    lines = [f"# Simulator benchmark ({meta['date']})", "", f"Commit `{meta['commit']}`, machine {meta['machine']}"
             f", JAX device {meta.get('jax_device', {}).get('device_kind', '?')}. Command: `{meta.get('command', '')}`.",
             "",
             "Physics steps/s count every world's 1/600 s substeps; `vs C` = batched-API physics throughput / plain "
             "single-thread `mj_step` on the same scene and states, measured right before each run (cpu rows: median "
             "of interleaved rounds, the CPU is shared so absolute numbers drift with load). Rendering: both cameras "
             f"at {image_size}px through the API (EGL). MJX rows: `device steps/s` = the jitted control step alone "
             "(back to back, block_until_ready), `physics steps/s` = through `env.step` (observation copied to the "
             "host every step); compile s = "
             "first reset - second reset.", "",
             "| task | backend | worlds | physics steps/s | vs C | control steps/s | rendered images/s | device steps/s "
             "| compile s | device peak MB | RSS MB |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    nan = float("nan")
    for res in rows:
        lines.append(f"| {res['task']} | mujoco_c (1 thread) | 1 | {res['mujoco_c_steps_per_s']:.0f} | 1.00 "
                     "| | | | | | |")
        for r in res["runs"]:
            if "skipped" in r or "error" in r:
                why = r.get("skipped") or r.get("error")
                lines.append(f"| {res['task']} | {_label(r)} | {r['worlds']} | not run: {why} | | | | | | | |")
                continue
            ratio = (f"{r['ratio_to_mujoco_c']:.2f} (C {r['mujoco_c_steps_per_s_same_time']:.0f})"
                     if "ratio_to_mujoco_c" in r else "")
            if len(r.get("rounds", ())) > 1:
                ratio += " rounds " + "/".join(f"{q['ratio']:.2f}" for q in r["rounds"])
            peak = r.get("device_peak_mb")
            lines.append(f"| {res['task']} | {_label(r)} | {r['worlds']} | {r['physics_steps_per_s']:.0f} | {ratio} | "
                         f"{r['control_steps_per_s']:.1f} | {r.get('rendered_images_per_s', nan):.0f} | "
                         f"{r.get('device_physics_steps_per_s', nan):.0f} | {r.get('compile_s', nan):.1f} | "
                         f"{'' if peak is None else f'{peak:.0f}'} | {r['rss_mb']:.0f} |")
    table = "\n".join(lines) + "\n"
    pathlib.Path(f"{out}.md").write_text(table)
    return table


def _warp_available() -> bool:
    try:
        import warp  # noqa: F401
    except ImportError:
        return False
    return True


def main(argv=None) -> int:
    from sim_tasks.expert_success import machine_info

    p = argparse.ArgumentParser(prog="python -m sim_tasks.bench", description=__doc__.split("\n\n")[0])
    p.add_argument("--tasks", nargs="+", default=["gear", "usb", "box", "wipe"], choices=TASK_NAMES)
    p.add_argument("--backends", nargs="+", choices=BACKENDS, default=list(BACKENDS),
                   help="rows to run (default all; mjx_warp only runs when warp is installed)")
    p.add_argument("--worlds", nargs="+", type=int, default=[1, 16, 256], help="world counts of the cpu rows")
    p.add_argument("--mjx-worlds", nargs="+", type=int, default=[1, 16], help="world counts of the MJX rows")
    p.add_argument("--frames", type=int, default=60)
    p.add_argument("--rounds", type=int, default=3, help="interleaved C/API rounds per cpu row (median reported)")
    p.add_argument("--image-size", type=int, default=96)
    p.add_argument("--out", default="experiments/results/sim_bench")
    p.add_argument("--skip-cpu", action="store_true", help="same as leaving cpu out of --backends")
    p.add_argument("--max-seconds-per-task", type=float, default=None,
                   help="skip a task's next row when time used + its previous row's duration exceed this")
    p.add_argument("--profile", action="store_true",
                   help="MJX rows: also trace one control step and record its kernel summary")
    p.add_argument("--warp-graph-mode", nargs="+", default=["jax"], choices=WARP_GRAPH_MODES,
                   help="mjx_warp rows: Warp's CUDA-graph mode(s), one row each (sim_tasks.mjx_backend; MJX's own "
                        "GPU default 'warp' re-captures whenever buffer addresses change)")
    p.add_argument("--mjx-ls-iterations", nargs="+", type=int, default=[None], metavar="N",
                   help="MJX rows: the device model's line-search cap(s), one row each (default: the backend's, "
                        "sim_tasks.robot.MJX_JAX_LS_ITERATIONS for mjx_jax, the MJCF's for mjx_warp)")
    p.add_argument("--mjx-frames", type=int, default=None,
                   help="control steps timed through env.step per MJX row, from reset along the expert's actions "
                        "(default 10 on an accelerator, 3 on a CPU; the first frames are the approach, usb / gear / "
                        "box / wipe touch at frames ~30 / 27 / 31 / 20); at most 148")
    p.add_argument("--mjx-fast-compile", action="store_true",
                   help="XLA opt level 0 for MJX (minutes less compile on a small CPU, slower steps)")
    a = p.parse_args(argv)
    if a.mjx_frames is not None and not 1 <= a.mjx_frames <= 148:
        p.error(f"--mjx-frames {a.mjx_frames}: expected 1..148 (the recorded expert actions cover 150 frames)")
    if any(n is not None and n < 1 for n in a.mjx_ls_iterations):
        p.error(f"--mjx-ls-iterations {a.mjx_ls_iterations}: expected ints >= 1")
    from favla.cache import enable_compilation_cache, warp_kernel_cache_dir

    warp_kernel_cache_dir()
    enable_compilation_cache()
    import jax

    backends = [b for b in a.backends if not (b == "cpu" and a.skip_cpu)]
    meta = {**machine_info(), "jax_device": jax_device_info(),
            "command": "python -m sim_tasks.bench " + " ".join(sys.argv[1:] if argv is None else argv)}
    on_cpu = jax.default_backend() == "cpu"
    rows = []
    for task in a.tasks:
        t_task = time.perf_counter()
        actions, snaps, model = _expert_actions(task, 16, 150)
        res = {"task": task, **meta, "mujoco_c_steps_per_s": bench_mujoco_c(model, snaps), "runs": [],
               "jax_devices": [str(d) for d in jax.devices()]}
        out = pathlib.Path(f"{a.out}_{task}.json")
        out.parent.mkdir(parents=True, exist_ok=True)
        jobs = [("cpu", w, None, None) for w in (a.worlds if "cpu" in backends else [])]
        for be in ("mjx_jax", "mjx_warp"):
            if be not in backends:
                continue
            if be == "mjx_warp" and not _warp_available():
                res["mjx_warp"] = "not run: warp-lang not installed (pip install -e .[warp])"
                continue
            modes = a.warp_graph_mode if be == "mjx_warp" else [None]
            jobs += [(be, w, gm, ls) for gm in modes for ls in a.mjx_ls_iterations for w in a.mjx_worlds]
        last = {}  # (backend, graph mode, ls cap) -> wall time of its previous row (compile dominated for MJX)
        for be, w, gm, ls in jobs:
            used = time.perf_counter() - t_task
            need = last.get((be, gm, ls), 0.0)
            if a.max_seconds_per_task is not None and used + need > a.max_seconds_per_task:
                r = {"backend": be, "worlds": w, "warp_graph_mode": gm, "ls_iterations": ls,
                     "skipped": f"task budget {a.max_seconds_per_task:.0f} s: {used:.0f} s used, previous row took "
                                f"{need:.0f} s"}
            else:
                t_row = time.perf_counter()
                try:
                    if be == "cpu":
                        frames = a.frames if w <= 16 else a.frames // 2
                        r = bench_cpu(task, w, actions, model, snaps, frames=frames, rounds=a.rounds, render=True,
                                      image_size=a.image_size)
                    else:
                        c_now = bench_mujoco_c(model, snaps[:4])
                        r = bench_mjx(task, be, w, actions, frames=a.mjx_frames or (3 if on_cpu else 10),
                                      fast_compile=a.mjx_fast_compile, device_frames=3 if on_cpu else 20,
                                      profile=a.profile, warp_graph_mode=gm or "jax", ls_iterations=ls)
                        r["mujoco_c_steps_per_s_same_time"] = c_now
                        r["ratio_to_mujoco_c"] = r["physics_steps_per_s"] / c_now
                except Exception as e:  # noqa: BLE001  (record and go on: a GPU call must return what it measured)
                    r = {"backend": be, "worlds": w, "warp_graph_mode": gm, "ls_iterations": ls,
                         "error": f"{type(e).__name__}: {str(e)[:300]}"}
                last[(be, gm, ls)] = r["row_s"] = time.perf_counter() - t_row
            r["task_elapsed_s"] = time.perf_counter() - t_task
            res["runs"].append(r)
            print(json.dumps({"task": task, **r}), flush=True)
            out.write_text(json.dumps(res, indent=2))
        out.write_text(json.dumps(res, indent=2))
        rows.append(res)
        write_table(rows, meta, a.image_size, a.out)
    print(write_table(rows, meta, a.image_size, a.out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
