"""Collect scripted-expert demonstrations as a LeRobot v2.1 dataset.

    python -m sim_tasks.collect --task gear --episodes 80 --out data/gear [--seed 0] [--image-size 96] [--workers 1]

Layout (``DIR``): ``meta/info.json``, ``meta/episodes.jsonl``, ``meta/tasks.jsonl``, ``meta/episodes_stats.jsonl``,
``data/chunk-000/episode_000000.parquet`` (with the ``huggingface`` schema metadata LeRobot's writer adds, so that
lerobot 0.3.3's ``LeRobotDataset`` reads it: docs/data.md). Per-frame columns: ``observation.images.{head,wrist}`` (struct
{bytes: PNG, path: null}), ``observation.state`` f32[7], ``observation.force`` f32[7,6] (200 Hz F/T samples since
the previous frame, zero padded at the end), ``observation.force_count`` int64, ``action`` f32[7], ``timestamp``
f32, ``frame_index``, ``episode_index``, ``index``, ``task_index`` int64. ``info.json`` has an extra ``favla`` key
(sensor rate, physics dt, task, variant, image size, seeds, expert success rate). With ``--variant disturb``,
``favla.disturbance`` describes the disturbance's distribution (``core.Disturbance.describe``) and each
``episodes.jsonl`` entry has a ``disturbance`` key: when and how that episode was disturbed
(``core.disturbance_record``: contact step, start step and time, duration, force or offset, whether it applied).

Episode ``k`` (attempt ``a``) is simulated from seed ``seed * 100003 + a``; by default only successful expert episodes
are kept (``--keep-failed`` keeps all, with ``success`` false in ``episodes.jsonl``).

Atomicity: each episode's parquet is written to a hidden temp file, fsync-ed and renamed into place, and only then
are the meta files rewritten (temp + fsync + rename), ``info.json`` last: it is the commit point. Readers
(``favla.data.lerobot``) list the ``total_episodes`` episodes ``info.json`` commits and leave out the one entry an
append killed between ``episodes.jsonl`` and ``info.json`` can leave past it, so no crash point exposes a half-written
episode or counts that disagree; a stray finished parquet without a meta entry is ignored and overwritten.
``--resume`` continues an interrupted collection from its committed episodes and its next attempt
(``info.json favla.next_attempt``): the result equals an uninterrupted run's. ``info.json`` records
``favla.episodes_requested``, so a dataset left short says so when read.
"""

from __future__ import annotations

import argparse
import io
import json
import os
import pathlib
import shutil
import sys
import time

import numpy as np

from sim_tasks import robot
from sim_tasks.cli import add_variant_argument, positive_int, scene_error
from sim_tasks.core import disturbance_of
from sim_tasks.tasks import TASK_NAMES

STATE_NAMES = ["x", "y", "z", "roll", "pitch", "yaw", "gripper"]
ACTION_NAMES = ["dx", "dy", "dz", "droll", "dpitch", "dyaw", "gripper"]
FORCE_NAMES = ["fx", "fy", "fz", "tx", "ty", "tz"]
CAMERAS = robot.CAMERAS
CHUNKS_SIZE = 1000
FPS = 30


def run_episode(task: str, seed: int, image_size: int = 96, variant: str = "default", render: bool = True,
                max_steps: int | None = None) -> dict:
    """Run the scripted expert for one episode; returns per-frame arrays (images PNG-encoded) and the outcome."""
    from sim_tasks import make_env
    from sim_tasks.experts import make_expert

    env = make_env(task, num_worlds=1, backend="cpu", image_size=image_size, variant=variant, render=render)
    try:
        state, obs = env.reset(seed)
        expert = make_expert(task)
        es = expert.init(env, state, seed)
        frames = {k: [] for k in ("head", "wrist", "state", "force", "force_count", "action")}
        limit = max_steps or env.max_episode_steps
        for _ in range(limit):
            action, es = expert(obs, es, env.privileged(state))
            for cam in CAMERAS:
                frames[cam].append(_png(obs["images"][cam][0]) if render else b"")
            frames["state"].append(obs["state"][0])
            frames["force"].append(obs["force"][0])
            frames["force_count"].append(int(obs["force_count"][0]))
            frames["action"].append(np.asarray(action[0], np.float32))
            state, obs = env.step(state, action)
            m = env.metrics(state)
            if es["done"][0] or m["failed"][0]:
                break
        m = env.metrics(state)
        extra = {}
        if env.disturbance is not None:  # the disturb variant: when and how this episode was disturbed
            from sim_tasks.core import disturbance_record

            extra["disturbance"] = disturbance_record(env.disturbance, env.privileged(state)["info"]["disturb"], 0,
                                                      state.steps)
        return {
            **extra,
            "frames": frames,
            "success": bool(m["success"][0]),
            "failure_reason": env.failure_reasons[int(m["failure_reason"][0])],
            "peak_force": float(m["peak_force"][0]),
            "length": len(frames["action"]),
            "seed": seed,
            "instruction": env.instruction,
        }
    finally:
        env.close()


def _png(img: np.ndarray) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format="PNG", compress_level=1)
    return buf.getvalue()


def _decode_png(b: bytes) -> np.ndarray:
    from PIL import Image

    return np.asarray(Image.open(io.BytesIO(b)).convert("RGB"))


def _fsync_write(path: pathlib.Path, data: bytes) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    _fsync_dir(path.parent)


def _fsync_dir(path: pathlib.Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def features(image_size: int) -> dict:
    img = {"dtype": "image", "shape": [image_size, image_size, 3], "names": ["height", "width", "channel"]}
    return {
        "observation.images.head": dict(img),
        "observation.images.wrist": dict(img),
        "observation.state": {"dtype": "float32", "shape": [7], "names": STATE_NAMES},
        "observation.force": {"dtype": "float32", "shape": [7, 6], "names": {"axes": ["sample", "wrench"],
                                                                               "wrench": FORCE_NAMES}},
        "observation.force_count": {"dtype": "int64", "shape": [1], "names": None},
        "action": {"dtype": "float32", "shape": [7], "names": ACTION_NAMES},
        "timestamp": {"dtype": "float32", "shape": [1], "names": None},
        "frame_index": {"dtype": "int64", "shape": [1], "names": None},
        "episode_index": {"dtype": "int64", "shape": [1], "names": None},
        "index": {"dtype": "int64", "shape": [1], "names": None},
        "task_index": {"dtype": "int64", "shape": [1], "names": None},
    }


def episode_table(ep: dict, episode_index: int, start_index: int, task_index: int = 0, image_size: int | None = None):
    """pyarrow Table of one episode in the LeRobot v2.1 column layout, with the ``huggingface`` schema metadata
    (``favla.data.hf_features``) that LeRobot's own loader needs to read the image columns as images."""
    import pyarrow as pa

    from favla.data.hf_features import with_hf_metadata

    fr = ep["frames"]
    n = ep["length"]
    img_type = pa.struct([("bytes", pa.binary()), ("path", pa.string())])
    cols = {}
    for cam in CAMERAS:
        cols[f"observation.images.{cam}"] = pa.array([{"bytes": b, "path": None} for b in fr[cam]], type=img_type)
    cols["observation.state"] = pa.array([s.tolist() for s in fr["state"]], type=pa.list_(pa.float32()))
    cols["observation.force"] = pa.array([f.tolist() for f in fr["force"]], type=pa.list_(pa.list_(pa.float32())))
    cols["observation.force_count"] = pa.array(fr["force_count"], type=pa.int64())
    cols["action"] = pa.array([a.tolist() for a in fr["action"]], type=pa.list_(pa.float32()))
    cols["timestamp"] = pa.array((np.arange(n) / FPS).astype(np.float32), type=pa.float32())
    cols["frame_index"] = pa.array(np.arange(n), type=pa.int64())
    cols["episode_index"] = pa.array(np.full(n, episode_index), type=pa.int64())
    cols["index"] = pa.array(start_index + np.arange(n), type=pa.int64())
    cols["task_index"] = pa.array(np.full(n, task_index), type=pa.int64())
    if image_size is None:
        image_size = _decode_png(fr[CAMERAS[0]][0]).shape[0] if fr[CAMERAS[0]] and fr[CAMERAS[0]][0] else 0
    return with_hf_metadata(pa.table(cols), features(image_size))


def _stats(x: np.ndarray, axis=0) -> dict:
    return {"min": x.min(axis).tolist(), "max": x.max(axis).tolist(), "mean": x.mean(axis).tolist(),
            "std": x.std(axis).tolist(), "count": [int(x.shape[0])]}


def episode_stats(ep: dict, episode_index: int, start_index: int) -> dict:
    fr = ep["frames"]
    n = ep["length"]
    st = {}
    for cam in CAMERAS:
        if fr[cam] and fr[cam][0]:
            # per-channel image stats in [0, 1], shape (3, 1, 1) as LeRobot; subsample frames to keep this cheap
            idx = np.unique(np.linspace(0, n - 1, min(n, 20)).astype(int))
            imgs = np.stack([_decode_png(fr[cam][i]) for i in idx]).astype(np.float64) / 255.0  # [k,h,w,3]
            flat = imgs.reshape(-1, 3)
            s = _stats(flat)
            st[f"observation.images.{cam}"] = {k: ([[[v]] for v in val] if k != "count" else [int(len(idx))])
                                               for k, val in s.items()}
    st["observation.state"] = _stats(np.stack(fr["state"]).astype(np.float64))
    st["observation.force"] = _stats(np.stack(fr["force"]).astype(np.float64))
    st["observation.force_count"] = _stats(np.asarray(fr["force_count"], np.float64)[:, None])
    st["action"] = _stats(np.stack(fr["action"]).astype(np.float64))
    st["timestamp"] = _stats((np.arange(n) / FPS)[:, None])
    st["frame_index"] = _stats(np.arange(n, dtype=np.float64)[:, None])
    st["episode_index"] = _stats(np.full((n, 1), episode_index, np.float64))
    st["index"] = _stats((start_index + np.arange(n, dtype=np.float64))[:, None])
    st["task_index"] = _stats(np.zeros((n, 1)))
    return {"episode_index": episode_index, "stats": st}


MIN_IMAGE_SIZE = 8  # the renderer's smallest frame (sim_tasks.env)
# what a resumed collection must share with the one it continues (info.json favla.*)
RESUME_FIELDS = ("task", "variant", "image_size", "seed", "episodes_requested", "keep_failed")


class DatasetWriter:
    """Appends episodes to a LeRobot v2.1 directory atomically (see module docstring).

    ``resume=True`` continues the dataset at ``root``: its committed episodes (``info.json``) stay, entries past them
    are dropped, and ``extra`` must agree with the stored ``favla`` fields in :data:`RESUME_FIELDS`."""

    def __init__(self, root, *, task: str, instruction: str, image_size: int, variant: str, extra: dict | None = None,
                 overwrite: bool = False, resume: bool = False):
        self.root = pathlib.Path(root)
        self.task, self.instruction, self.image_size, self.variant = task, instruction, image_size, variant
        self.extra = dict(extra or {})
        self.episodes: list[dict] = []
        self.stats: list[dict] = []
        self.total_frames = 0
        self.next_attempt = 0
        self.created = False  # whether this writer made root (removed again when the collection adds nothing)
        if resume and not overwrite:
            self._resume()
            return
        if self.root.exists() and any(self.root.iterdir()):
            if not overwrite:
                raise FileExistsError(f"--out {self.root} exists and is not empty (pass --overwrite to replace it, "
                                      "or --resume to continue the collection in it)")
            shutil.rmtree(self.root)
        self.created = not self.root.exists()
        (self.root / "meta").mkdir(parents=True, exist_ok=True)
        (self.root / "data" / "chunk-000").mkdir(parents=True, exist_ok=True)
        self._write_meta()

    def _resume(self) -> None:
        meta = self.root / "meta"
        try:
            info = json.loads((meta / "info.json").read_text())
            n = int(info["total_episodes"])
            eps = [json.loads(x) for x in (meta / "episodes.jsonl").read_text().splitlines() if x.strip()]
            stats = [json.loads(x) for x in (meta / "episodes_stats.jsonl").read_text().splitlines() if x.strip()]
        except (OSError, json.JSONDecodeError, KeyError, TypeError, ValueError) as e:
            raise FileExistsError(f"--resume: {self.root} holds no collection to continue ({e}); drop --resume "
                                  "(or pass --overwrite) to start one") from None
        stored = info.get("favla", {})
        want = {"task": self.task, "variant": self.variant, "image_size": self.image_size, **self.extra}
        diffs = [f"{k}: stored {stored.get(k)!r}, now {want[k]!r}" for k in RESUME_FIELDS
                 if k in want and k in stored and stored.get(k) != want[k]]
        if diffs:
            raise FileExistsError(f"--resume: {self.root} was collected with other settings ({'; '.join(diffs)}); "
                                  "resume with the stored values or start over with --overwrite")
        self.episodes = sorted(eps, key=lambda e: int(e["episode_index"]))[:n]
        self.stats = sorted(stats, key=lambda e: int(e["episode_index"]))[:n]
        if [int(e["episode_index"]) for e in self.episodes] != list(range(n)) or len(self.stats) != n:
            raise FileExistsError(f"--resume: {meta} lists other episodes than info.json's {n}; the collection "
                                  "cannot be continued (start over with --overwrite)")
        self.total_frames = sum(int(e["length"]) for e in self.episodes)
        last_seed = max((int(e["seed"]) for e in self.episodes), default=None)
        base = int(stored.get("seed", 0)) * 100003
        self.next_attempt = int(stored.get("next_attempt", 0 if last_seed is None else last_seed - base + 1))
        self.extra.update({k: v for k, v in stored.items() if k.startswith("expert_")})
        self._write_meta()  # drops entries past the committed episodes

    def add(self, ep: dict) -> None:
        import pyarrow.parquet as pq

        k = len(self.episodes)
        chunk = k // CHUNKS_SIZE
        d = self.root / "data" / f"chunk-{chunk:03d}"
        d.mkdir(parents=True, exist_ok=True)
        table = episode_table(ep, k, self.total_frames, image_size=self.image_size)
        path = d / f"episode_{k:06d}.parquet"
        tmp = d / f".episode_{k:06d}.parquet.tmp"
        pq.write_table(table, tmp)
        with open(tmp, "rb") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
        _fsync_dir(d)
        self.stats.append(episode_stats(ep, k, self.total_frames))
        self.episodes.append({"episode_index": k, "tasks": [self.instruction], "length": ep["length"],
                              "success": ep["success"], "peak_force": ep["peak_force"], "seed": ep["seed"],
                              "failure_reason": ep["failure_reason"],
                              **({"disturbance": ep["disturbance"]} if "disturbance" in ep else {})})
        self.total_frames += ep["length"]
        self._write_meta()

    def _write_meta(self) -> None:
        n = len(self.episodes)
        info = {
            "codebase_version": "v2.1",
            "robot_type": "favla_sim_floating_gripper",
            "total_episodes": n,
            "total_frames": self.total_frames,
            "total_tasks": 1,
            "total_videos": 0,
            "total_chunks": max(1, (n + CHUNKS_SIZE - 1) // CHUNKS_SIZE),
            "chunks_size": CHUNKS_SIZE,
            "fps": FPS,
            "splits": {"train": f"0:{n}"},
            "data_path": "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
            "video_path": None,
            "features": features(self.image_size),
            "favla": {"sensor_rate_hz": 200, "physics_dt": robot.PHYSICS_DT, "substeps": robot.SUBSTEPS,
                      "sensor_every": robot.SENSOR_EVERY, "max_force_samples": robot.MAX_SAMPLES,
                      "task": self.task, "variant": self.variant, "image_size": self.image_size,
                      "instruction": self.instruction, "action_low": robot.ACTION_LOW.tolist(),
                      "action_high": robot.ACTION_HIGH.tolist(), "next_attempt": self.next_attempt, **self.extra},
        }
        meta = self.root / "meta"
        # episodes/stats first, info.json last: info's total_episodes never promises more than the jsonl files hold
        _fsync_write(meta / "tasks.jsonl", (json.dumps({"task_index": 0, "task": self.instruction}) + "\n").encode())
        _fsync_write(meta / "episodes.jsonl", "".join(json.dumps(e) + "\n" for e in self.episodes).encode())
        _fsync_write(meta / "episodes_stats.jsonl", "".join(json.dumps(s) + "\n" for s in self.stats).encode())
        _fsync_write(meta / "info.json", json.dumps(info, indent=2).encode())


def _worker(args):
    return run_episode(*args)


def collect(task: str, episodes: int, out, *, seed: int = 0, image_size: int = 96, variant: str = "default",
            workers: int = 1, keep_failed: bool = False, overwrite: bool = False, max_attempts: int | None = None,
            progress: bool = True, resume: bool = False) -> dict:
    """Collect ``episodes`` expert demonstrations into ``out``; returns a summary dict. ``resume`` continues an
    interrupted collection at ``out`` (same task, seed, image size, variant and episode count)."""
    from sim_tasks import get_spec
    from sim_tasks.experts import make_expert

    if episodes < 1:
        raise ValueError(f"--episodes must be >= 1, got {episodes}")
    if image_size < MIN_IMAGE_SIZE:
        raise ValueError(f"--image-size {image_size}: expected >= {MIN_IMAGE_SIZE} pixels (the renderer's smallest)")
    spec = get_spec(task)
    make_expert(task)  # no expert for the task: fail before the writer creates the dataset's directories
    if variant not in spec.variants:  # before the writer creates the dataset's directories
        raise ValueError(f"variant={variant!r} unknown for task {task!r}; expected one of {spec.variants}")
    extra = {"seed": seed, "episodes_requested": episodes, "keep_failed": keep_failed}
    if (dist := disturbance_of(spec, variant)) is not None:  # the distribution each episode's disturbance came from
        extra["disturbance"] = dist.describe()
    writer = DatasetWriter(out, task=task, instruction=spec.instruction, image_size=image_size, variant=variant,
                           extra=extra, overwrite=overwrite, resume=resume)
    try:
        return _collect_into(writer, task, episodes, seed=seed, image_size=image_size, variant=variant,
                             workers=workers, keep_failed=keep_failed, max_attempts=max_attempts, progress=progress)
    except BaseException:
        if writer.created and not writer.episodes:  # nothing collected: leave no folder that blocks the rerun
            shutil.rmtree(writer.root, ignore_errors=True)
        raise


def _collect_into(writer: "DatasetWriter", task: str, episodes: int, *, seed: int, image_size: int, variant: str,
                  workers: int, keep_failed: bool, max_attempts: int | None, progress: bool) -> dict:
    from tqdm import tqdm

    out = writer.root
    max_attempts = max_attempts or episodes * 3
    attempts = successes = 0
    t0 = time.time()
    bar = tqdm(total=episodes, desc=f"collect {task}", unit="ep", disable=not progress)

    def job_args(a):
        return (task, seed * 100003 + a, image_size, variant)

    def handle(ep, a):
        nonlocal attempts, successes
        attempts += 1
        successes += ep["success"]
        if ep["success"] or keep_failed:
            if len(writer.episodes) < episodes:
                writer.next_attempt = a + 1  # committed with the episode: where a --resume goes on
                writer.add(ep)
                bar.update(1)
        bar.set_postfix(attempts=attempts, expert_success=f"{successes / attempts:.0%}")

    bar.update(len(writer.episodes))
    if workers > 1:
        import multiprocessing as mp

        ctx = mp.get_context("spawn")
        with ctx.Pool(workers) as pool:
            next_a = writer.next_attempt
            while len(writer.episodes) < episodes and next_a < max_attempts:
                need = episodes - len(writer.episodes)
                batch = [job_args(a) for a in range(next_a, min(max_attempts, next_a + max(need, workers)))]
                first = next_a
                next_a += len(batch)
                for i, ep in enumerate(pool.imap(_worker, batch)):
                    handle(ep, first + i)
    else:
        a = writer.next_attempt
        while len(writer.episodes) < episodes and a < max_attempts:
            handle(run_episode(*job_args(a)), a)
            a += 1
    bar.close()
    summary = {"task": task, "episodes": len(writer.episodes), "attempts": attempts,
               "expert_success_rate": successes / max(attempts, 1), "frames": writer.total_frames,
               "wall_s": time.time() - t0, "out": str(out)}
    if attempts:  # (a resume of a complete collection attempts nothing and keeps the stored rates)
        writer.extra.update({"expert_attempts": attempts, "expert_success_rate": summary["expert_success_rate"]})
    writer._write_meta()
    if len(writer.episodes) < episodes:
        raise CollectionError(f"only {len(writer.episodes)}/{episodes} successful episodes after {attempts} attempts "
                              f"(--out {out} keeps them)")
    return summary


class CollectionError(RuntimeError):
    """The expert could not provide the requested episodes within the attempt budget."""


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m sim_tasks.collect", description=__doc__.split("\n\n")[0])
    p.add_argument("--task", required=True, choices=TASK_NAMES)
    p.add_argument("--episodes", type=positive_int, required=True, help="successful demonstrations to write")
    p.add_argument("--out", required=True, help="dataset root (LeRobot v2.1 layout)")
    p.add_argument("--seed", type=int, default=0, help="dataset seed: attempt a runs from seed * 100003 + a (default: 0)")
    p.add_argument("--image-size", type=positive_int, default=96,
                   help=f"square camera images, pixels, >= {MIN_IMAGE_SIZE} (default: 96)")
    add_variant_argument(p)
    p.add_argument("--workers", type=positive_int, default=1, help="processes stepping episodes in parallel (default: 1)")
    p.add_argument("--keep-failed", action="store_true", help="also write the expert's failed episodes")
    p.add_argument("--overwrite", action="store_true", help="replace an existing dataset at --out")
    p.add_argument("--resume", action="store_true",
                   help="continue an interrupted collection at --out (same flags): keeps its committed episodes")
    a = p.parse_args(argv)
    if (why := scene_error(a.task, a.variant, expert=True)) is not None:
        p.error(why)
    if a.image_size < MIN_IMAGE_SIZE:
        p.error(f"--image-size {a.image_size}: expected >= {MIN_IMAGE_SIZE} pixels (the renderer's smallest frame)")
    if a.resume and a.overwrite:
        p.error("--resume continues the dataset at --out, --overwrite replaces it: give one")
    os.environ.setdefault("MUJOCO_GL", "egl")
    try:
        summary = collect(a.task, a.episodes, a.out, seed=a.seed, image_size=a.image_size, variant=a.variant,
                          workers=a.workers, keep_failed=a.keep_failed, overwrite=a.overwrite, resume=a.resume)
    except FileExistsError as e:  # --out holds data and no --overwrite: one line, nothing touched
        p.error(str(e))
    except CollectionError as e:
        print(f"collect: {e}; check the expert (sim_tasks.expert_success) or pass --keep-failed", file=sys.stderr)
        return 1
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
