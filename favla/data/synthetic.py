"""Write LeRobot v2.1 datasets in the FAVLA contract layout, and a tiny synthetic one for tests.

``write_dataset(root, episodes, ...)`` writes real parquet files (PNG image structs, fixed-size-list vectors) plus
``meta/{info,episodes,tasks,episodes_stats}.jsonl`` atomically (into a temporary sibling, then renamed). It is the
reference writer for the layout ``sim_tasks.collect`` produces; tests of the data, training and policy code use
``make_synthetic_dataset`` when no simulator data is needed: a gripper moves in free space (sensor noise only), then
presses on a surface (contact forces with a slow ramp plus vibration), so the force-variance labels have both phases.
"""

from __future__ import annotations

import io
import json
import os
import pathlib
import shutil
import tempfile
from typing import Any, Sequence

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from PIL import Image

from favla.data.hf_features import with_hf_metadata

FPS = 30
SENSOR_RATE_HZ = 200
FORCE_WINDOW = 7


def _png(img: np.ndarray) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format="PNG", compress_level=1)
    return buf.getvalue()


def _fixed_list(x: np.ndarray) -> pa.Array:
    """Nested fixed-size-list array from ``x[T, *shape]``."""
    arr: pa.Array = pa.array(np.ascontiguousarray(x).reshape(-1))
    for n in reversed(x.shape[1:]):
        arr = pa.FixedSizeListArray.from_arrays(arr, n)
    return arr


def write_dataset(
    root: str | os.PathLike,
    episodes: Sequence[dict[str, Any]],
    *,
    task_names: Sequence[str],
    fps: int = FPS,
    extras: dict | None = None,
    robot_type: str = "favla_sim_arm",
) -> pathlib.Path:
    """Write episodes as a LeRobot v2.1 dataset at ``root`` (replaced atomically if it exists).

    Each episode dict has ``images`` {cam: uint8[T,h,w,3]}, ``state`` f32[T,7], ``force`` f32[T,7,6],
    ``force_count`` int[T], ``action`` f32[T,7], ``task_index`` int, and optional ``success``/``peak_force``.
    """
    root = pathlib.Path(root)
    root.parent.mkdir(parents=True, exist_ok=True)
    tmp = pathlib.Path(tempfile.mkdtemp(prefix=f".{root.name}.tmp-", dir=root.parent))
    try:
        (tmp / "meta").mkdir()
        cams = list(episodes[0]["images"])
        first = episodes[0]
        features: dict[str, dict] = {}
        for cam in cams:
            h, w, _ = first["images"][cam].shape[1:]
            features[f"observation.images.{cam}"] = {"dtype": "image", "shape": [h, w, 3], "names": ["height", "width", "channel"]}
        features["observation.state"] = {"dtype": "float32", "shape": [7], "names": ["x", "y", "z", "roll", "pitch", "yaw", "gripper"]}
        features["observation.force"] = {"dtype": "float32", "shape": list(first["force"].shape[1:]),
                                         "names": ["sample", "fx", "fy", "fz", "tx", "ty", "tz"]}
        features["observation.force_count"] = {"dtype": "int64", "shape": [1], "names": None}
        features["action"] = {"dtype": "float32", "shape": [7], "names": ["dx", "dy", "dz", "droll", "dpitch", "dyaw", "gripper"]}
        for name, dt in (("timestamp", "float32"), ("frame_index", "int64"), ("episode_index", "int64"),
                         ("index", "int64"), ("task_index", "int64")):
            features[name] = {"dtype": dt, "shape": [1], "names": None}
        total, ep_rows, stats_rows = 0, [], []
        for i, ep in enumerate(episodes):
            n = len(ep["state"])
            cols: dict[str, pa.Array] = {}
            img_type = pa.struct([("bytes", pa.binary()), ("path", pa.string())])
            for cam in cams:
                cols[f"observation.images.{cam}"] = pa.array(
                    [{"bytes": _png(im), "path": None} for im in ep["images"][cam]], type=img_type
                )
            cols["observation.state"] = _fixed_list(np.asarray(ep["state"], np.float32))
            cols["observation.force"] = _fixed_list(np.asarray(ep["force"], np.float32))
            cols["observation.force_count"] = pa.array(np.asarray(ep["force_count"], np.int64))
            cols["action"] = _fixed_list(np.asarray(ep["action"], np.float32))
            cols["timestamp"] = pa.array((np.arange(n) / fps).astype(np.float32))
            cols["frame_index"] = pa.array(np.arange(n, dtype=np.int64))
            cols["episode_index"] = pa.array(np.full(n, i, np.int64))
            cols["index"] = pa.array(np.arange(total, total + n, dtype=np.int64))
            cols["task_index"] = pa.array(np.full(n, int(ep.get("task_index", 0)), np.int64))
            path = tmp / "data" / f"chunk-{i // 1000:03d}" / f"episode_{i:06d}.parquet"
            path.parent.mkdir(parents=True, exist_ok=True)
            pq.write_table(with_hf_metadata(pa.table(cols), features), path)
            row = {"episode_index": i, "tasks": [task_names[int(ep.get("task_index", 0))]], "length": n}
            for extra in ("success", "peak_force"):
                if extra in ep:
                    row[extra] = ep[extra] if isinstance(ep[extra], bool) else float(ep[extra])
            ep_rows.append(row)
            st = {}
            for key, arr in (("observation.state", ep["state"]), ("action", ep["action"])):
                a = np.asarray(arr, np.float64)
                st[key] = {"min": a.min(0).tolist(), "max": a.max(0).tolist(), "mean": a.mean(0).tolist(),
                           "std": a.std(0).tolist(), "count": [n]}
            stats_rows.append({"episode_index": i, "stats": st})
            total += n
        info = {
            "codebase_version": "v2.1", "robot_type": robot_type, "total_episodes": len(episodes),
            "total_frames": total, "total_tasks": len(task_names), "total_videos": 0,
            "total_chunks": (len(episodes) - 1) // 1000 + 1, "chunks_size": 1000, "fps": fps,
            "splits": {"train": f"0:{len(episodes)}"},
            "data_path": "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
            "video_path": None, "features": features,
            "favla": {"sensor_rate_hz": SENSOR_RATE_HZ, "physics_dt": 1 / 600, **(extras or {})},
        }
        (tmp / "meta" / "info.json").write_text(json.dumps(info, indent=2))
        with open(tmp / "meta" / "episodes.jsonl", "w") as f:
            f.writelines(json.dumps(r) + "\n" for r in ep_rows)
        with open(tmp / "meta" / "tasks.jsonl", "w") as f:
            f.writelines(json.dumps({"task_index": k, "task": t}) + "\n" for k, t in enumerate(task_names))
        with open(tmp / "meta" / "episodes_stats.jsonl", "w") as f:
            f.writelines(json.dumps(r) + "\n" for r in stats_rows)
        if root.exists():
            old = root.with_name(f".{root.name}.old-{os.getpid()}")
            root.rename(old)
            tmp.rename(root)
            shutil.rmtree(old, ignore_errors=True)
        else:
            tmp.rename(root)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return root


def force_counts(num_frames: int, fps: int = FPS, rate: int = SENSOR_RATE_HZ) -> np.ndarray:
    """Samples that arrive in each frame interval for a ``rate`` Hz sensor read at ``fps`` (6 or 7 for 200/30)."""
    edges = np.floor(np.arange(num_frames + 1) * rate / fps).astype(np.int64)
    return np.diff(edges)


def synthetic_episode(rng: np.random.Generator, length: int, image_size: int, contact_start: float = 0.5) -> dict:
    """One synthetic episode: free-space approach, then contact (see the module docstring)."""
    counts = force_counts(length)
    n_samples = int(counts.sum())
    ts = np.arange(n_samples) / SENSOR_RATE_HZ
    t_contact = contact_start * length / FPS
    noise = rng.normal(0.0, 0.05, (n_samples, 6)) * np.array([1, 1, 1, 0.01, 0.01, 0.01])
    in_contact = ts >= t_contact
    ramp = np.clip((ts - t_contact) / 0.3, 0, 1)
    vib = np.sin(2 * np.pi * 7.0 * ts[:, None] + rng.uniform(0, 2 * np.pi, 6))
    contact = (ramp[:, None] * np.array([0.5, 0.5, -8.0, 0.02, 0.02, 0.005])
               + 2.0 * ramp[:, None] * vib * np.array([1, 1, 1, 0.02, 0.02, 0.01]))
    samples = (noise + in_contact[:, None] * contact).astype(np.float32)
    force = np.zeros((length, FORCE_WINDOW, 6), np.float32)
    ends = np.cumsum(counts)
    for t in range(length):
        force[t, : counts[t]] = samples[ends[t] - counts[t] : ends[t]]
    start = rng.uniform(-0.1, 0.1, 3)
    pos = start + np.linspace(0, 1, length)[:, None] * (np.array([0.0, 0.0, 0.05]) - start) * np.array([1, 1, 1])
    rpy = np.zeros((length, 3)) + rng.normal(0, 0.01, (length, 3)).cumsum(0) * 0.1
    grip = np.where(np.arange(length) < int(0.8 * length), 0.04, 0.0)
    state = np.concatenate([pos, rpy, grip[:, None]], 1).astype(np.float32)
    delta = np.diff(state[:, :6], axis=0, append=state[-1:, :6])
    action = np.concatenate([delta, grip[:, None]], 1).astype(np.float32)
    ys, xs = np.mgrid[0:image_size, 0:image_size] / image_size
    images = {}
    for cam, phase in (("head", 0.0), ("wrist", 1.0)):
        frames = np.empty((length, image_size, image_size, 3), np.uint8)
        for t in range(length):
            cx, cy = 0.5 + 2 * state[t, 0], 0.5 + 2 * state[t, 1]
            blob = np.exp(-((xs - cx) ** 2 + (ys - cy) ** 2) / 0.02)
            frames[t, ..., 0] = (255 * blob).astype(np.uint8)
            frames[t, ..., 1] = (128 + 100 * np.sin(6 * xs + phase + t / 10)).astype(np.uint8)
            frames[t, ..., 2] = rng.integers(0, 40, (image_size, image_size), dtype=np.uint8)
        images[cam] = frames
    return {"images": images, "state": state, "force": force, "force_count": counts, "action": action,
            "task_index": 0, "success": True, "peak_force": float(np.abs(samples[:, :3]).max())}


def make_synthetic_dataset(
    root: str | os.PathLike, *, num_episodes: int = 3, lengths: Sequence[int] | None = None, image_size: int = 32,
    seed: int = 0, instruction: str = "press the peg onto the plate", task: str = "synthetic",
) -> pathlib.Path:
    """Write a small synthetic dataset (contract layout, real parquet) and return its path; ``task`` is the sim task
    ``meta/info.json`` names (none of the four by default)."""
    rng = np.random.default_rng(seed)
    lengths = list(lengths) if lengths is not None else [40 + 10 * i for i in range(num_episodes)]
    eps = [synthetic_episode(rng, n, image_size) for n in lengths]
    return write_dataset(root, eps, task_names=[instruction], extras={"task": task, "image_size": image_size})
