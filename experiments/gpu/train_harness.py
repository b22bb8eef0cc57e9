"""LoRA training-step throughput at favla_full (own harness, independent of the training workstream's loop).

Same semantics as favla.training.state.make_train_step: gradients w.r.t. the TRAINABLE leaves only (LoRA factors +
new force/variance/action modules; frozen base weights are closed-over inputs, no gradient, no Adam state), AdamW on
those, the state donated. Parameters stored in float32 (as the training workstream stores them), compute bf16.
"""

from __future__ import annotations

import statistics
import time

import jax
import jax.numpy as jnp
import optax

from favla.bench import flops
from favla.models import config as mcfg
from favla.models import model, testing


def bench(b: int, remat: bool = True, steps: int = 6, log=print, param_dtype: str = "float32", config: str = "favla_full") -> dict:
    cfg = mcfg.get_model_config(config, dtype="bfloat16", param_dtype=param_dtype, lora=True, remat=remat)
    params = jax.jit(model.init_params, static_argnums=0)(cfg, jax.random.key(0))
    mask = jax.tree.leaves(model.trainable_mask(params, cfg))
    leaves, tdef = jax.tree.flatten(params)
    train = [x for x, m in zip(leaves, mask) if m]
    frozen = [x for x, m in zip(leaves, mask) if not m]
    del params, leaves
    tx = optax.adamw(1e-4, weight_decay=1e-10)
    opt = jax.jit(tx.init)(train)
    batch = testing.make_batch(cfg, b)

    def step(train, opt, frozen, batch, rng):
        def loss_fn(tl):
            it, fz = iter(tl), iter(frozen)
            p = jax.tree.unflatten(tdef, [next(it) if m else next(fz) for m in mask])
            return model.compute_loss(p, cfg, rng, batch, train=True)

        (loss, met), g = jax.value_and_grad(loss_fn, has_aux=True)(train)
        upd, opt = tx.update(g, opt, train)
        return optax.apply_updates(train, upd), opt, loss

    t = time.time()
    f = jax.jit(step, donate_argnums=(0, 1))
    c = f.lower(train, opt, frozen, batch, jax.random.key(1)).compile()
    comp = time.time() - t
    ma = c.memory_analysis()
    ts = []
    for i in range(steps):
        t = time.perf_counter()
        train, opt, loss = c(train, opt, frozen, batch, jax.random.key(i))
        jax.block_until_ready(loss)
        ts.append((time.perf_counter() - t) * 1e3)
    med = statistics.median(ts[2:])
    try:
        pk = jax.devices()[0].memory_stats()["peak_bytes_in_use"]
    except Exception:  # noqa: BLE001
        pk = None
    fl = flops.train_step_cost(cfg, b).flops
    r = {"batch": b, "remat": remat, "param_dtype": param_dtype, "compile_s": comp, "step_ms": ts,
         "median_ms": med, "samples_per_s": b / (med * 1e-3), "loss": float(loss), "flops": fl,
         "achieved_tflops": fl / (med * 1e-3) / 1e12, "peak_bytes": pk,
         "temp_bytes": getattr(ma, "temp_size_in_bytes", None)}
    log(f"train b={b} remat={remat}: {med:.1f} ms/step, {r['samples_per_s']:.1f} samples/s, "
        f"{r['achieved_tflops']:.0f} TFLOP/s, compile {comp:.0f}s, temp {r['temp_bytes']}")
    del train, opt, frozen
    return r


def main() -> None:
    import argparse
    import json
    import os
    import traceback

    ap = argparse.ArgumentParser()
    ap.add_argument("--config", default="favla_full")
    ap.add_argument("--runs", nargs="+", default=["8:1", "8:0"], help="batch:remat pairs")
    ap.add_argument("--budget-s", type=float, default=300)
    ap.add_argument("--out", default=os.path.join(os.environ.get("OUT", "/tmp"), "train.json"))
    args = ap.parse_args()
    t0 = time.time()
    res = {"device": jax.devices()[0].device_kind, "runs": {}}
    for spec in args.runs:
        if time.time() - t0 > args.budget_s:
            res["runs"][spec] = "skipped: out of time"
            continue
        b, remat = (int(x) for x in spec.split(":"))
        try:
            res["runs"][spec] = bench(b, remat=bool(remat), config=args.config)
        except Exception:  # noqa: BLE001 - e.g. out of memory at a large batch: record and go on
            res["runs"][spec] = {"error": traceback.format_exc()[-2000:]}
            print("train", spec, "failed:", traceback.format_exc()[-400:], flush=True)
        with open(args.out, "w") as f:
            json.dump(res, f, indent=1, default=str)


if __name__ == "__main__":
    main()
