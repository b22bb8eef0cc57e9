"""Batched MuJoCo / MJX contact-rich tasks for FAVLA: USB insertion, gear assembly, box flipping, board wiping.

Quick start::

    from sim_tasks import make_env
    from sim_tasks.experts import make_expert
    env = make_env("gear", num_worlds=4, backend="cpu", image_size=96)   # backend: cpu | mjx_jax | mjx_warp
    state, obs = env.reset(seed=0)
    expert = make_expert("gear")
    es = expert.init(env, state, seed=0)
    while not env.metrics(state)["done"].all():
        action, es = expert(obs, es, env.privileged(state))
        state, obs = env.step(state, action)

API (arrays numpy, leading dim B = ``num_worlds``; on MJX the ``state`` object's arrays live on the device, and
``obs``, ``env.metrics`` and ``env.privileged`` are host copies):

- ``make_env(task, num_worlds=1, backend=None, image_size=96, variant="default", render=True, *, ft_noise=(0.05,
  0.002), num_threads=1, naconmax=None, njmax=None, model_xml=None, mjx_fast_compile=False,
  warp_graph_mode="jax", mjx_ls_iterations=None) -> Env``;
  ``backend=None`` picks ``default_backend()`` (``cpu`` unless JAX has an accelerator).
- ``env.reset(seed) -> (state, obs)``; ``env.step(state, action f32[B, 7]) -> (state, obs)``; ``env.metrics(state)``;
  ``env.privileged(state)`` (simulator quantities for experts only); ``env.instruction``, ``env.max_episode_steps``,
  ``env.action_limits`` (low, high f32[7]), ``env.failure_reasons``; ``env.close()``.
- ``obs``: ``images`` {``head``, ``wrist``: u8[B, h, w, 3]} (empty dict when ``render=False``), ``state`` f32[B, 7]
  = EE (x, y, z, roll, pitch, yaw) + gripper width (m), ``force`` f32[B, 7, 6] = the 200 Hz compensated F/T samples
  (fx, fy, fz N; tx, ty, tz N m; sensor frame; wrench of the environment on the tool) since the previous frame,
  zero padded, ``force_count`` i32[B] (6 or 7).
- ``metrics``: ``success``, ``failed``, ``safety_stop``, ``done`` bool[B]; ``failure_reason`` i32[B] indexing
  :data:`FAILURE_REASONS` = ["none", "safety_stop", "timeout", "released_early", "dropped", "slipped", "damage"];
  ``peak_force`` f32[B] (max F/T force magnitude so far, N, noise free); ``time`` f32[B] (s). Outcomes latch at
  the first event; ``done`` = success or failure (incl. timeout at ``max_episode_steps``).
- Action: (dx, dy, dz) m and (droll, dpitch, dyaw) rad per 1/30 s step, world frame, added to the impedance
  controller's target (clamped to a 6 cm / 0.15 rad tracking error); absolute gripper width target (m).
  Limits ±1 cm, ±0.05 rad, width [0, 0.08]. A width above 5 cm releases a held object for the rest of the episode.

CLIs: ``python -m sim_tasks.collect`` (LeRobot v2.1 demos), ``python -m sim_tasks.view`` (episode strip/video with
the force trace; a trained checkpoint: ``python -m favla.view``), ``python -m sim_tasks.bench`` (throughput), ``python -m sim_tasks.expert_success``.
See :mod:`sim_tasks.env` (backends, rendering, step semantics), :mod:`sim_tasks.robot` (controller, sensor, grasp),
:mod:`sim_tasks.mjx_backend` (MJX, contact buffers) and :mod:`sim_tasks.tasks` (each task's physics and rules).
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
