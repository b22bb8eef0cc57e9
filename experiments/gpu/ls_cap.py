"""MJX-JAX's line-search cap against the trajectory: how far a cap below 10 moves the scripted experts' rollouts.

MJX-JAX's line search is a fixed-length scan of ``ls_iterations`` steps of three cost evaluations each, and under
``vmap`` every step runs in every Newton iteration (call 6's GPU profiles: ~40 % of a control step at 10). A cap only
changes results where a world's search had not converged by then. Per task: the expert's actions for ``--frames``
control steps at ``--worlds`` worlds are recorded once on MuJoCo C (through first contact: usb / gear / box / wipe
touch at frames ~30 / 27 / 31 / 20), then replayed open loop on MJX-JAX under each cap. Reported per cap, against the
first cap given (the reference, default 10 = the MJCF's and MuJoCo C's): the largest EE position / rotation
difference over all frames and worlds, the largest difference of the per-world peak F/T force, the largest
difference of the task object's position, whether success / failure agree, and (for scale) the same position
difference against MuJoCo C at the last frame; plus the median frame time on this machine (indicative: a CPU, not
the GPU where the cap matters).

    MUJOCO_GL=egl python experiments/gpu/ls_cap.py [--tasks usb gear box wipe] [--caps 10 5 4 3 2] \
        [--worlds 8] [--frames 60] [--out experiments/results/ls_cap_cpu]
"""

from __future__ import annotations

import argparse
import json
import pathlib
import subprocess
import sys
import time

import numpy as np

from sim_tasks import make_env
from sim_tasks.experts import make_expert

OBJECT = {"gear": "gear", "usb": "plug", "box": "box", "wipe": "eraser"}


def _peak(obs) -> np.ndarray:
    return np.linalg.norm(obs["force"][:, :, :3], axis=-1).max(axis=1)


def record_c(task: str, worlds: int, frames: int, seed: int):
    """The expert's actions on MuJoCo C and the C rollout's last EE state."""
    env = make_env(task, num_worlds=worlds, backend="cpu", render=False, ft_noise=None)
    state, obs = env.reset(seed)
    ex = make_expert(task)
    es = ex.init(env, state, seed)
    acts = []
    for _ in range(frames):
        a, es = ex(obs, es, env.privileged(state))
        acts.append(a)
        state, obs = env.step(state, a)
    env.close()
    return acts, obs["state"]


def replay(task: str, worlds: int, seed: int, acts, cap: int) -> dict:
    env = make_env(task, num_worlds=worlds, backend="mjx_jax", render=False, ft_noise=None, mjx_ls_iterations=cap)
    assert env._mjx.ls_iterations == cap
    t0 = time.perf_counter()
    state, obs = env.reset(seed)
    compile_s = time.perf_counter() - t0
    states, peak, times = [], np.zeros(worlds), []
    for a in acts:
        t0 = time.perf_counter()
        state, obs = env.step(state, a)
        times.append(time.perf_counter() - t0)
        states.append(obs["state"].copy())
        peak = np.maximum(peak, _peak(obs))
    b = env.ids.bodies[OBJECT[task]]
    m = env.metrics(state)
    out = {"states": np.stack(states), "peak": peak, "obj": np.asarray(state.view["xpos"])[:, b].copy(),
           "success": np.asarray(m["success"]), "failed": np.asarray(m["failed"]),
           "frame_ms_median": 1e3 * float(np.median(times[5:])), "reset_incl_compile_s": compile_s}
    env.close()
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--tasks", nargs="+", default=["usb", "gear", "box", "wipe"])
    p.add_argument("--caps", nargs="+", type=int, default=[10, 5, 4, 3, 2], help="first = the reference")
    p.add_argument("--worlds", type=int, default=8)
    p.add_argument("--frames", type=int, default=60)
    p.add_argument("--seed", type=int, default=5)
    p.add_argument("--out", default="experiments/results/ls_cap_cpu")
    a = p.parse_args(argv)
    from favla.cache import enable_compilation_cache

    enable_compilation_cache()
    from sim_tasks.expert_success import machine_info

    rows = []
    for task in a.tasks:
        acts, c_last = record_c(task, a.worlds, a.frames, a.seed)
        ref = None
        for cap in a.caps:
            r = replay(task, a.worlds, a.seed, acts, cap)
            ref = ref or r
            d = r["states"] - ref["states"]
            row = {"task": task, "ls_iterations": cap, "worlds": a.worlds, "frames": a.frames,
                   "max_pos_diff_m": float(np.abs(d[..., :3]).max()),
                   "max_rot_diff_rad": float(np.abs(d[..., 3:6]).max()),
                   "max_peak_force_diff_n": float(np.abs(r["peak"] - ref["peak"]).max()),
                   "peak_force_max_n": float(r["peak"].max()),
                   "max_object_pos_diff_m": float(np.abs(r["obj"] - ref["obj"]).max()),
                   "outcomes_agree": bool((r["success"] == ref["success"]).all() and (r["failed"] == ref["failed"]).all()),
                   "last_pos_diff_vs_mujoco_c_m": float(np.abs(r["states"][-1, :, :3] - c_last[:, :3]).max()),
                   "frame_ms_median": r["frame_ms_median"], "reset_incl_compile_s": r["reset_incl_compile_s"]}
            rows.append(row)
            print(json.dumps(row), flush=True)
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    meta = {**machine_info(), "commit": commit, "reference_cap": a.caps[0],
            "command": "python experiments/gpu/ls_cap.py " + " ".join(sys.argv[1:] if argv is None else argv)}
    out = pathlib.Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_suffix(".json.tmp")
    tmp.write_text(json.dumps({**meta, "rows": rows}, indent=2))
    tmp.replace(out.with_suffix(".json"))
    lines = [f"# MJX-JAX line-search cap vs trajectory ({meta['date']})", "",
             f"Commit `{commit}`, machine {meta['machine']}. Command: `{meta['command']}`.", "",
             f"Differences are against cap {a.caps[0]} over all {a.frames} frames and {a.worlds} worlds of the expert's "
             "actions (recorded on MuJoCo C, replayed open loop); `vs C` = EE position difference to MuJoCo C at the "
             "last frame, for scale. Frame ms: median on this CPU (indicative only).", "",
             "| task | ls cap | max EE pos diff m | max EE rot diff rad | max peak-force diff N (peak) | max object pos "
             "diff m | outcomes agree | vs C m | frame ms |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        lines.append(f"| {r['task']} | {r['ls_iterations']} | {r['max_pos_diff_m']:.1e} | {r['max_rot_diff_rad']:.1e} | "
                     f"{r['max_peak_force_diff_n']:.3f} ({r['peak_force_max_n']:.1f}) | "
                     f"{r['max_object_pos_diff_m']:.1e} | {'yes' if r['outcomes_agree'] else 'NO'} | "
                     f"{r['last_pos_diff_vs_mujoco_c_m']:.1e} | {r['frame_ms_median']:.1f} |")
    table = "\n".join(lines) + "\n"
    out.with_suffix(".md").write_text(table)
    print(table)
    return 0


if __name__ == "__main__":
    sys.exit(main())
