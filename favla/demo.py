"""End-to-end demo (``make demo`` = ``python -m favla.demo``): collect → train → evaluate → plot, offline, on CPU.

1. collect a small gear-assembly dataset with the scripted expert (``sim_tasks.collect``; MuJoCo C physics, EGL
   rendering) into ``runs/demo/data``;
2. train a tiny FAVLA (the ``demo`` training config: tiny model, a few hundred steps) into ``runs/demo/checkpoint``;
3. evaluate it in closed loop on the same task, force-adaptive inference (N_max = 4) against static n = 1, on a few
   seeded trials (``favla.evaluate``); print the table and write ``runs/demo/eval.{json,md}``, the success /
   peak-force plots and the frequency-trace figure ``runs/demo/frequency_trace.png``.

4. evaluate the committed pretrained tiny FAVLA (``experiments/checkpoints/gear_favla_tiny``: the CPU-scale recipe,
   50 demonstrations, 8000 steps; its ``reference.json`` records the recipe and the data digest) the same way, after
   checking that it still gives its recorded actions under the current model code: the smoke model of steps 1-3
   shows the pipeline runs, this one what a trained policy does (``--pretrained-trials``, 0 skips it).

Budget on 2 CPU cores: about 80 s from an empty compile cache, 50 s when re-run (README; the compiles are
cached under ``.cache/jax`` for the next run). Progress is printed throughout. Re-running reuses the dataset and the
checkpoint when they exist (``--fresh`` starts over). A tiny model trained for minutes is a smoke test of the
pipeline, not a good policy: expect low success rates.

    python -m favla.demo [--out runs/demo] [--episodes 8] [--train-steps 300] [--trials 8] [--fresh]
    python -m favla.demo --export-pretrained CKPT --data DIR --recipe "..."   # refresh the committed checkpoint
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import pathlib
import shutil
import sys
import time
from typing import Callable, Sequence

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("WANDB_MODE", "offline")
os.environ.setdefault("WANDB_SILENT", "true")


def _log(msg: str) -> None:
    print(msg, flush=True)


def ensure_dataset(task: str, out: str | os.PathLike, *, episodes: int, image_size: int, seed: int = 0,
                   log: Callable[[str], None] = _log, progress: bool = True) -> pathlib.Path:
    """Collect ``episodes`` expert demonstrations of ``task`` into ``out`` unless a dataset is already there."""
    out = pathlib.Path(out)
    if (out / "meta" / "info.json").is_file():
        log(f"[collect] reusing dataset {out}")
        return out
    from sim_tasks.collect import collect

    t0 = time.time()
    log(f"[collect] {episodes} expert episodes of {task} at {image_size}px -> {out}")
    summary = collect(task, episodes, out, seed=seed, image_size=image_size, overwrite=True, progress=progress)
    log(f"[collect] done in {time.time() - t0:.0f}s: {summary['episodes']} episodes, {summary['frames']} frames, "
        f"expert success {summary['expert_success_rate']:.0%}")
    return out


def train_checkpoint(config: str, *, data_dir: str | os.PathLike, checkpoint_dir: str | os.PathLike,
                     steps: int | None = None, batch_size: int | None = None, model_size: str | None = None,
                     variant: str | None = None, wandb_mode: str = "offline", progress_bar: bool = True,
                     log: Callable[[str], None] = _log, **overrides) -> pathlib.Path:
    """Train ``config`` (``configs.get_config``) on ``data_dir`` into ``checkpoint_dir`` unless it holds a
    checkpoint already; returns the checkpoint dir."""
    import configs
    from favla.training.checkpoint import checkpoint_steps

    ckpt = pathlib.Path(checkpoint_dir)
    if checkpoint_steps(ckpt):
        log(f"[train] reusing checkpoint {ckpt} (steps {checkpoint_steps(ckpt)})")
        return ckpt
    from favla.training.trainer import train

    cfg = configs.get_config(config)
    repl = dict(data_dir=str(data_dir), checkpoint_dir=str(ckpt), overwrite=True, wandb_mode=wandb_mode,
                progress_bar=progress_bar, **overrides)
    if steps is not None:
        repl.update(num_train_steps=steps, save_interval=steps, warmup_steps=min(cfg.warmup_steps, max(steps // 10, 0)),
                    log_interval=max(1, min(cfg.log_interval, steps)))
    if batch_size is not None:
        repl["batch_size"] = batch_size
    if model_size is not None:
        repl["model_size"] = model_size
    if variant is not None:
        repl["variant"] = variant
    cfg = dataclasses.replace(cfg, **repl)
    log(f"[train] {cfg.name}: {cfg.variant}_{cfg.model_size}, {cfg.num_train_steps} steps, batch {cfg.batch_size} "
        f"-> {ckpt}")
    t0 = time.time()
    result = train(cfg)
    last = result.history[-1] if result.history else {}
    log(f"[train] done in {time.time() - t0:.0f}s: step {int(result.state.step)}, "
        + ", ".join(f"{k}={last[k]:.4g}" for k in ("loss", "action_loss", "variance_loss") if k in last))
    return ckpt


def build_tiny_checkpoint(root: str | os.PathLike, *, episodes: int = 2, steps: int = 2, batch_size: int = 2,
                          config: str = "demo", seed: int = 0, log: Callable[[str], None] = _log) -> dict:
    """A tiny dataset + a few-step checkpoint under ``root`` (tests, notebooks, ``experiments --quick``).

    Returns ``{"data": path, "checkpoint": path, "task": task}``. Reuses what is already there.
    """
    import configs
    from favla.models import config as mcfg

    root = pathlib.Path(root)
    tc = configs.get_config(config)
    size = mcfg.get_model_config(f"{tc.variant}_{tc.model_size}").image_size
    data = ensure_dataset(tc.task, root / "data", episodes=episodes, image_size=size, seed=seed, log=log,
                          progress=False)
    ckpt = train_checkpoint(config, data_dir=data, checkpoint_dir=(root / "checkpoint").resolve(), steps=steps,
                            batch_size=batch_size, wandb_mode="disabled", progress_bar=False, log=log)
    return {"data": data, "checkpoint": ckpt, "task": tc.task}


PRETRAINED = pathlib.Path(__file__).resolve().parent.parent / "experiments" / "checkpoints" / "gear_favla_tiny"
REFERENCE_FILE = "reference.json"
# Normalized action units. The fingerprint runs in float32 whatever the checkpoint's compute dtype: in bfloat16 the
# roundings differ between CPUs (with and without AVX-512 BF16) and moved single actions by up to 0.04; in float32 a
# 1e-6 relative change of every weight moves them by ~2e-5.
REFERENCE_ATOL = 2e-3


def reference_actions(ckpt: str | os.PathLike):
    """The checkpoint's actions (normalized, f32[2, H, a]) for a fixed observation and noise
    (``favla.models.testing.make_obs`` seed 0, noise from key 0), computed in float32 (weights upcast): a fingerprint
    of the weights under the current model code, the same on every CPU (:data:`REFERENCE_ATOL`)."""
    import dataclasses

    import jax
    import jax.numpy as jnp
    import numpy as np

    from favla.models import model as fmodel
    from favla.models.testing import make_obs
    from favla.training.checkpoint import load_for_inference

    params, cfg, _, _ = load_for_inference(ckpt)
    cfg = dataclasses.replace(cfg, dtype="float32")
    params = jax.tree.map(lambda x: x.astype(jnp.float32) if jnp.issubdtype(x.dtype, jnp.floating) else x, params)
    obs = make_obs(cfg, 2, seed=0)
    noise = jax.random.normal(jax.random.key(0), (2, cfg.action_horizon, cfg.action_dim))
    return np.asarray(fmodel.denoise(params, cfg, fmodel.prefill(params, cfg, obs), obs, noise), np.float32)


def check_pretrained(ckpt: str | os.PathLike = PRETRAINED) -> dict:
    """Raise ``SystemExit`` (one line) unless ``ckpt``'s reference actions match its ``reference.json``; returns the
    record (recipe, data digest, training machine)."""
    import json

    import numpy as np

    ckpt = pathlib.Path(ckpt)
    ref_path = ckpt / REFERENCE_FILE
    if not ref_path.is_file():
        raise SystemExit(f"{ref_path}: missing; the pretrained checkpoint is incomplete (restore it from git)")
    ref = json.loads(ref_path.read_text())
    got, want = reference_actions(ckpt), np.asarray(ref["reference_actions"], np.float32)
    err = float(np.max(np.abs(got - want))) if got.shape == want.shape else float("inf")
    if not err <= REFERENCE_ATOL:
        raise SystemExit(f"{ckpt}: its actions for the reference observation differ from the recorded ones by {err:.3g} "
                         f"(> {REFERENCE_ATOL}): the model code changed since it was trained; retrain it with the "
                         f"recipe in {ref_path} and refresh it with `python -m favla.demo --export-pretrained`")
    return ref


def export_pretrained(ckpt: str | os.PathLike, *, data: str | os.PathLike, recipe: str,
                      out: str | os.PathLike = PRETRAINED) -> pathlib.Path:
    """Copy ``ckpt`` without optimizer state to ``out`` and record its recipe, the data's content digest and its
    reference actions in ``out/reference.json``."""
    import json
    import platform

    from favla.data.lerobot import LeRobotDataset
    from favla.io import write_text_atomic
    from favla.training.checkpoint import export_for_inference

    out = export_for_inference(ckpt, out)
    ref = {"recipe": recipe, "data": str(data), "data_content_digest": LeRobotDataset(data).content_digest(),
           "exported_on": platform.platform(), "reference_dtype": "float32",
           "reference_actions": reference_actions(out).tolist()}
    write_text_atomic(out / REFERENCE_FILE, json.dumps(ref))
    return out


def evaluate_pretrained(out: pathlib.Path, *, trials: int, n_max: int, seed: int) -> dict:
    """Step 4: the committed checkpoint, checked against its reference, static n = 1 against adaptive."""
    from favla.evaluate import make_settings, run_evaluation
    from favla.policy.config import default_cycle_length
    from favla.policy.loading import peek_model_config

    ref = check_pretrained(PRETRAINED)
    _log(f"[pretrained] {PRETRAINED.name}: reference actions match; trained by: {ref['recipe']}")
    cycle = default_cycle_length(peek_model_config(PRETRAINED).action_horizon)
    settings = make_settings([1], [min(n_max, cycle)], cycle_length=cycle, seed=seed)
    return run_evaluation(checkpoint=PRETRAINED, settings=settings, trials=trials, num_worlds=trials,
                          seed=1000 + seed, trace=True, out_json=out / "pretrained_eval.json",
                          title="demo: the committed tiny FAVLA on gear (trained 8000 steps on 50 demonstrations)")


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m favla.demo", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    p.add_argument("--out", default="runs/demo")
    p.add_argument("--config", default="demo", help="training config (default: demo = tiny FAVLA on gear)")
    p.add_argument("--episodes", type=int, default=8, help="expert demonstrations to collect")
    p.add_argument("--image-size", type=int, default=None, help="render size (default: the model's image size)")
    p.add_argument("--train-steps", type=int, default=None, help="training steps (default: the config's)")
    p.add_argument("--trials", type=int, default=8, help="evaluation episodes per setting")
    p.add_argument("--num-worlds", type=int, default=8)
    p.add_argument("--n-max", type=int, default=4, help="N_max of the adaptive setting")
    p.add_argument("--max-steps", type=int, default=None, help="cap on control steps per evaluation episode")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--fresh", action="store_true", help="delete OUT first (re-collect, re-train)")
    p.add_argument("--pretrained-trials", type=int, default=20,
                   help="trials of the committed pretrained checkpoint per setting (0: skip step 4)")
    p.add_argument("--export-pretrained", metavar="CKPT", default=None,
                   help="instead of the demo: copy CKPT to experiments/checkpoints/gear_favla_tiny (with --data, "
                        "--recipe)")
    p.add_argument("--data", default=None, help="with --export-pretrained: the dataset CKPT was trained on")
    p.add_argument("--recipe", default=None, help="with --export-pretrained: the command that trained CKPT")
    args = p.parse_args(argv)
    if args.export_pretrained:
        if not (args.data and args.recipe):
            p.error("--export-pretrained needs --data DIR and --recipe 'COMMAND'")
        _log(f"exported to {export_pretrained(args.export_pretrained, data=args.data, recipe=args.recipe)}")
        return 0

    from favla.cache import enable_compilation_cache

    enable_compilation_cache()
    import configs
    from favla.models import config as mcfg

    t_all = time.time()
    out = pathlib.Path(args.out)
    if args.fresh and out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True, exist_ok=True)
    tc = configs.get_config(args.config)
    model_cfg = mcfg.get_model_config(f"{tc.variant}_{tc.model_size}")
    image_size = args.image_size or model_cfg.image_size
    timings = {}

    _log(f"== FAVLA demo: task {tc.task}, model {tc.variant}_{tc.model_size}, outputs under {out} ==")
    t0 = time.time()
    _log("== 1/3 collect ==")
    data = ensure_dataset(tc.task, out / "data", episodes=args.episodes, image_size=image_size, seed=args.seed)
    timings["collect_s"] = time.time() - t0

    t0 = time.time()
    _log("== 2/3 train ==")
    ckpt = train_checkpoint(args.config, data_dir=data, checkpoint_dir=(out / "checkpoint").resolve(),
                            steps=args.train_steps)
    timings["train_s"] = time.time() - t0

    t0 = time.time()
    _log("== 3/3 evaluate: adaptive vs static n=1 ==")
    from favla.evaluate import make_settings, run_evaluation
    from favla.policy.config import default_cycle_length

    cycle = default_cycle_length(model_cfg.action_horizon)
    n_max = min(args.n_max, cycle)
    settings = make_settings([1], [n_max], cycle_length=cycle, seed=args.seed)
    res = run_evaluation(checkpoint=ckpt, settings=settings, task=tc.task, trials=args.trials,
                         num_worlds=min(args.num_worlds, args.trials), seed=1000 + args.seed, image_size=image_size,
                         max_steps=args.max_steps, trace=True, out_json=out / "eval.json",
                         title=f"demo: tiny FAVLA on {tc.task} (tiny-scale smoke run)")
    timings["eval_s"] = time.time() - t0
    trace_png = out / "eval_trace.png"
    if trace_png.exists():
        shutil.copyfile(trace_png, out / "frequency_trace.png")
    pre = None
    if args.pretrained_trials > 0:
        t0 = time.time()
        _log("== 4/4 the committed pretrained tiny FAVLA: adaptive vs static n=1 ==")
        pre = evaluate_pretrained(out, trials=args.pretrained_trials, n_max=args.n_max, seed=args.seed)
        timings["pretrained_eval_s"] = time.time() - t0
    total = time.time() - t_all
    _log("")
    _log(res["markdown"])
    if pre is not None:
        _log(pre["markdown"])
        _log(f"wrote {out / 'pretrained_eval.json'} and its plots ({out / 'pretrained_eval_trace.png'})")
    _log(f"timings: collect {timings['collect_s']:.0f}s, train {timings['train_s']:.0f}s, "
         f"evaluate {timings['eval_s']:.0f}s, pretrained {timings.get('pretrained_eval_s', 0):.0f}s, "
         f"total {total:.0f}s")
    _log(f"wrote {out / 'eval.json'}, {out / 'eval.md'}, {out / 'eval_success.png'}, {out / 'eval_peak_force.png'}, "
         f"{out / 'frequency_trace.png'}")
    from favla.policy.report import write_json

    write_json(out / "timings.json", {**timings, "total_s": total})
    return 0


if __name__ == "__main__":
    sys.exit(main())
