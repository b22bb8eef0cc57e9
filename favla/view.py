"""Watch a trained policy: one closed-loop episode of a checkpoint as an image strip or a video, with the wrist
F/T force and the policy's own schedule (predicted force variance ν̃ and AE calls n / N_max per cycle) under it.

    python -m favla.view --checkpoint checkpoints/gear --out gear.mp4        # adaptive, N_max = 4 (FAVLA)
    python -m favla.view --config gear_pi0 --out pi0.png --static-n 1 --seed 3
    python -m favla.view --checkpoint DIR --out ep.gif --max-steps 60 --variant rotation

The episode is the one ``env.reset(seed)`` draws for a single world, run with the same fast–slow runtime as
``favla.evaluate`` (fixed noise per cycle, temporal ensemble). The frames are the camera images the policy saw, at
the model's image size, enlarged by ``--scale`` (nearest neighbour: no detail is invented). Prints the episode's
metrics and the per-cycle ν̃ and n.
"""

from __future__ import annotations

import argparse
import os
import pathlib
import sys

import numpy as np


def schedule_traces(records, n_max: int, cycle_length: int) -> list[tuple[np.ndarray, np.ndarray, str]]:
    """``sim_tasks.view`` traces from the policy's cycle records (world 0): ν̃ (when the model predicts it) and
    n / N_max, each a step function over the cycle start times (s)."""
    t = np.array([r.start_step for r in records], np.float64) / 30.0
    t = np.append(t, t[-1] + cycle_length / 30.0) if len(t) else t
    nu = np.array([float(r.nu[0]) for r in records])
    n = np.array([int(r.n[0]) for r in records], np.float64)
    traces = [] if np.isnan(nu).all() else [(t, np.append(nu, nu[-1:]), r"$\tilde{\nu}$ (predicted)")]
    return traces + [(t, np.append(n, n[-1:]) / n_max, f"n / N_max ({n_max})")]


def main(argv: list[str] | None = None) -> dict:
    from sim_tasks import view as sim_view
    from sim_tasks.cli import add_variant_argument, positive_int, scene_error

    p = argparse.ArgumentParser(prog="python -m favla.view", description=__doc__.split("\n\n")[0])
    p.add_argument("--checkpoint", help="checkpoint directory written by favla.train")
    p.add_argument("--config", help="training config name: its checkpoint dir (./checkpoints/NAME) and task")
    p.add_argument("--step", type=int, default=None, help="checkpoint step (default: latest)")
    p.add_argument("--out", required=True, help="output: .png (frame strip + traces), .gif or .mp4 (every frame)")
    p.add_argument("--task", default=None, help="sim task (default: the checkpoint's training task)")
    add_variant_argument(p)
    p.add_argument("--seed", type=int, default=0, help="the episode's reset seed (also the policy noise stream)")
    p.add_argument("--n-max", type=positive_int, default=4, help="N_max of adaptive inference (default 4)")
    p.add_argument("--static-n", type=positive_int, default=None,
                   help="static n AE calls per cycle instead of adaptive (models without a variance head: 1)")
    p.add_argument("--cycle-length", type=positive_int, default=None, help="control steps per visual cycle (as evaluate)")
    p.add_argument("--max-steps", type=positive_int, default=None, help="cut the episode after this many control steps")
    p.add_argument("--frames", type=positive_int, default=8, help="frames in a .png strip (default 8)")
    p.add_argument("--scale", type=positive_int, default=None,
                   help="enlarge frames by this integer factor (default: to at least 128 px)")
    args = p.parse_args(argv)
    sim_view.check_output(args.out)
    if (why := sim_view.folder_error(args.out)) is not None:  # before the checkpoint loads and the episode runs
        p.error(why)
    os.environ.setdefault("MUJOCO_GL", "egl")

    from favla.evaluate import make_settings, policy_factory, resolve_checkpoint, warn_task_mismatch
    from favla.policy.config import default_cycle_length
    from favla.training.checkpoint import CheckpointError

    checkpoint, task = resolve_checkpoint(args.config, args.checkpoint, args.task, prog="view")
    try:
        make_policy, parts = policy_factory(checkpoint, step=args.step)
    except CheckpointError as e:
        raise SystemExit(f"view: --checkpoint {e}") from None
    cfg = parts.model_cfg
    task = task or parts.task
    warn_task_mismatch(parts.task, task, "view")
    if (why := scene_error(task, args.variant)) is not None:
        p.error(why)
    cycle = args.cycle_length or default_cycle_length(cfg.action_horizon)
    static = args.static_n if args.static_n is not None else (None if cfg.has_variance_head else 1)
    n = static if static is not None else args.n_max
    if not 1 <= n <= cycle:
        p.error(f"--n-max/--static-n value {n} must be in [1, cycle length {cycle}]")
    static_n, adaptive_n_max = ([static], []) if static is not None else ([], [n])
    (setting,) = make_settings(static_n, adaptive_n_max, cycle_length=cycle, seed=args.seed)
    policies = []

    def build(env, obs):  # as favla.evaluate's rollout_batch: the episode's noise stream is its reset seed
        policies.append(make_policy(setting.runtime, env))
        policies[0].reset(obs, episode_seed=args.seed)
        return policies[0].step

    ep = sim_view.rollout(task, seed=args.seed, variant=args.variant, image_size=cfg.image_size,
                          make_policy=build, max_steps=args.max_steps)
    records = policies[0].records
    ep["traces"] = schedule_traces(records, n, cycle)
    ep["task"] = f"{task} / {pathlib.Path(checkpoint).name} [{setting.label}]"
    scale = args.scale or max(1, -(-128 // cfg.image_size))
    ep["images"] = ep["images"].repeat(scale, axis=2).repeat(scale, axis=3)
    sim_view.render_episode(ep, args.out, frames=args.frames)
    m = ep["metrics"]
    print(f"wrote {args.out}: {len(ep['images'])} frames, {setting.label}; success {m['success']}, failure "
          f"{m['failure_reason_name']}, peak force {m['peak_force']:.1f} N")
    for r in records:
        nu = "" if np.isnan(r.nu[0]) else f" nu={float(r.nu[0]):.3f}"
        print(f"  cycle {r.cycle:3d} (step {r.start_step:3d}):{nu} n={int(r.n[0])}")
    return {"episode": ep, "records": records, "setting": setting}


if __name__ == "__main__":
    main(sys.argv[1:])
