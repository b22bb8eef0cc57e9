"""What the wrist force looks like when the scripted expert lets go: the gear hypothesis of ``cause_ablation``.

The force-reading methods fail gear by releasing the gear before it is seated. This reads a demonstration dataset
(LeRobot v2.1 parquet, as ``sim_tasks.collect`` writes it) and prints, per frame around the first frame whose
gripper action opens, the mean over episodes of the frame's mean force magnitude ``|F|`` (N, the sensor-rate
samples of the frame), next to the largest ``|F|`` of each episode before that window: if the press just before
the release is no stronger than earlier contacts, force magnitude alone cannot tell a seating press from them.

    python -m experiments.release_force --data runs/cpu_cause/data/gear [--before 20 --after 2] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import pathlib

import numpy as np
import pyarrow.parquet as pq

OPEN_WIDTH = 0.05  # m: a gripper action above this opens the hand (the experts hold at 0.034 and open to the maximum)


def frame_force(force: list, count: int) -> float:
    """Mean ``|F|`` (force components 0..2) over a frame's ``count`` valid sensor samples (at least the first)."""
    f = np.asarray(force, np.float64)[: max(int(count), 1), :3]
    return float(np.mean(np.linalg.norm(f, axis=1)))


def release_profile(episodes: list[tuple[np.ndarray, np.ndarray]], before: int, after: int) -> dict:
    """``episodes``: (``|F|`` per frame, gripper action per frame). The mean ``|F|`` at offsets -before..+after of
    each episode's first opening frame, and the per-episode peak ``|F|`` before offset -before; episodes that open
    earlier than ``before`` frames in (or never) are skipped and counted."""
    rows, peaks, skipped = [], [], 0
    for fn, grip in episodes:
        opened = np.flatnonzero(grip > OPEN_WIDTH)
        if not len(opened) or opened[0] < before or opened[0] + after >= len(fn):
            skipped += 1
            continue
        k = int(opened[0])
        rows.append(fn[k - before:k + after + 1])
        peaks.append(float(fn[:k - before].max()) if k > before else float("nan"))
    if not rows:
        raise SystemExit(f"no episode opens the gripper at least {before} frames in: nothing to profile")
    prof = np.mean(rows, axis=0)
    return {"offsets": list(range(-before, after + 1)), "mean_force_n": [round(float(x), 3) for x in prof],
            "peak_before_window_n_median": float(np.nanmedian(peaks)), "episodes": len(rows), "skipped": skipped}


def load(data: pathlib.Path) -> list[tuple[np.ndarray, np.ndarray]]:
    files = sorted((data / "data").glob("chunk-*/episode_*.parquet"))
    if not files:
        raise SystemExit(f"--data {data}: no data/chunk-*/episode_*.parquet (expected a sim_tasks.collect dataset)")
    out = []
    for f in files:
        t = pq.read_table(f, columns=["observation.force", "observation.force_count", "action"]).to_pydict()
        fn = np.array([frame_force(x, c) for x, c in zip(t["observation.force"], t["observation.force_count"])])
        out.append((fn, np.array([a[6] for a in t["action"]])))
    return out


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", type=pathlib.Path, required=True, help="a sim_tasks.collect dataset root")
    p.add_argument("--before", type=int, default=20)
    p.add_argument("--after", type=int, default=2)
    p.add_argument("--json", type=pathlib.Path, default=None)
    args = p.parse_args(argv)
    r = release_profile(load(args.data), args.before, args.after) | {"data": str(args.data)}
    print("| frame vs first open | " + " | ".join(map(str, r["offsets"])) + " |")
    print("|---|" + "---|" * len(r["offsets"]))
    print("| mean |F| (N) | " + " | ".join(f"{x:.2f}" for x in r["mean_force_n"]) + " |")
    print(f"\npeak |F| before the window, median over {r['episodes']} episodes: "
          f"{r['peak_before_window_n_median']:.2f} N ({r['skipped']} skipped)")
    if args.json:
        tmp = args.json.with_suffix(".tmp")
        tmp.write_text(json.dumps(r, indent=1))
        tmp.replace(args.json)
    return r


if __name__ == "__main__":
    main()
