"""How fresh is the executed action? Each temporal-ensemble mode at n AE calls per cycle, from the runtime's weights.

In steady state (calls at the schedule's offsets in every cycle, every chunk covering E steps), at each step of a
cycle: how many chunks take part, the normalized weight of the newest one, and the weighted mean age (steps since
it was predicted) of what is executed. It reads ``favla.policy.ensemble.ensemble_weights`` and
``favla.policy.schedule.call_offsets_np``, so it describes exactly what the runtime does.

    python -m experiments.ensemble_staleness [--cycle-length 4] [--horizon 8] [--n 1 2 4] [--out DIR]
"""

from __future__ import annotations

import argparse
import json
import pathlib

import jax.numpy as jnp
import numpy as np

from favla.policy import ensemble as ens
from favla.policy.schedule import call_offsets_np


def staleness(n: int, mode: str, *, cycle_length: int, horizon: int, m: float = 0.01) -> dict:
    """Means over the C steps of a steady-state cycle: chunks blended, weight of the newest, mean age."""
    c, e = cycle_length, horizon
    cycles = 2 + e // c + 1
    starts = [k * c + o for k in range(cycles + 2) for o in call_offsets_np(n, c)]
    t0 = (cycles - 1) * c  # a cycle late enough that every covering chunk exists
    rows = []
    for t in range(t0, t0 + c):
        live = [k for k in starts if k <= t < k + e]
        st = np.full((1, e), -(2**30), np.int32)
        st[0, : len(live)] = live
        w, _ = ens.ensemble_weights(jnp.asarray(st), jnp.asarray(t, jnp.int32), e, m, mode, c)
        w = np.asarray(w)[0]
        w = w / w.sum()
        used = w > 0
        newest = int(np.argmax(np.where(used, st[0], -(2**30))))
        rows.append((used.sum(), w[newest], float((w * (t - st[0]))[used].sum())))
    chunks, w_new, age = np.mean(rows, axis=0)
    return {"n": n, "mode": mode, "chunks_blended": float(chunks), "newest_weight": float(w_new),
            "mean_age_steps": age}


def main(argv=None) -> list[dict]:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--cycle-length", type=int, default=4, help="C (the tiny models' 4)")
    p.add_argument("--horizon", type=int, default=8, help="execution horizon E (the tiny models' H = 8)")
    p.add_argument("--n", type=int, nargs="+", default=[1, 2, 4])
    p.add_argument("--ensemble-m", type=float, default=0.01)
    p.add_argument("--out", default=None, help="write ensemble_staleness.{json,md} here")
    args = p.parse_args(argv)
    bad = [n for n in args.n if not 1 <= n <= args.cycle_length]
    if bad:
        p.error(f"--n: each value must be in [1, --cycle-length {args.cycle_length}], got {bad}")
    rows = [staleness(n, mode, cycle_length=args.cycle_length, horizon=args.horizon, m=args.ensemble_m)
            for n in args.n for mode in ens.MODES]
    md = [f"C = {args.cycle_length}, E = {args.horizon}, m = {args.ensemble_m}; means over a steady-state cycle", "",
          "| n | ensemble | chunks blended | weight of the newest chunk | mean age of the executed prediction (steps) |",
          "|---|---|---|---|---|"]
    md += [f"| {r['n']} | {r['mode']} | {r['chunks_blended']:.2f} | {r['newest_weight']:.2f} | "
           f"{r['mean_age_steps']:.2f} |" for r in rows]
    print("\n".join(md))
    if args.out:
        out = pathlib.Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "ensemble_staleness.json").write_text(json.dumps({"args": vars(args), "rows": rows}, indent=1))
        (out / "ensemble_staleness.md").write_text("\n".join(md) + "\n")
    return rows


if __name__ == "__main__":
    main()
