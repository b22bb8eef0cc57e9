"""How many Newton iterations MuJoCo C needs on the scripted experts' rollouts (a question for MJX under vmap,
where the solver loop runs as long as its slowest world): per task, p50/p90/p99/max of ``solver_niter`` at the
last substep of each frame, of the line-search cost evaluations per Newton iteration (``solver.neval``; MJX-JAX runs
its line search as a fixed-length scan of ``ls_iterations`` steps, each evaluating three points, and under vmap every
step executes), and the most contacts / constraint rows seen.

    MUJOCO_GL=disable python experiments/gpu/solver_iterations.py [--seeds 3] [--worlds 4] [--frames 120]

Its results are summarised in docs/sim.md.
"""

from __future__ import annotations

import argparse

import numpy as np

from sim_tasks import make_env
from sim_tasks.experts import make_expert


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--tasks", nargs="+", default=["usb", "gear", "box", "wipe"])
    p.add_argument("--seeds", type=int, default=3)
    p.add_argument("--worlds", type=int, default=4)
    p.add_argument("--frames", type=int, default=120)
    a = p.parse_args(argv)
    for task in a.tasks:
        env = make_env(task, num_worlds=a.worlds, backend="cpu", render=False)
        m = env.model
        niter, neval, ncon, nefc = [], [], [], []
        for seed in range(a.seeds):
            state, obs = env.reset(seed)
            expert = make_expert(task)
            es = expert.init(env, state, seed)
            for _ in range(a.frames):
                act, es = expert(obs, es, env.privileged(state))
                state, obs = env.step(state, act)
                for d in state.data:
                    niter.append(int(d.solver_niter[0]))
                    neval.extend(int(x) for x in d.solver.neval[: niter[-1]])
                    ncon.append(int(d.ncon))
                    nefc.append(int(d.nefc))
        q = np.percentile(niter, [50, 90, 99])
        print(f"{task}: iterations limit {m.opt.iterations} (ls {m.opt.ls_iterations}), Newton iterations "
              f"p50/p90/p99/max {q[0]:.0f}/{q[1]:.0f}/{q[2]:.0f}/{max(niter)}, line-search evaluations per "
              f"iteration p50/p99/max {np.percentile(neval, 50):.0f}/{np.percentile(neval, 99):.0f}/{max(neval)}, "
              f"contacts max {max(ncon)}, "
              f"constraint rows max {max(nefc)}", flush=True)
        env.close()


if __name__ == "__main__":
    main()
