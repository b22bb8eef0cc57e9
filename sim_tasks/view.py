"""Render one episode (scripted expert or a given policy) to an image strip or a video with the F/T trace under it.

    python -m sim_tasks.view --task gear --out gear.png [--seed 0] [--variant default] [--frames 8] [--image-size 128]
    python -m sim_tasks.view --task usb --out usb.mp4          # .mp4/.gif: every frame, force plot with a cursor

``--policy module:function`` loads ``function(obs) -> action f32[1, 7]`` instead of the expert (``obs`` as returned
by ``env.step``); from Python call :func:`render_episode` with any callable.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

import numpy as np

from sim_tasks.core import add_variant_argument
from sim_tasks.tasks import TASK_NAMES


def rollout(task: str, *, seed: int = 0, variant: str = "default", image_size: int = 128, policy=None,
            max_steps: int | None = None) -> dict:
    """Run one episode; returns images [T, 2, h, w, 3], 200 Hz force samples [N, 6] with times, metrics."""
    from sim_tasks import make_env
    from sim_tasks.experts import make_expert

    env = make_env(task, num_worlds=1, backend="cpu", image_size=image_size, variant=variant, render=True)
    state, obs = env.reset(seed)
    expert = None
    if policy is None:
        expert = make_expert(task)
        es = expert.init(env, state, seed)
    imgs, forces, ftimes = [], [], []
    t = 0.0
    for k in range(max_steps or env.max_episode_steps):
        imgs.append(np.stack([obs["images"]["head"][0], obs["images"]["wrist"][0]]))
        n = int(obs["force_count"][0])
        forces.append(obs["force"][0, :n])
        ftimes.append(t + (np.arange(n) + 1) / 200.0)
        t = (k + 1) / 30.0
        if expert is not None:
            action, es = expert(obs, es, env.privileged(state))
            stop = bool(es["done"][0])
        else:
            action = np.asarray(policy(obs), np.float32).reshape(1, 7)
            stop = False
        state, obs = env.step(state, action)
        m = env.metrics(state)
        if stop or m["failed"][0] or (expert is None and m["done"][0]):
            break
    imgs.append(np.stack([obs["images"]["head"][0], obs["images"]["wrist"][0]]))
    m = {k: np.asarray(v)[0].item() for k, v in env.metrics(state).items()}
    m["failure_reason_name"] = env.failure_reasons[int(m["failure_reason"])]
    env.close()
    return {"images": np.stack(imgs), "force": np.concatenate(forces), "force_t": np.concatenate(ftimes),
            "metrics": m, "task": task, "instruction": env.instruction}


def _force_figure(ep, width_px, height_px, cursor=None):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    dpi = 100
    fig, ax = plt.subplots(figsize=(width_px / dpi, height_px / dpi), dpi=dpi)
    f, t = ep["force"], ep["force_t"]
    for j, name in enumerate(["fx", "fy", "fz"]):
        ax.plot(t, f[:, j], lw=1, label=name)
    ax.plot(t, np.linalg.norm(f[:, :3], axis=-1), "k", lw=1.2, label="|F|")
    if cursor is not None:
        ax.axvline(cursor, color="r", lw=1)
    m = ep["metrics"]
    ax.set_title(f"{ep['task']}: success={m['success']} failure={m['failure_reason_name']} "
                 f"peak={m['peak_force']:.1f} N", fontsize=8)
    ax.set_xlabel("time (s)", fontsize=7)
    ax.set_ylabel("F/T force (N), 200 Hz", fontsize=7)
    ax.tick_params(labelsize=6)
    ax.legend(fontsize=6, ncol=4, loc="upper left")
    fig.tight_layout()
    fig.canvas.draw()
    img = np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()
    plt.close(fig)
    return img


def render_episode(ep: dict, out: str, frames: int = 8) -> str:
    """Write ``ep`` (from :func:`rollout`) to ``out``: .png strip (head row, wrist row, force plot) or .mp4/.gif."""
    import imageio.v2 as imageio
    from PIL import Image

    imgs = ep["images"]
    T, _, h, w, _ = imgs.shape
    ext = os.path.splitext(out)[1].lower()
    if ext in (".mp4", ".gif"):
        plot_h = h
        frames_out = []
        for k in range(T):
            top = np.concatenate([imgs[k, 0], imgs[k, 1]], axis=1)
            plot = np.asarray(Image.fromarray(_force_figure(ep, 2 * w * 3, plot_h * 3, cursor=k / 30)).resize((2 * w, plot_h)))
            frames_out.append(np.concatenate([top, plot], axis=0))
        if ext == ".gif":
            imageio.mimsave(out, frames_out, duration=1 / 30)
        else:
            imageio.mimsave(out, frames_out, fps=30)
        return out
    idx = np.linspace(0, T - 1, frames).astype(int)
    head = np.concatenate([imgs[k, 0] for k in idx], axis=1)
    wrist = np.concatenate([imgs[k, 1] for k in idx], axis=1)
    strip = np.concatenate([head, wrist], axis=0)
    plot = _force_figure(ep, strip.shape[1], max(200, strip.shape[0] // 2))
    plot = np.asarray(Image.fromarray(plot).resize((strip.shape[1], plot.shape[0])))
    Image.fromarray(np.concatenate([strip, plot], axis=0)).save(out)
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m sim_tasks.view", description=__doc__.split("\n\n")[0])
    p.add_argument("--task", required=True, choices=TASK_NAMES)
    p.add_argument("--out", required=True, help="output image (PNG)")
    p.add_argument("--seed", type=int, default=0, help="the episode's reset seed")
    add_variant_argument(p)
    p.add_argument("--frames", type=int, default=8, help="evenly spaced frames in the strip (default: 8)")
    p.add_argument("--image-size", type=int, default=128, help="camera images, pixels (default: 128)")
    p.add_argument("--policy", default=None, help="module:function mapping obs -> action [1, 7]")
    a = p.parse_args(argv)
    os.environ.setdefault("MUJOCO_GL", "egl")
    policy = None
    if a.policy:
        mod, fn = a.policy.split(":")
        policy = getattr(importlib.import_module(mod), fn)
    ep = rollout(a.task, seed=a.seed, variant=a.variant, image_size=a.image_size, policy=policy)
    render_episode(ep, a.out, frames=a.frames)
    print(f"wrote {a.out}: {len(ep['images'])} frames, metrics {ep['metrics']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
