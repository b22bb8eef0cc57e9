"""Render one episode (scripted expert or a given policy) to an image strip or a video with the F/T trace under it.

    python -m sim_tasks.view --task gear --out gear.png [--seed 0] [--variant default] [--frames 8] [--image-size 128]
    python -m sim_tasks.view --task usb --out usb.mp4          # .mp4/.gif: every frame, force plot with a cursor

``--policy module:function`` loads ``function(obs) -> action f32[1, 7]`` instead of the expert (``obs`` as returned
by ``env.step``); from Python call :func:`rollout` with any callable (or ``make_policy(env, obs)``, which builds
one after the reset) and :func:`render_episode`. A trained checkpoint: ``python -m favla.view``. ``.mp4`` needs
imageio-ffmpeg (``pip install -e .[video]``); ``.png`` and ``.gif`` need nothing more.
"""

from __future__ import annotations

import argparse
import importlib
import os
import pathlib
import sys

import numpy as np

from sim_tasks.cli import add_variant_argument, positive_int, scene_error
from sim_tasks.tasks import TASK_NAMES


FORMATS = (".png", ".gif", ".mp4")


def check_output(out: str) -> None:
    """Fail before any simulation when ``out`` cannot be written: unknown extension, or .mp4 without its encoder."""
    ext = os.path.splitext(out)[1].lower()
    if ext not in FORMATS:
        raise SystemExit(f"--out {out}: the extension must be one of {', '.join(FORMATS)} (a strip or a video)")
    if ext == ".mp4":
        try:
            import imageio_ffmpeg  # noqa: F401
        except ImportError:
            raise SystemExit(f"--out {out}: .mp4 needs imageio-ffmpeg (pip install -e .[video]); or write a .gif") \
                from None


def folder_error(out: str) -> str | None:
    """Why ``out``'s folder cannot take the file (it does not exist, or is a file), naming ``--out`` and the fix, or
    None. The viewers pass it to ``ArgumentParser.error`` before any checkpoint loads or episode runs."""
    folder = pathlib.Path(out).absolute().parent
    if folder.is_dir():
        return None
    what = "is a file, not a folder" if folder.exists() else "does not exist"
    return f"--out {out}: folder {folder} {what}; create it first (mkdir -p {folder}) or write elsewhere"


def rollout(task: str, *, seed: int = 0, variant: str = "default", image_size: int = 128, policy=None,
            make_policy=None, max_steps: int | None = None) -> dict:
    """Run one episode; returns images [T, 2, h, w, 3], 200 Hz force samples [N, 6] with times, metrics.

    The actor is the task's scripted expert, ``policy(obs) -> action [1, 7]``, or ``make_policy(env, obs)``'s
    callable, built after the reset (a trained policy needs the env's instruction and action limits, and starts its
    episode from the first observation)."""
    from sim_tasks import make_env
    from sim_tasks.experts import make_expert

    env = make_env(task, num_worlds=1, backend="cpu", image_size=image_size, variant=variant, render=True)
    try:  # the env's renderer holds a GL context and threads: freed whatever the actor raises
        state, obs = env.reset(seed)
        if make_policy is not None:
            policy = make_policy(env, obs)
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
    finally:
        env.close()
    return {"images": np.stack(imgs), "force": np.concatenate(forces), "force_t": np.concatenate(ftimes),
            "metrics": m, "task": task, "instruction": env.instruction}


def _force_figure(ep, width_px, height_px, cursor=None, supersample=1):
    """The force plot as an RGB image of exactly ``width_px`` x ``height_px``: drawn ``supersample`` times larger
    and at least 480 x 200 px (room for the labels), then fitted."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from PIL import Image

    dpi = 100
    fig, ax = plt.subplots(figsize=(max(width_px * supersample, 480) / dpi, max(height_px * supersample, 200) / dpi), dpi=dpi)
    f, t = ep["force"], ep["force_t"]
    for j, name in enumerate(["fx", "fy", "fz"]):
        ax.plot(t, f[:, j], lw=1, label=name)
    ax.plot(t, np.linalg.norm(f[:, :3], axis=-1), "k", lw=1.2, label="|F|")
    if cursor is not None:
        ax.axvline(cursor, color="r", lw=1)
    if ep.get("traces"):  # [(times, values in [0, 1], label)], e.g. a policy's predicted variance and AE-call rate
        ax2 = ax.twinx()
        for (tt, v, label), color in zip(ep["traces"], ("tab:purple", "tab:olive", "tab:cyan")):
            ax2.step(tt, v, where="post", color=color, lw=1.2, label=label)
        ax2.set_ylim(-0.05, 1.05)
        ax2.tick_params(labelsize=6)
        ax2.legend(fontsize=6, loc="upper right")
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
    return np.asarray(Image.fromarray(img).resize((width_px, height_px)))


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
            plot = _force_figure(ep, 2 * w, plot_h, cursor=k / 30, supersample=3)
            frames_out.append(np.concatenate([top, plot], axis=0))
        if ext == ".gif":
            imageio.mimsave(out, frames_out, duration=1 / 30)
        else:
            imageio.mimsave(out, frames_out, fps=30)
        return out
    idx = np.linspace(0, T - 1, min(frames, T)).astype(int)  # a short episode: each frame once, not repeated
    head = np.concatenate([imgs[k, 0] for k in idx], axis=1)
    wrist = np.concatenate([imgs[k, 1] for k in idx], axis=1)
    strip = np.concatenate([head, wrist], axis=0)
    plot = _force_figure(ep, strip.shape[1], max(200, strip.shape[0] // 2))
    Image.fromarray(np.concatenate([strip, plot], axis=0)).save(out)
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m sim_tasks.view", description=__doc__.split("\n\n")[0])
    p.add_argument("--task", required=True, choices=TASK_NAMES)
    p.add_argument("--out", required=True, help="output: .png (frame strip + force plot), .gif or .mp4 (every frame)")
    p.add_argument("--seed", type=int, default=0, help="the episode's reset seed")
    add_variant_argument(p)
    p.add_argument("--frames", type=positive_int, default=8, help="evenly spaced frames in the strip (default: 8)")
    p.add_argument("--image-size", type=positive_int, default=128, help="camera images, pixels (default: 128)")
    p.add_argument("--policy", default=None, help="module:function mapping obs -> action [1, 7]")
    p.add_argument("--max-steps", type=positive_int, default=None, help="cut the episode after this many control steps")
    a = p.parse_args(argv)
    check_output(a.out)
    if (why := folder_error(a.out)) is not None:  # before the episode runs, not after
        p.error(why)
    if (why := scene_error(a.task, a.variant, expert=a.policy is None)) is not None:
        p.error(why)
    os.environ.setdefault("MUJOCO_GL", "egl")
    policy = None
    if a.policy:
        mod, sep, fn = a.policy.partition(":")
        if not sep or not mod or not fn:
            p.error(f"--policy {a.policy!r}: expected module:function, e.g. mypkg.policies:act")
        try:
            policy = getattr(importlib.import_module(mod), fn)
        except (ImportError, AttributeError) as e:
            p.error(f"--policy {a.policy!r}: {e}")
    ep = rollout(a.task, seed=a.seed, variant=a.variant, image_size=a.image_size, policy=policy,
                 max_steps=a.max_steps)
    render_episode(ep, a.out, frames=a.frames)
    print(f"wrote {a.out}: {len(ep['images'])} frames, metrics {ep['metrics']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
