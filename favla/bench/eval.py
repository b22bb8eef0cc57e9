"""Benchmark of closed-loop evaluation throughput (not a test): episodes per minute and the policy's share of wall time.

    python -m favla.bench.eval --model favla_tiny --trials 100 --num-worlds 25 \\
        --json experiments/results/bench_eval_cpu.json

Runs ``--trials`` episodes per setting (static n=1 and adaptive N_max=4 by default) on the sim's CPU backend with
rendering, every episode for the FULL step budget (``env.max_episode_steps`` unless ``--max-steps``; early
termination off, so every setting does the same work whatever the weights do). Policy weights: ``--checkpoint DIR``
(a trained checkpoint) or ``--model NAME`` (random weights, unit norm stats: compute does not depend on training).
Compile time is measured separately (warm-up) and excluded from the throughput. Reports per setting: episodes/min,
wall / policy / env seconds, policy share, and the mean latency of a prefill, an AE step (denoise + ensemble), an
ensemble-only step and the observation transform (batch of ``--num-worlds`` worlds). Writes JSON + markdown with
the command, commit, machine and date.
"""

from __future__ import annotations

import argparse
import datetime
import os
import pathlib
import sys
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402

from sim_tasks.core import positive_int  # noqa: E402


def random_parts(model_name: str, seed: int = 0):
    """PolicyParts with randomly initialized weights and unit normalization (for compute benchmarks)."""
    import jax

    from favla.data.normalize import KeyStats, NormStats
    from favla.models import config as mcfg
    from favla.models import model as fmodel
    from favla.policy.loading import PolicyParts, policy_model

    cfg = mcfg.get_model_config(model_name)
    params = fmodel.init_params(cfg, jax.random.PRNGKey(seed))  # eager: compiling init is slower than running it

    def ks(d):
        return KeyStats(np.zeros(d, np.float32), np.ones(d, np.float32), -np.ones(d, np.float32),
                        np.ones(d, np.float32), 1)

    stats = NormStats({"state": ks(cfg.state_dim), "actions": ks(cfg.action_dim), "force": ks(cfg.force_dim)})
    return PolicyParts(params, cfg, stats, None, policy_model(cfg))


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(prog="python -m favla.bench.eval", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    g = p.add_mutually_exclusive_group()
    g.add_argument("--checkpoint", default=None)
    g.add_argument("--model", default="favla_tiny", help="model config name for random weights")
    p.add_argument("--task", default="gear")
    p.add_argument("--trials", type=int, default=100)
    p.add_argument("--num-worlds", type=int, default=25)
    p.add_argument("--settings", nargs="+", default=["static:1", "adaptive:4"],
                   help="static:N / adaptive:NMAX entries")
    p.add_argument("--cycle-length", type=int, default=None, help="default min(8, H/2)")
    p.add_argument("--max-steps", type=int, default=None)
    p.add_argument("--image-size", type=int, default=None, help="render size (default: the model's)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--sim-threads", type=positive_int, default=1,
                   help="threads that step and render a batch's worlds (favla.evaluate --sim-threads)")
    p.add_argument("--json", default="experiments/results/bench_eval_cpu.json")
    args = p.parse_args(argv)

    from favla.cache import enable_compilation_cache

    enable_compilation_cache()
    import sim_tasks
    from favla.evaluate import git_commit, machine_info, make_settings, rollout_batch
    from favla.policy import report
    from favla.policy.config import default_cycle_length
    from favla.policy.loading import load_policy_parts

    parts = load_policy_parts(args.checkpoint) if args.checkpoint else random_parts(args.model, args.seed)
    cfg = parts.model_cfg
    cycle = args.cycle_length or default_cycle_length(cfg.action_horizon)
    static_n = [int(s.split(":")[1]) for s in args.settings if s.startswith("static:")]
    adaptive = [int(s.split(":")[1]) for s in args.settings if s.startswith("adaptive:")]
    if adaptive and not cfg.has_variance_head:
        raise SystemExit(f"{cfg.name} has no variance head: drop the adaptive settings")
    settings = make_settings(static_n, adaptive, cycle_length=cycle, seed=args.seed)
    size = args.image_size or cfg.image_size
    nw = min(args.num_worlds, args.trials)
    batches = [min(nw, args.trials - i) for i in range(0, args.trials, nw)]
    envs = {b: sim_tasks.make_env(args.task, num_worlds=b, backend="cpu", image_size=size, num_threads=args.sim_threads)
            for b in set(batches)}
    results = {}
    for st in settings:
        pols = {b: parts.make(st.runtime, instruction=envs[b].instruction, action_limits=envs[b].action_limits)
                for b in envs}
        wall = pol = env_s = compile_s = 0.0
        steps = 0
        lat = {"prefill": [], "ae_step": [], "act_step": [], "obs": []}
        for j, b in enumerate(batches):
            t0 = time.perf_counter()
            res = rollout_batch(envs[b], pols[b], seed=args.seed + j, max_steps=args.max_steps, stop_when_done=False)
            compile_s += res["compile_s"]
            wall += time.perf_counter() - t0 - res["compile_s"]
            pol += res["policy_wall_s"]
            env_s += res["env_wall_s"]
            steps += res["num_steps"] * b
            for r in res["records"]:
                lat["prefill"].append(r.prefill_wall_s)
                k = r.steps
                called = r.call_mask[:, :k].any(0)
                lat["ae_step"].extend(r.step_wall_s[:k][called].tolist())
                lat["act_step"].extend(r.step_wall_s[:k][~called].tolist())
                lat["obs"].extend(r.obs_wall_s[:k].tolist())
            print(f"[{st.label}] batch {j}: {b} worlds x {res['num_steps']} steps, "
                  f"{time.perf_counter() - t0:.1f}s (policy {res['policy_wall_s']:.1f}s, env {res['env_wall_s']:.1f}s)",
                  flush=True)
        results[st.label] = {
            "episodes": args.trials, "world_steps": steps, "wall_s": wall, "policy_s": pol, "env_s": env_s,
            "other_s": wall - pol - env_s, "compile_s": compile_s,
            "episodes_per_min": 60 * args.trials / wall, "policy_share": pol / wall, "env_share": env_s / wall,
            "latency_ms": {k: 1e3 * float(np.mean(v)) if v else None for k, v in lat.items()},
            "policy_ms_per_episode": 1e3 * pol / args.trials,
        }
        print(f"[{st.label}] {results[st.label]['episodes_per_min']:.1f} episodes/min, policy share "
              f"{100 * results[st.label]['policy_share']:.1f}%", flush=True)
    out = {
        "command": "python -m favla.bench.eval " + " ".join(sys.argv[1:] if argv is None else argv),
        "commit": git_commit(), "machine": machine_info(), "loadavg_at_end": list(os.getloadavg()),
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "model": cfg.name, "weights": args.checkpoint or "random init", "task": args.task, "image_size": size,
        "sim_threads": args.sim_threads, "trials": args.trials, "num_worlds": nw, "cycle_length": cycle,
        "full_length_episodes": True,
        "max_steps": args.max_steps or envs[batches[0]].max_episode_steps, "results": results,
    }
    header = ["setting", "episodes/min", "wall s", "policy s", "env s", "policy share", "prefill ms",
              "AE step ms", "ensemble-only step ms", "obs transform ms", "warm-up s (compile + C+1 steps)"]
    rows = []
    for k, r in results.items():
        L = r["latency_ms"]
        rows.append([k, f"{r['episodes_per_min']:.1f}", f"{r['wall_s']:.0f}", f"{r['policy_s']:.1f}",
                     f"{r['env_s']:.0f}", f"{100 * r['policy_share']:.1f}%",
                     *[f"{L[x]:.2f}" if L[x] is not None else "-" for x in ("prefill", "ae_step", "act_step", "obs")],
                     f"{r['compile_s']:.1f}"])
    md = (f"# Evaluation throughput on CPU ({cfg.name}, {out['weights']})\n\n"
          f"{args.trials} episodes of {out['max_steps']} control steps per setting (full length, no early stop), "
          f"task {args.task}, {nw} worlds per batch, {size}px rendering "
          f"(MuJoCo C + EGL, `sim_tasks.render.BatchRenderer`), "
          f"{args.sim_threads} sim thread{'s' * (args.sim_threads > 1)}, visual cycle {cycle}.\n\n"
          + report.markdown_table(header, rows)
          + f"\nLatencies are per control step for the whole batch of {nw} worlds.\n\n"
          f"Command: `{out['command']}` — commit {out['commit']}, {out['date']}, {out['machine']['platform']}, "
          f"{out['machine']['cpus']} CPUs, load average {out['loadavg_at_end'][1]:.1f} (5 min) at the end: the CPUs "
          f"were shared with other jobs while measured.\n")
    path = pathlib.Path(args.json)
    report.write_json(path, out)
    report.write_text_atomic(path.with_suffix(".md"), md)
    print(md)
    return out


if __name__ == "__main__":
    main()
