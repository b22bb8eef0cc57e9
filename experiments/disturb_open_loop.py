"""How much the ``disturb`` variant needs a reactive policy: the scripted expert (closed loop on force and
privileged state) against an open-loop replay of the expert's default-variant actions (same seeds, so the same
scenes) in the disturb variant. Episodes run in batches of 50 worlds from seed 1000 + batch, as
``sim_tasks.expert_success``.

    python -m experiments.disturb_open_loop --task usb --episodes 100
"""

from __future__ import annotations

import argparse
import collections
import json

import numpy as np

from sim_tasks import make_env
from sim_tasks.core import positive_int
from sim_tasks.experts import make_expert
from sim_tasks.tasks import TASK_NAMES


def rollout(task: str, variant: str, seed: int, worlds: int, actions: list | None = None):
    """(metrics, final info, the actions run); ``actions`` replays a recorded sequence instead of the expert (held
    pose and last gripper width once it runs out)."""
    env = make_env(task, num_worlds=worlds, backend="cpu", render=False, variant=variant)
    state, obs = env.reset(seed)
    ex = make_expert(task)
    es = ex.init(env, state, seed)
    run = []
    for t in range(env.max_episode_steps):
        if actions is None:
            a, es = ex(obs, es, env.privileged(state))
        else:
            a = actions[t] if t < len(actions) else np.concatenate([np.zeros((worlds, 6)), actions[-1][:, 6:]], 1)
        run.append(np.asarray(a, np.float32))
        state, obs = env.step(state, run[-1])
        if actions is None and env.metrics(state)["done"].all():
            break
    out = env.metrics(state), env.privileged(state)["info"], run
    env.close()
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m experiments.disturb_open_loop", description=__doc__.split("\n\n")[0])
    p.add_argument("--task", required=True, choices=TASK_NAMES)
    p.add_argument("--episodes", type=positive_int, default=100)
    a = p.parse_args(argv)
    count, fails = collections.Counter(), {"expert": collections.Counter(), "open_loop": collections.Counter()}
    for k in range(0, a.episodes, 50):
        b, seed = min(50, a.episodes - k), 1000 + k // 50
        m, _, _ = rollout(a.task, "disturb", seed, b)
        _, _, acts = rollout(a.task, "default", seed, b)
        mo, _, _ = rollout(a.task, "disturb", seed, b, acts)
        for name, mm in (("expert", m), ("open_loop", mo)):
            count[name] += int(mm["success"].sum())
            fails[name].update(int(r) for r in mm["failure_reason"] if r)
    from sim_tasks import FAILURE_REASONS

    print(json.dumps({"task": a.task, "episodes": a.episodes,
                      **{f"{n}_success_rate": count[n] / a.episodes for n in ("expert", "open_loop")},
                      **{f"{n}_failures": {FAILURE_REASONS[r]: c for r, c in fails[n].items()} for n in fails}}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
