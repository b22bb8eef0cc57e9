"""Closed-loop batched evaluation of a trained policy in the sim, over inference settings.

    python -m favla.evaluate --config gear --checkpoint DIR --trials 100 --static-n 1 2 4 --n-max 2 4 8 --json OUT

Settings (the flags of ``favla.view`` and the ``experiments`` scripts, which take one value each): every value of ``--static-n`` gives a
STATIC setting with n = that many AE calls per visual cycle (``static n=1`` is plain chunked execution; default 1);
every value of ``--n-max`` gives a FORCE-ADAPTIVE setting with that N_max (default: N_max = min(4, cycle length) for
a model with a variance head, none otherwise). ``--static-n`` / ``--n-max`` with no values leave that kind out.
Values above the cycle length are rejected (at most one AE call per control step; the cycle is min(8, H/2) unless
``--cycle-length`` says otherwise: 4 for the tiny models' H = 8). ``--ensemble act newest cycles none`` evaluates every
setting under each temporal-ensemble mode (``favla.policy.ensemble``; default ``act``, ``--no-ensemble`` = ``none``). A sweep over N_max: ``--static-n --n-max 1 2 4 8`` (``experiments.n_max_sweep`` tabulates and plots one).

Episodes: trials are split into batches of ``--num-worlds`` worlds; batch j resets the env with seed
``--seed + j``, so every setting and every checkpoint sees exactly the same randomized initial states. The per-cycle
noise stream is seeded from the same numbers (per setting, identical across settings).

Per setting it reports: success rate with the 95% Wilson interval, mean ± std of the per-trial peak contact force
(N), safety-stop rate, failure reasons, mean AE calls per visual cycle (cycles until the episode ended), policy
compute per episode (batch policy wall time / worlds) and throughput. Outputs: ``OUT`` (JSON), ``OUT`` with suffix
``.md`` (markdown table), ``<stem>_success.png``, ``<stem>_peak_force.png`` and, with ``--trace``, the
frequency-trace figure ``<stem>_trace.png`` + its data ``<stem>_trace.json`` (first world of the first adaptive
setting).
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import os
import pathlib
import shlex
import sys
import time
from typing import Any, Callable, Sequence

import numpy as np
from jaxtyping import Float

# Headless rendering (the sim renders camera images with MuJoCo's EGL backend; set before mujoco is imported).
os.environ.setdefault("MUJOCO_GL", "egl")

from favla.policy import report  # noqa: E402
from favla.policy.config import (  # noqa: E402
    DEFAULT_ENSEMBLE, ENSEMBLE_MODES, FORCE_MASKS, RuntimeConfig, calls_per_cycle_error, default_cycle_length)
from favla.policy.record import stack_cycles  # noqa: E402
from favla.policy.stats import summarize_setting  # noqa: E402
from favla.xla_options import DEFAULT_PRESET, PRESETS, preset_arg  # noqa: E402
from sim_tasks.cli import add_variant_argument, positive_int, scene_error  # noqa: E402
from sim_tasks.core import int_at_least  # noqa: E402


@dataclasses.dataclass(frozen=True)
class Setting:
    """One inference setting: a label and the runtime config."""

    label: str
    runtime: RuntimeConfig


def make_settings(
    static_n: Sequence[int] = (1,),
    adaptive_n_max: Sequence[int] = (),
    *,
    cycle_length: int = 8,
    execution_horizon: int | None = None,
    ensemble: str | Sequence[str] = DEFAULT_ENSEMBLE,
    ensemble_m: float = 0.01,
    seed: int = 0,
    compiler_options: str = DEFAULT_PRESET,
    on_unsafe: str = "raise",
    force_mask: str = "none",
) -> list[Setting]:
    """Static settings for each n in ``static_n`` then adaptive settings for each N_max in ``adaptive_n_max``, each
    under every temporal-ensemble mode in ``ensemble`` (``RuntimeConfig.ensemble``; labels name the mode unless it
    is the default ``DEFAULT_ENSEMBLE``, e.g. ``static n=4 [ens=cycles]``). ``on_unsafe``: ``RuntimeConfig.on_unsafe`` (the
    evaluate CLI passes ``"hold"`` by default: an unsafe step is counted, not the end of the evaluation).
    ``force_mask``: ``RuntimeConfig.force_mask`` (an intervention: labels then name it, ``static n=1 [force=history]``)."""
    modes = (ensemble,) if isinstance(ensemble, str) else tuple(ensemble)
    out = []
    for mode in modes:
        common = dict(cycle_length=cycle_length, execution_horizon=execution_horizon, ensemble=mode,
                      ensemble_m=ensemble_m, seed=seed, compiler_options=compiler_options, on_unsafe=on_unsafe,
                      force_mask=force_mask)
        tags = ([] if mode == DEFAULT_ENSEMBLE else [f"ens={mode}"]) + ([] if force_mask == "none" else
                                                                       [f"force={force_mask}"])
        tag = f" [{', '.join(tags)}]" if tags else ""
        for n in static_n:
            rc = RuntimeConfig(mode="static", static_n=int(n), n_max=max(1, min(int(n), cycle_length)), **common)
            out.append(Setting(f"static n={n}{tag}", rc))
        for n_max in adaptive_n_max:
            rc = RuntimeConfig(mode="adaptive", n_max=int(n_max), **common)
            out.append(Setting(f"adaptive N_max={n_max}{tag}", rc))
    return out


# ---------------------------------------------------------------------------------------------------- rollouts
def per_frame_force(force: np.ndarray, count: np.ndarray) -> np.ndarray:
    """The newest valid F/T sample of each world this frame (zeros where none arrived): [b, 6]."""
    idx = np.maximum(np.asarray(count) - 1, 0)
    latest = np.take_along_axis(np.asarray(force), idx[:, None, None], axis=1)[:, 0]
    return np.where((np.asarray(count) > 0)[:, None], latest, 0.0).astype(np.float32)


def rollout_batch(env, policy, *, seed: int, max_steps: int | None = None, trace: bool = False,
                  progress: Callable[[int, int], None] | None = None, stop_when_done: bool = True,
                  render_every_step: bool = False) -> dict[str, Any]:
    """Run one batch of episodes (all worlds of ``env``) to the end; returns per-world results.

    The env renders only the frames whose images the policy reads (``policy.needs_images``: a visual cycle's first
    step), the same results at a fraction of the rendering; ``render_every_step`` renders every frame.

    Worlds that finished keep receiving (ignored) actions until every world is done or ``max_steps`` is reached:
    the env latches metrics at the first terminal event. Returns metrics (numpy [b] each), ``steps`` [b] (control
    steps until done), ``ae_calls_per_cycle`` [b] (mean scheduled n_t over the cycles that started before the world was done), ``ae_calls_per_episode`` [b],
    ``policy_wall_s``/``env_wall_s`` (whole batch) and, with ``trace``, per-step force / ν̃ / n arrays. Under the
    ``disturb`` variant, ``disturbance`` is one ``sim_tasks.core.disturbance_record`` per world, read from the env's
    ``info["disturb"]`` at the end (kind, contact and start step, duration, force or offset vector; ``applied``: it
    started within the world's ``steps``).
    """
    T = int(max_steps if max_steps is not None else env.max_episode_steps)
    if T < 1:
        raise ValueError(f"rollout_batch: max_steps must be >= 1, got {T}")
    t_env = time.perf_counter()
    state, obs = env.reset(seed)
    env_wall = time.perf_counter() - t_env
    compile_s = 0.0
    if not getattr(policy, "_warm", False):
        # Compile outside the timed episode: policy compute per episode should not include XLA compile time.
        compile_s = policy.warmup(obs)
        policy._warm = True
    policy.reset(obs, episode_seed=seed)
    b = np.asarray(obs["state"]).shape[0]
    done_at = np.full(b, T, np.int64)
    forces, counts, frame_latest = [], [], []
    for t in range(T):
        if trace:
            forces.append(np.asarray(obs["force"]).copy())
            counts.append(np.asarray(obs["force_count"]).copy())
            frame_latest.append(per_frame_force(obs["force"], obs["force_count"]))
        action = policy.step(obs)
        t0 = time.perf_counter()
        state, obs = env.step(state, action, render=render_every_step or getattr(policy, "needs_images", True))
        m = env.metrics(state)
        done = np.asarray(m["done"])
        env_wall += time.perf_counter() - t0
        done_at = np.where(done & (done_at == T), t + 1, done_at)
        if progress is not None:
            progress(t + 1, T)
        if stop_when_done and done.all():
            break
    metrics = {k: np.asarray(v) for k, v in env.metrics(state).items()}
    events = np.zeros(b, np.int64)  # per world: steps the runtime held instead of an unsafe action
    for e in getattr(policy, "safety_events", []):
        if e.step < done_at[e.world]:
            events[e.world] += 1
    steps = np.minimum(done_at, t + 1)
    cyc = stack_cycles(policy.records)
    # AE calls per cycle = the scheduled n_t (the frequency ratio), averaged over the cycles that started while the
    # world was running; the calls actually executed (a cycle cut short by the episode end runs fewer) are counted
    # separately per episode.
    started = cyc["cycle_start"][:, None] < steps[None, :]  # [K, b]
    ae_per_cycle = (cyc["cycle_n"] * started).sum(0) / np.maximum(started.sum(0), 1)
    executed = (cyc["ae_call"] & (cyc["step"][:, None] < steps[None, :])).sum(0)
    out = {
        "metrics": metrics,
        "steps": steps,
        "ae_calls_per_cycle": ae_per_cycle.astype(np.float64),
        "ae_calls_per_episode": executed.astype(np.int64),
        "safety_events": events,
        "input_flags": np.asarray(getattr(policy, "input_flags", np.zeros(b)), np.int64),
        "policy_wall_s": policy.policy_wall_s,
        "env_wall_s": env_wall,
        "num_steps": t + 1,
        "compile_s": compile_s,
        "records": policy.records,
    }
    dist = getattr(env, "disturbance", None)
    if dist is not None:
        from sim_tasks.core import disturbance_record

        drawn = env.privileged(state)["info"]["disturb"]
        out["disturbance"] = [disturbance_record(dist, drawn, w, int(steps[w])) for w in range(b)]
    if trace:
        out["trace"] = {
            "force_raw": np.stack(forces, 1),  # [b, T, 7, 6]
            "force_count": np.stack(counts, 1),  # [b, T]
            "force_frame": np.stack(frame_latest, 1),  # [b, T, 6]
            "nu": cyc["nu"].T, "n": cyc["n"].T, "ae_call": cyc["ae_call"].T, "actions": cyc["actions"].transpose(1, 0, 2),
        }
    return out


def trace_for_world(result: dict, world: int = 0, *, label_cfg) -> dict[str, np.ndarray]:
    """The frequency-trace data of one world: time, per-frame force, the future force variance computed from the
    recorded force (the training label's formula, ``favla.data.labels``), and the predicted ν̃ / n per step.

    ``result``: from ``rollout_batch(..., trace=True)``. ``label_cfg``: the label settings the checkpoint was trained
    with, ``PolicyParts.label_config()`` (window W = its horizon, its sigma), so the trace shows what ν̃ was trained
    to predict."""
    from favla.data import labels as L

    if "trace" not in result:
        raise ValueError("trace_for_world: result has no trace; run rollout_batch(..., trace=True)")
    b = len(result["steps"])
    if not 0 <= world < b:
        raise ValueError(f"trace_for_world: world {world} out of range; the result has {b} worlds")
    tr = result["trace"]
    T = int(result["steps"][world])
    force, count = tr["force_raw"][world, :T], tr["force_count"][world, :T]
    raw = L.raw_variance(force, count, window=label_cfg.window, weights=label_cfg.weights,
                         sensor_rate=label_cfg.sensor_rate)
    sigma = label_cfg.sigma if label_cfg.sigma is not None else 2.0
    label = np.tanh(np.sqrt(L.ema(raw, label_cfg.alpha)) / sigma)
    return {
        "time": np.arange(T) / 30.0,
        "force": tr["force_frame"][world, :T],
        "future_variance_raw": raw,
        "future_variance": label,
        "nu": tr["nu"][world, :T],
        "n": tr["n"][world, :T],
        "ae_call": tr["ae_call"][world, :T],
    }


def evaluate_setting(make_env: Callable[[int], Any], make_policy: Callable[[RuntimeConfig, Any], Any],
                     setting: Setting, *, trials: int, num_worlds: int, seed: int, max_steps: int | None = None,
                     trace: bool = False, log: Callable[[str], None] = print, stop_when_done: bool = True
                     ) -> dict[str, Any]:
    """Evaluate one setting on ``trials`` episodes (batches of ``num_worlds``, seeds ``seed + j``).
    ``stop_when_done=False`` runs every batch for the full step budget (benchmarks: fixed work per episode)."""
    for name, v in (("trials", trials), ("num_worlds", num_worlds)):
        if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v < 1:
            raise ValueError(f"evaluate_setting: {name} must be an integer >= 1, got {v!r}")
    per = {k: [] for k in ("success", "peak_force", "safety_stop", "failure_reason", "ae", "ae_ep", "pol", "steps",
                           "unsafe", "flags")}
    disturbances: list[dict] = []  # the disturb variant: one disturbance_record per trial, in trial order
    traces = None
    wall0 = time.perf_counter()
    pol_wall = env_wall = compile_s = 0.0
    j = 0
    envs: dict[int, Any] = {}
    policies: dict[int, Any] = {}
    failure_names: list[str] = []
    while sum(len(x) for x in per["success"]) < trials:
        b = min(num_worlds, trials - sum(len(x) for x in per["success"]))
        if b not in envs:
            envs[b] = make_env(b)
            policies[b] = make_policy(setting.runtime, envs[b])
        env, policy = envs[b], policies[b]
        failure_names = list(env.failure_reasons)
        t0 = time.perf_counter()
        res = rollout_batch(env, policy, seed=seed + j, max_steps=max_steps, trace=trace and j == 0,
                            stop_when_done=stop_when_done)
        m = res["metrics"]
        per["success"].append(m["success"].astype(bool))
        per["peak_force"].append(m["peak_force"].astype(np.float64))
        per["safety_stop"].append(m["safety_stop"].astype(bool))
        per["failure_reason"].append(m["failure_reason"].astype(int))
        per["ae"].append(res["ae_calls_per_cycle"])
        per["ae_ep"].append(res["ae_calls_per_episode"])
        per["pol"].append(np.full(b, res["policy_wall_s"] / b))
        per["steps"].append(res["steps"])
        per["unsafe"].append(res["safety_events"])
        per["flags"].append(res["input_flags"])
        disturbances += res.get("disturbance", [])
        pol_wall += res["policy_wall_s"]
        env_wall += res["env_wall_s"]
        compile_s += res["compile_s"]
        if trace and j == 0:
            traces = res
        log(f"  [{setting.label}] batch {j}: {b} episodes, {int(m['success'].sum())} successes, "
            f"{res['num_steps']} steps, {time.perf_counter() - t0:.1f}s (policy {res['policy_wall_s']:.1f}s)")
        j += 1
    cat = {k: np.concatenate(v) for k, v in per.items()}
    wall = time.perf_counter() - wall0 - compile_s  # throughput excludes the one-off compile
    summary = summarize_setting(
        success=cat["success"], peak_force=cat["peak_force"], safety_stop=cat["safety_stop"],
        failure_reason=cat["failure_reason"], failure_names=failure_names, ae_calls_per_cycle=cat["ae"],
        policy_s_per_episode=cat["pol"], episode_steps=cat["steps"],
    )
    summary.update({
        "runtime": dataclasses.asdict(setting.runtime),
        "wall_s": wall, "policy_wall_s": pol_wall, "env_wall_s": env_wall, "compile_s": compile_s,
        "ae_calls_per_episode_mean": float(np.mean(cat["ae_ep"])),
        # the runtime's safety contract (RuntimeConfig.on_unsafe="hold"): steps it held instead of an unsafe
        # action, and steps whose inputs lay beyond flag_input_z training std
        "policy_unsafe_steps": int(cat["unsafe"].sum()),
        "policy_input_flag_steps": int(cat["flags"].sum()),
        "policy_share": pol_wall / wall if wall > 0 else float("nan"),
        "episodes_per_min": 60.0 * trials / wall if wall > 0 else float("nan"),
        "per_trial": {"success": cat["success"], "peak_force": cat["peak_force"],
                      "failure_reason": cat["failure_reason"], "steps": cat["steps"],
                      "ae_calls_per_cycle": cat["ae"], "ae_calls_per_episode": cat["ae_ep"],
                      "policy_unsafe_steps": cat["unsafe"]},
        "failure_code_names": failure_names,  # per_trial.failure_reason's codes by name (0 = "none")
    })
    if disturbances:
        summary["per_trial"]["disturbance"] = disturbances
        summary["disturbance"] = disturbance_summary(disturbances, cat["success"])
    return {"summary": summary, "trace_result": traces}


def disturbance_summary(records: Sequence[dict], success: Sequence[bool]) -> dict[str, Any]:
    """Success split by whether each trial's disturbance fired within its episode (``records``: one
    ``sim_tasks.core.disturbance_record`` per trial, ``success`` bool[trials]): ``applied`` / ``not_applied``
    trial counts and their success rates (None for an empty group)."""
    applied = np.array([bool(r["applied"]) for r in records])
    ok = np.asarray(success, bool)

    def rate(mask):
        return float(ok[mask].mean()) if mask.any() else None

    return {"kind": records[0]["kind"], "applied": int(applied.sum()), "not_applied": int((~applied).sum()),
            "success_rate_applied": rate(applied), "success_rate_not_applied": rate(~applied)}


# ---------------------------------------------------------------------------------------------------- checkpoint glue
def policy_factory(checkpoint: str | os.PathLike, *, step: int | None = None, instruction: str | None = None):
    """(make_policy(runtime_cfg, env), loaded) for a checkpoint; the model is loaded and traced once."""
    from favla.policy.loading import load_policy_parts

    parts = load_policy_parts(checkpoint, step=step)

    def make_policy(rc: RuntimeConfig, env):
        return parts.make(rc, instruction=instruction or env.instruction, action_limits=env.action_limits,
                          hold_action=sim_hold_action)

    return make_policy, parts


def sim_hold_action(raw_obs: dict, last_safe: Float[np.ndarray, "b a"]) -> Float[np.ndarray, "b a"]:
    """What a sim world executes instead of an unsafe action: no motion (the pose actions are deltas) and the
    gripper width it has now (``sim_tasks.robot``: action 6 commands the width that state 6 reads)."""
    hold = np.zeros_like(np.asarray(last_safe, np.float32))
    hold[:, 6] = np.asarray(raw_obs["state"], np.float32)[:, 6]
    return hold


def git_commit() -> str:
    from favla.bench import git_commit as commit

    return commit() or "unknown"


def machine_info() -> dict:
    """The evaluating machine (``favla.bench.host_info``)."""
    from favla.bench import host_info

    return host_info()


def resolve_checkpoint(config: str | None, checkpoint: str | None, task: str | None, *, prog: str
                       ) -> tuple[str, str | None]:
    """``(checkpoint, task)`` from the CLIs' ``--config`` / ``--checkpoint`` / ``--task``: a config names where
    ``python -m favla.train --config NAME`` writes (./checkpoints/NAME by default) and its task; explicit flags win.
    Exits with the command that trains the missing checkpoint."""
    check_task(task, prog)
    if config is not None:
        import configs
        from favla.training.config import ConfigError

        try:
            tc = configs.get_config(config)
        except ConfigError as e:
            raise SystemExit(f"{prog}: --{e}") from None
        task = task or tc.task
        if checkpoint is None:
            checkpoint = str(tc.resolved_checkpoint_dir)
            if not pathlib.Path(checkpoint).is_dir():
                raise SystemExit(f"{prog}: config {config!r} has no checkpoint at {checkpoint}; train it with "
                                 f"`python -m favla.train --config {config}` or give --checkpoint DIR")
    if checkpoint is None:
        raise SystemExit(f"{prog}: give --checkpoint DIR or --config NAME")
    return checkpoint, task


def trained_on(checkpoint: str | os.PathLike, step: int | None = None) -> tuple[int, dict | None]:
    """(the step read, the machine that trained ``checkpoint``: None for checkpoints written before it was
    recorded)."""
    from favla.training.checkpoint import read_config

    step, stored = read_config(checkpoint, step)
    return step, stored.get("trained_on")


def run_evaluation(
    *, checkpoint: str | os.PathLike, settings: Sequence[Setting], task: str | None = None, trials: int = 100,
    num_worlds: int = 25, seed: int = 0, backend: str = "cpu", image_size: int | None = None, sim_threads: int = 1,
    variant: str = "default", max_steps: int | None = None, trace: bool = False, out_json: str | os.PathLike | None,
    title: str | None = None, log: Callable[[str], None] = print, step: int | None = None,
    make_env: Callable[[int], Any] | None = None, command: str | None = None,
) -> dict[str, Any]:
    """Evaluate ``checkpoint`` under every setting; write JSON / markdown / plots when ``out_json`` is given.

    The JSON records what reproduces it: the checkpoint step read, the task, scene variant, trials, seed, step cap
    and ``command`` (the CLI's command line) next to the commit and the evaluating / training machines."""
    import sim_tasks

    make_policy, parts = policy_factory(checkpoint, step=step)
    task = task or parts.task
    size = image_size or parts.image_size
    if make_env is None:
        def make_env(b: int):
            return sim_tasks.make_env(task, num_worlds=b, backend=backend, image_size=size, variant=variant,
                                      num_threads=sim_threads)
    log(f"evaluate {checkpoint} ({parts.model_name}) on {task}: {trials} trials x {len(settings)} settings, "
        f"{num_worlds} worlds/batch, seed {seed}")
    results: dict[str, dict] = {}
    trace_data = None
    for s in settings:
        r = evaluate_setting(make_env, make_policy, s, trials=trials, num_worlds=num_worlds, seed=seed,
                             max_steps=max_steps, trace=trace and s.runtime.mode == "adaptive" and trace_data is None,
                             log=log)
        results[s.label] = r["summary"]
        if r["trace_result"] is not None:
            trace_data = trace_for_world(r["trace_result"], 0, label_cfg=parts.label_config())
        sm = r["summary"]
        log(f"  {s.label}: success {report.fmt_rate(sm)}, peak force {report.fmt_force(sm)} N, "
            f"AE calls/cycle {sm['ae_calls_per_cycle_mean']:.2f}, {sm['episodes_per_min']:.1f} episodes/min")
    step_read, trainer_machine = trained_on(checkpoint, step)
    out = {
        "task": task, "variant": variant, "checkpoint": str(checkpoint), "step": step_read, "model": parts.model_name,
        "trials": trials, "num_worlds": num_worlds, "seed": seed, "max_steps": max_steps, "backend": backend,
        "sim_threads": sim_threads, "image_size": size, "command": command, "commit": git_commit(),
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "machine": machine_info(), "trained_on": trainer_machine, "settings": results,
    }
    if variant == "disturb":  # the distribution every trial's disturbance was drawn from (per_trial has each one)
        from sim_tasks.core import disturbance_of
        from sim_tasks.tasks import get_spec

        out["disturbance"] = disturbance_of(get_spec(task), variant).describe()
    table = report.settings_table(results)
    out["markdown"] = table
    if out_json is not None:
        out_json = pathlib.Path(out_json)
        stem = out_json.with_suffix("")
        # A previous evaluation's files at this path go first: a plot that fails below must leave no older plot
        # beside the new JSON looking current.
        for old in output_paths(out_json):
            old.unlink(missing_ok=True)
        report.write_json(out_json, out)
        cap = f", episodes capped at {max_steps} control steps (unfinished: cut by the cap)" if max_steps else ""
        head = (f"## {title or f'{task}: {parts.model_name}'}\n\n{trials} trials per setting, seed {seed}, "
                f"checkpoint step {step_read}{cap}.\n\n")
        report.write_text_atomic(out_json.with_suffix(".md"), head + table)
        report.plot_success(results, f"{stem}_success.png", title=f"{task}: success rate (95% Wilson CI)")
        report.plot_peak_force(results, f"{stem}_peak_force.png", title=f"{task}: average peak contact force")
        if trace_data is not None:
            report.plot_frequency_trace(trace_data, f"{stem}_trace.png", title=f"{task}: adaptive frequency trace")
            report.write_json(f"{stem}_trace.json", trace_data)
    out["trace"] = trace_data
    return out


def output_paths(out_json: str | os.PathLike) -> list[pathlib.Path]:
    """Every file an evaluation writes for ``--json OUT``: OUT, OUT.md and the ``<stem>_*.png`` / trace files."""
    out_json = pathlib.Path(out_json)
    stem = out_json.with_suffix("")
    return [out_json, out_json.with_suffix(".md"), *(pathlib.Path(f"{stem}{s}") for s in
            ("_success.png", "_peak_force.png", "_trace.png", "_trace.json"))]


class _Removed(argparse.Action):
    """A flag that was renamed: fail with the new spelling instead of argparse's bare "unrecognized arguments"."""

    def __init__(self, option_strings, dest, hint: str = "", **kw):
        super().__init__(option_strings, dest, **kw)
        self.hint = hint

    def __call__(self, parser, namespace, values, option_string=None):
        parser.error(f"{option_string} was removed: {self.hint}")


def check_task(task: str | None, prog: str) -> None:
    """Exit with the known names for an unknown ``--task`` (before any checkpoint is loaded)."""
    from sim_tasks.tasks import TASK_NAMES

    if task is not None and task not in TASK_NAMES:
        raise SystemExit(f"{prog}: --task {task!r} unknown; expected one of {', '.join(TASK_NAMES)}")


def ensemble_modes(args: argparse.Namespace) -> tuple[str, ...]:
    """The ensemble modes of ``--ensemble`` / ``--no-ensemble`` (exits when both disagree)."""
    if args.no_ensemble and args.ensemble not in (None, ["none"]):
        raise SystemExit(f"evaluate: --no-ensemble is --ensemble none; it contradicts --ensemble {' '.join(args.ensemble)}")
    if args.no_ensemble:
        return ("none",)
    return tuple(dict.fromkeys(args.ensemble)) if args.ensemble else (DEFAULT_ENSEMBLE,)


def nonnegative_float(text: str) -> float:
    """argparse ``type``: a finite number >= 0 (``nan`` and ``inf`` are refused by argparse, naming the flag)."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a finite number >= 0, got {text!r}") from None
    if not (0 <= v < float("inf")):
        raise argparse.ArgumentTypeError(f"expected a finite number >= 0, got {text!r}")
    return v


image_size_arg = int_at_least(8, "pixels")  # argparse type of --image-size: the renderer's smallest frame is 8 px


def warn_task_mismatch(checkpoint_task: str, task: str, prog: str) -> None:
    """Say when a checkpoint is run on a task it was not trained for (a --task override): allowed, but its
    results are then not the checkpoint's own task's."""
    if task != checkpoint_task:
        print(f"{prog}: warning: the checkpoint was trained on {checkpoint_task!r}; running it on {task!r} (--task)",
              file=sys.stderr)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m favla.evaluate", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog=__doc__.split("\n\n", 1)[1])
    p.add_argument("--config", default=None, help="training config name (configs.get_config); gives the task and "
                   "the default checkpoint dir")
    p.add_argument("--checkpoint", default=None, help="checkpoint directory (default: where the config trains to, "
                   "./checkpoints/<config> unless it sets checkpoint_dir)")
    p.add_argument("--step", type=int, default=None, help="checkpoint step (default: latest)")
    p.add_argument("--task", default=None, help="sim task (default: the checkpoint's training task)")
    p.add_argument("--trials", type=positive_int, default=100, help="seeded episodes per setting (default: 100)")
    p.add_argument("--num-worlds", type=positive_int, default=25, help="worlds per batched rollout")
    p.add_argument("--static-n", type=positive_int, nargs="*", default=None,
                   help="static settings: n AE calls per cycle, one setting per value (default: 1)")
    p.add_argument("--n-max", type=positive_int, nargs="*", default=None,
                   help="force-adaptive settings: N_max, one setting per value (default: min(4, cycle length) where "
                        "the model has a variance head)")
    for old, hint in (("--adaptive", "the adaptive settings are --n-max's values now"),
                      ("--adaptive-n-max", "give the N_max values to --n-max (and the static n to --static-n)")):
        p.add_argument(old, nargs="*", action=_Removed, hint=hint, help=argparse.SUPPRESS)
    p.add_argument("--cycle-length", type=positive_int, default=None,
                   help="control steps per visual cycle (default: min(8, H/2): each step is covered by chunks of >= 2 cycles)")
    p.add_argument("--execution-horizon", type=positive_int, default=None,
                   help="leading actions of each chunk that may be executed or ensembled (default: the model's H)")
    p.add_argument("--ensemble", nargs="+", default=None, choices=ENSEMBLE_MODES,
                   help="temporal-ensemble modes, every setting under each: none (the newest chunk; default), act "
                        "(all chunks, oldest-first ACT weights), newest (newest-first weights), cycles (one chunk per "
                        "visual cycle, its newest call's)")
    p.add_argument("--no-ensemble", action="store_true", help="the same as --ensemble none")
    p.add_argument("--force-mask", default="none", choices=FORCE_MASKS,
                   help="an intervention for analysis: zero these normalized force inputs before the model reads them "
                        "(history: the VLM prefix's force history; latest: the action expert's latest-force window; "
                        "all: both; default none). RuntimeConfig.force_mask")
    p.add_argument("--ensemble-m", type=nonnegative_float, default=0.01,
                   help="temporal-ensemble weights exp(-m*i), i = 0 for the oldest prediction (the newest under "
                        "--ensemble newest; default: 0.01)")
    p.add_argument("--seed", type=int, default=0, help="seeds the episodes' initial states and the policy noise")
    p.add_argument("--compiler-options", default=DEFAULT_PRESET, type=preset_arg,
                   help=f"XLA preset of the policy's jitted steps, one of {sorted(PRESETS)} or several joined by '+' "
                        "(favla.xla_options)")
    p.add_argument("--backend", default="cpu", choices=["cpu", "mjx_jax", "mjx_warp"],
                   help="physics: MuJoCo C (cpu, default) or MJX (mjx_jax / mjx_warp, for GPUs)")
    p.add_argument("--sim-threads", type=positive_int, default=1,
                   help="threads that step (cpu backend) and render the worlds of a batch (default: 1). Faster on "
                        "a multi-core CPU; a world's images then move by a few edge pixels (their place in the "
                        "framebuffer changes), so results compare only at the same count")
    p.add_argument("--image-size", type=image_size_arg, default=None,
                   help="render size, pixels >= 8 (default: the model's image size)")
    p.add_argument("--on-unsafe", default="hold", choices=["raise", "hold"],
                   help="an unsafe step (non-finite action or input beyond RuntimeConfig.max_input_z std): hold "
                        "(default: the world stops, the step is counted in policy_unsafe_steps) or raise")
    add_variant_argument(p)
    p.add_argument("--max-steps", type=positive_int, default=None, help="cap on control steps per episode")
    p.add_argument("--trace", action="store_true", help="write the frequency-trace figure (adaptive setting)")
    p.add_argument("--json", default=None, help="output JSON path (default: runs/eval/<name>.json)")
    return p


def main(argv: Sequence[str] | None = None) -> dict:
    from favla.cache import enable_compilation_cache

    enable_compilation_cache()
    argv_list = list(sys.argv[1:] if argv is None else argv)
    args = build_parser().parse_args(argv_list)
    checkpoint, task = resolve_checkpoint(args.config, args.checkpoint, args.task, prog="evaluate")
    from favla.policy.loading import peek_model_config, peek_task
    from favla.training.checkpoint import CheckpointError

    try:
        mcfg = peek_model_config(checkpoint, step=args.step)
        trained_task = peek_task(checkpoint, step=args.step)
    except CheckpointError as e:  # a missing / unfinished / foreign dir: one line, not a traceback
        raise SystemExit(f"evaluate: --checkpoint {e}") from None
    task = task or trained_task
    warn_task_mismatch(trained_task, task, "evaluate")
    if (why := scene_error(task, args.variant)) is not None:
        raise SystemExit(f"evaluate: {why}")
    cycle = args.cycle_length or default_cycle_length(mcfg.action_horizon)
    static_n = [1] if args.static_n is None else args.static_n
    adaptive = ([min(4, cycle)] if mcfg.has_variance_head else []) if args.n_max is None else args.n_max
    for flag, values in (("--static-n", static_n), ("--n-max", adaptive)):
        for n in values:
            if (why := calls_per_cycle_error(flag, n, cycle, model=mcfg.name, action_horizon=mcfg.action_horizon,
                                             cycle_given=bool(args.cycle_length))) is not None:
                raise SystemExit(f"evaluate: {why}")
    if adaptive and not mcfg.has_variance_head:
        raise SystemExit(f"evaluate: --n-max (force-adaptive settings) needs a model with a variance head; "
                         f"{mcfg.name} has none (use --static-n)")
    try:
        settings = make_settings(static_n, adaptive, cycle_length=cycle, execution_horizon=args.execution_horizon,
                                 ensemble=ensemble_modes(args), ensemble_m=args.ensemble_m, seed=args.seed,
                                 compiler_options=args.compiler_options, on_unsafe=args.on_unsafe,
                                 force_mask=args.force_mask)
    except ValueError as e:  # RuntimeConfig's range checks (execution horizon against the cycle, ensemble_m)
        raise SystemExit(f"evaluate: {e}") from None
    if not settings:
        raise SystemExit("evaluate: no settings (give values to --static-n and/or --n-max)")
    try:
        settings[0].runtime.horizon(mcfg.action_horizon)
    except ValueError as e:
        raise SystemExit(f"evaluate: {e}") from None
    out_json = args.json or f"runs/eval/{args.config or pathlib.Path(checkpoint).name}.json"
    if not pathlib.Path(out_json).parent.is_dir() and pathlib.Path(out_json).parent.exists():
        raise SystemExit(f"evaluate: --json {out_json}: {pathlib.Path(out_json).parent} is not a folder")
    existing = [str(f) for f in output_paths(out_json) if f.exists()]
    if existing:
        print(f"evaluate: warning: replacing {', '.join(existing)} (a previous evaluation's) when this one is "
              "written", file=sys.stderr)
    res = run_evaluation(checkpoint=checkpoint, settings=settings, task=task, trials=args.trials,
                         num_worlds=min(args.num_worlds, args.trials), seed=args.seed, backend=args.backend,
                         image_size=args.image_size, sim_threads=args.sim_threads, variant=args.variant,
                         max_steps=args.max_steps, trace=args.trace, out_json=out_json, step=args.step,
                         command=shlex.join(["python", "-m", "favla.evaluate", *argv_list]))
    print()
    print(res["markdown"])
    print(f"wrote {out_json} (+ .md, plots)")
    return res


if __name__ == "__main__":
    main()
