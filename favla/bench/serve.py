"""Latency of the policy server over a real localhost socket, with a ``sim_tasks`` env as the robot.

    python -m favla.bench.serve [--checkpoint DIR] [--calls 60] [--realtime-s 5] [--json OUT]

Without ``--checkpoint`` it builds (once) the tiny demo checkpoint under ``runs/bench_serve/tiny``. It starts
``favla.serve`` on 127.0.0.1 in this process, connects ``favla_client`` and measures, per call, the client's round
trip and the server's own timings:

- openpi-compatible ``infer`` (one prefill + one AE call, the whole chunk) on sim observations;
- synchronous streaming ``step`` over sim episodes, split into the ticks that start a visual cycle (prefill + AE),
  the other ticks with an AE call, and the ensemble-only ticks;
- a real-time session: a :class:`favla_client.RobotLoop` at the control rate steps the sim with the newest action
  the server sent, and streams state + force every tick and images once per cycle; the executor's counters
  (deadline misses, late actions, late prefills, achieved AE and visual rates) are reported.

Writes JSON (``--json``) and a markdown table next to it, with the command, commit, machine and date.
"""

from __future__ import annotations

import argparse
import datetime
import pathlib
import shlex
import sys
import time
from typing import Sequence

import numpy as np


def _summary(xs: list[float]) -> dict:
    from favla.bench import quantile

    if not xs:
        return {"n": 0, "p50_ms": None, "p99_ms": None, "mean_ms": None}
    return {"n": len(xs), "p50_ms": quantile(xs, 0.5), "p99_ms": quantile(xs, 0.99), "mean_ms": float(np.mean(xs))}


def run(checkpoint: str, *, calls: int, realtime_s: float, n_max: int | None, static_n: int | None,
        seed: int = 0, log=print) -> dict:
    import sim_tasks
    from favla.policy.config import RuntimeConfig, default_cycle_length
    from favla.policy.loading import peek_model_config
    from favla.serve import ServerThread, load_server
    from favla_client import ForceWindows, PolicyClient, RobotLoop, sim_obs_to_wire

    mcfg = peek_model_config(checkpoint)
    cycle = default_cycle_length(int(mcfg.action_horizon))
    if static_n is not None or not mcfg.has_variance_head:
        runtime = RuntimeConfig(mode="static", static_n=static_n or 1, n_max=1, seed=seed)
    else:
        runtime = RuntimeConfig(mode="adaptive", n_max=n_max or min(4, cycle), seed=seed)
    server = load_server(checkpoint, runtime=runtime)
    warm_s = server.warmup()
    log(f"warm-up {warm_s:.1f} s")
    env = sim_tasks.make_env(server.parts.task, num_worlds=1, backend="cpu", image_size=server.parts.image_size)
    rows: dict[str, dict[str, list[float]]] = {}

    def add(row: str, **ms: float) -> None:
        for k, v in ms.items():
            rows.setdefault(row, {}).setdefault(k, []).append(float(v))

    with ServerThread(server) as st, PolicyClient("127.0.0.1", st.port) as client:
        meta = client.metadata
        low, high = meta["action_limits"]
        # ---- openpi-compatible
        windows = ForceWindows.from_metadata(meta)
        state, obs = env.reset(seed)
        windows.push(sim_obs_to_wire(obs)["force"])
        for i in range(calls):
            req = {"images": {c: obs["images"][c][0] for c in meta["cameras"]}, "state": obs["state"][0],
                   **windows.windows()}
            t0 = time.perf_counter()
            out = client.infer(req)
            rt = (time.perf_counter() - t0) * 1e3
            st_ = out["server_timing"]
            add("openpi infer", round_trip=rt, server=st_["infer_ms"], prefill=st_["prefill_ms"], ae=st_["ae_ms"])
            state, obs = env.step(state, out["actions"][:1], render=True)
            windows.push(sim_obs_to_wire(obs)["force"])
        # ---- synchronous streaming
        done_calls, episode = 0, 0
        while done_calls < calls * cycle:
            state, obs = env.reset(seed + episode)
            client.reset(sim_obs_to_wire(obs), seed=seed + episode)
            for _ in range(env.max_episode_steps):
                t0 = time.perf_counter()
                out = client.step(sim_obs_to_wire(obs, images=client.needs_images))
                rt = (time.perf_counter() - t0) * 1e3
                tm = out["timing"]
                kind = ("stream tick: prefill + AE" if tm["prefill_ms"] > 0 else
                        "stream tick: AE" if tm["ae_call"] else "stream tick: ensemble only")
                add(kind, round_trip=rt, server=tm["total_ms"], prefill=tm["prefill_ms"], ae=tm["ae_ms"],
                    queue=tm["queue_ms"])
                state, obs = env.step(state, out["action"][None], render=client.needs_images)
                done_calls += 1
                if done_calls >= calls * cycle or env.metrics(state)["done"].all():
                    break
            episode += 1
        # ---- real time: the sim as the robot, on a fixed-rate clock
        state, obs = env.reset(seed)
        client.reset(sim_obs_to_wire(obs), mode="realtime", seed=seed)
        latest = {"action": (low + high) / 2, "t": -1}
        received = []
        sim = {"state": state}

        def tick(t: int) -> None:
            while (m := client.recv(timeout=0)) is not None:
                if m.get("type") == "action":
                    latest.update(action=m["action"], t=m["t"])
                    received.append(m)
            images = t % cycle == cycle - 1  # ahead of the next cycle's prefill (lookahead 1)
            sim["state"], o = env.step(sim["state"], np.asarray(latest["action"])[None], render=images)
            client.send_obs(sim_obs_to_wire(o, images=images))

        loop = RobotLoop(meta["control_hz"])
        loop_stats = loop.run(tick, duration_s=realtime_s)
        rt_stats = client.stop()
        for m in received:
            add("real-time tick (server)", tick=m["timing"]["tick_ms"], queue=m["timing"]["queue_ms"],
                ae=m["timing"]["ae_ms"] if m["ae_call"] else float("nan"))
    env.close()
    table = {row: {k: _summary([x for x in v if np.isfinite(x)]) for k, v in cols.items()}
             for row, cols in rows.items()}
    return {"runtime": runtime.label(), "model": server.metadata["model"], "cycle_length": cycle,
            "control_hz": server.metadata["control_hz"], "warmup_s": warm_s, "calls": calls, "rows": table,
            "realtime": {"duration_s": realtime_s, "executor": rt_stats,
                         "robot_loop": {"ticks": loop_stats.ticks, "overruns": loop_stats.overruns,
                                        "skipped": loop_stats.skipped,
                                        "max_lateness_ms": loop_stats.max_lateness_s * 1e3},
                         "actions_received": len(received)}}


def markdown(res: dict) -> str:
    def f(x):
        return "–" if x is None else f"{x:.2f}"

    lines = [f"Policy server over localhost, {res['model']}, {res['runtime']}, cycle {res['cycle_length']} ticks at "
             f"{res['control_hz']:.0f} Hz. Round trip = client send → reply decoded; server = the server's own "
             f"compute for the call.", "",
             "| call | n | round trip p50 / p99 ms | server p50 / p99 ms | prefill p50 ms | AE (or ensemble) p50 ms |",
             "|---|---|---|---|---|---|"]
    for row, c in res["rows"].items():
        if row.startswith("real-time"):
            continue
        rt, sv = c.get("round_trip", {}), c.get("server", {})
        lines.append(f"| {row} | {rt.get('n', 0)} | {f(rt.get('p50_ms'))} / {f(rt.get('p99_ms'))} | "
                     f"{f(sv.get('p50_ms'))} / {f(sv.get('p99_ms'))} | {f(c['prefill']['p50_ms'])} | "
                     f"{f(c['ae']['p50_ms'])} |")
    ex = res["realtime"]["executor"]
    rl = res["realtime"]["robot_loop"]
    lines += ["", f"Real-time session, {res['realtime']['duration_s']:.1f} s of sim on a {res['control_hz']:.0f} Hz "
              "robot loop (the executor's counters):", "",
              "| ticks | deadline misses | late actions | late prefills | AE calls | AE skipped | achieved AE Hz | "
              "achieved visual Hz | tick p50 / p99 ms | prefill p50 / p99 ms | AE p50 / p99 ms | robot-loop overruns |",
              "|---|---|---|---|---|---|---|---|---|---|---|---|",
              f"| {ex['ticks']} | {ex['deadline_misses']} | {ex['late_actions']} | {ex['prefill_late']} | "
              f"{ex['ae_calls']} | {ex['ae_skipped']} | {ex['achieved_ae_hz']:.1f} | {ex['achieved_visual_hz']:.1f} | "
              f"{f(ex['tick_ms_p50'])} / {f(ex['tick_ms_p99'])} | {f(ex['prefill_ms_p50'])} / "
              f"{f(ex['prefill_ms_p99'])} | {f(ex['ae_ms_p50'])} / {f(ex['ae_ms_p99'])} | {rl['overruns']} |"]
    return "\n".join(lines) + "\n"


def main(argv: Sequence[str] | None = None) -> dict:
    from favla.cache import enable_compilation_cache

    argv_list = list(sys.argv[1:] if argv is None else argv)
    p = argparse.ArgumentParser(prog="python -m favla.bench.serve", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    p.add_argument("--checkpoint", default=None, help="default: the tiny demo checkpoint (built once)")
    p.add_argument("--calls", type=int, default=60, help="openpi calls, and visual cycles of streaming ticks")
    p.add_argument("--realtime-s", type=float, default=5.0, help="seconds of the real-time session")
    p.add_argument("--n-max", type=int, default=None)
    p.add_argument("--static-n", type=int, default=None)
    p.add_argument("--json", default="runs/bench_serve/serve.json")
    args = p.parse_args(argv_list)
    enable_compilation_cache()
    ckpt = args.checkpoint
    if ckpt is None:
        from favla.demo import build_tiny_checkpoint

        ckpt = str(build_tiny_checkpoint("runs/bench_serve/tiny", log=lambda m: None)["checkpoint"])
    from favla.bench import git_commit, host_info
    from favla.policy import report

    res = run(ckpt, calls=args.calls, realtime_s=args.realtime_s, n_max=args.n_max, static_n=args.static_n)
    res.update(command=shlex.join(["python", "-m", "favla.bench.serve", *argv_list]), commit=git_commit(),
               machine=host_info(), checkpoint=ckpt,
               date=datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"))
    md = markdown(res)
    out = pathlib.Path(args.json)
    out.parent.mkdir(parents=True, exist_ok=True)
    report.write_json(out, res)
    m = res["machine"]
    head = (f"## favla.bench.serve\n\n`{res['command']}` at commit {res['commit']}, {res['date']}, on "
            f"{m.get('cpu_model')} ({m.get('cpus')} CPUs, shared with other jobs), JAX on the CPU.\n\n")
    report.write_text_atomic(out.with_suffix(".md"), head + md)
    print(md)
    print(f"wrote {out} (+ .md)")
    return res


if __name__ == "__main__":
    main()
