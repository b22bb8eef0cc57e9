"""Batched MuJoCo / MJX contact-rich tasks for FAVLA: USB insertion, gear assembly, box flipping, board wiping.

Quick start::

    from sim_tasks import make_env
    from sim_tasks.experts import make_expert
    env = make_env("gear", num_worlds=4, backend="cpu", image_size=96)
    state, obs = env.reset(seed=0)
    expert = make_expert("gear")
    es = expert.init(env, state)
    while not env.metrics(state)["done"].all():
        action, es = expert(obs, es, env.privileged(state))
        state, obs = env.step(state, action)

See :mod:`sim_tasks.env` (API, backends, rendering), :mod:`sim_tasks.robot` (controller, sensor, grasp) and the task
modules in :mod:`sim_tasks.tasks` (physics and success rules).
"""

from __future__ import annotations

import os

# Offscreen rendering needs the GL backend chosen before mujoco is first imported (EGL works headless, also on CPU).
os.environ.setdefault("MUJOCO_GL", "egl")

from sim_tasks.core import FAILURE_REASONS
from sim_tasks.tasks import TASK_NAMES, get_spec


def default_backend() -> str:
    """``cpu`` (MuJoCo C) unless JAX sees an accelerator, then ``mjx_warp`` if warp is installed else ``mjx_jax``."""
    try:
        import jax

        if jax.default_backend() != "cpu":
            try:
                import warp  # noqa: F401

                return "mjx_warp"
            except ImportError:
                return "mjx_jax"
    except ImportError:
        pass
    return "cpu"


def make_env(task: str, num_worlds: int = 1, backend: str | None = None, image_size: int = 96,
             variant: str = "default", render: bool = True, **kwargs):
    """Build a batched :class:`sim_tasks.env.Env` for ``task`` in {usb, gear, box, wipe}."""
    from sim_tasks.env import Env

    return Env(get_spec(task), num_worlds=num_worlds, backend=backend or default_backend(), image_size=image_size,
               variant=variant, render=render, **kwargs)


__all__ = ["make_env", "TASK_NAMES", "FAILURE_REASONS", "get_spec", "default_backend"]
