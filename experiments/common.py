"""Shared machinery of the experiment scripts: checkpoints per (task, variant), cached evaluations, labels.

Every script takes ``--checkpoint-root`` (default ``checkpoints``; checkpoint of (task, variant) =
``<root>/<config>`` where config is ``<task>`` for FAVLA and ``<task>_<variant>`` otherwise — the ``configs``
registry's names and ``favla.train``'s default checkpoint dirs) and writes under ``--out`` (default
``experiments/results``).

``--quick`` runs the whole pipeline at tiny scale for a smoke test: missing checkpoints are CREATED (2 expert
demonstrations per task at 32 px, a tiny model trained for a few steps) under ``runs/experiments_quick``; episodes are
capped and trials are few; outputs go to ``experiments/results/quick`` and are labelled as tiny-scale smoke results
(they say nothing about the methods).

Evaluations are cached per (config, setting, trials, seed, step cap) in ``<out>/evals`` so that scripts sharing an
evaluation (main comparison and peak force; component and frequency ablations) do not run it twice; ``--no-cache``
recomputes.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import pathlib
import re
import sys
import time
from typing import Sequence

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("WANDB_SILENT", "true")

REPO = pathlib.Path(__file__).resolve().parent.parent
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from favla.cache import enable_compilation_cache  # noqa: E402

enable_compilation_cache()  # every script reuses compiled train steps / policies across processes and tasks

from favla.evaluate import Setting, git_commit, machine_info, make_settings, run_evaluation  # noqa: E402
from favla.policy import report  # noqa: E402
from favla.policy.config import default_cycle_length  # noqa: E402
from sim_tasks.core import positive_int  # noqa: E402
from sim_tasks.tasks import TASK_NAMES as TASKS  # noqa: E402

# Paper trial counts (Experiments, "Evaluation Metrics"); a task the paper does not have gets DEFAULT_TRIALS.
PAPER_TRIALS = {"usb": 25, "gear": 30, "box": 20, "wipe": 10}
DEFAULT_TRIALS = 25
METHODS = {  # display name -> model variant (all LoRA-fine-tuned pi0 variants in the paper; here trained in sim)
    "pi0": "pi0",
    "pi0+Force": "pi0_force",
    "TA-VLA": "ta_vla",
    "ForceVLA": "forcevla",
    "FAVLA": "favla",
}
QUICK_BANNER = ("**TINY-SCALE SMOKE RESULT (`--quick`)**: tiny models trained for a few steps on 2 expert "
                "demonstrations, few trials with capped episode length. These numbers only show that the pipeline "
                "runs end to end; they are NOT results about the methods and NOT the paper's claims.")


def config_name(task: str, variant: str) -> str:
    return task if variant == "favla" else f"{task}_{variant}"


def parser(description: str) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=description, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint-root", default="checkpoints", help="dir holding one checkpoint dir per config")
    p.add_argument("--out", default=None, help="results dir (default runs/experiments[/quick])")
    p.add_argument("--quick", action="store_true", help="tiny-scale smoke run (creates tiny checkpoints if missing)")
    p.add_argument("--trials", type=int, default=None, help="trials per setting (default: paper's count per task)")
    p.add_argument("--num-worlds", type=int, default=25)
    p.add_argument("--sim-threads", type=positive_int, default=1,
                   help="threads that step and render a batch's worlds (favla.evaluate --sim-threads)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--n-max", type=int, default=4, help="N_max of adaptive inference")
    p.add_argument("--static-n", type=int, default=1, help="n of the non-adaptive methods (1 = chunked execution)")
    p.add_argument("--cycle-length", type=int, default=None, help="default min(8, H/2)")
    p.add_argument("--max-steps", type=int, default=None, help="cap on control steps per episode")
    p.add_argument("--backend", default="cpu")
    p.add_argument("--no-cache", action="store_true")
    p.add_argument("--quick-train-steps", type=int, default=4)
    p.add_argument("--quick-root", default="runs/experiments_quick")
    p.add_argument("--note", default="", help="text put at the top of the markdown (e.g. the scale of the run)")
    return p


def finalize_args(args: argparse.Namespace) -> argparse.Namespace:
    if args.out is None:  # results worth committing are copied into experiments/results/ by hand, with a README
        args.out = str(pathlib.Path("runs") / "experiments" / ("quick" if args.quick else ""))
    if args.quick:
        args.checkpoint_root = str(pathlib.Path(args.quick_root) / "checkpoints")
        if args.trials is None:
            args.trials = 2
        if args.max_steps is None:
            args.max_steps = 48
        args.num_worlds = min(args.num_worlds, 2)
    return args


def trials_for(args, task: str) -> int:
    return args.trials if args.trials is not None else PAPER_TRIALS.get(task, DEFAULT_TRIALS)


def log(msg: str) -> None:
    print(msg, flush=True)


def checkpoint_for(args, task: str, variant: str) -> pathlib.Path:
    """The checkpoint dir of (task, variant); in ``--quick`` mode a tiny one is trained when missing."""
    from favla.training.checkpoint import checkpoint_steps

    name = config_name(task, variant)
    ckpt = (pathlib.Path(args.checkpoint_root) / name).resolve()
    if checkpoint_steps(ckpt):
        return ckpt
    if not args.quick:
        raise SystemExit(f"missing checkpoint {ckpt}: train it with `python -m favla.train --config {name} "
                         f"--checkpoint-dir {ckpt}` (or run with --quick for a tiny-scale smoke run)")
    from favla.demo import ensure_dataset, train_checkpoint

    data = ensure_dataset(task, pathlib.Path(args.quick_root) / "data" / task, episodes=2, image_size=32,
                          seed=args.seed, log=log, progress=False)
    return train_checkpoint(name, data_dir=data, checkpoint_dir=ckpt, steps=args.quick_train_steps, batch_size=2,
                            model_size="tiny", wandb_mode="disabled", progress_bar=False, log=log)


def slug(s: str) -> str:
    return re.sub(r"[^A-Za-z0-9]+", "_", s).strip("_")


def _stale(cached: dict, ckpt: pathlib.Path) -> bool:
    """Whether a cached summary came from another checkpoint that exists on this machine. A cached path that does
    not exist here (results committed from another clone) is trusted, so committed tables re-plot without their
    checkpoints."""
    src = cached.get("checkpoint")
    return bool(src) and pathlib.Path(src).is_dir() and ckpt.is_dir() and pathlib.Path(src).resolve() != ckpt


def evaluate(args, task: str, variant: str, settings: Sequence[Setting],
             evals_dir: pathlib.Path | None = None) -> dict[str, dict]:
    """Summaries per setting label for (task, variant), from the cache (``evals_dir``, default ``<out>/evals``)
    or by running the evaluation. A cached summary of a different checkpoint on this machine is re-evaluated."""
    name = config_name(task, variant)
    trials = trials_for(args, task)
    cache_dir = pathlib.Path(evals_dir or pathlib.Path(args.out) / "evals") / name
    key = f"t{trials}_s{args.seed}_m{args.max_steps}" + (f"_th{args.sim_threads}" if args.sim_threads > 1 else "")
    want = (pathlib.Path(args.checkpoint_root) / name).resolve()
    out: dict[str, dict] = {}
    todo = []
    for s in settings:
        path = cache_dir / f"{slug(s.label)}__{key}.json"
        cached = json.loads(path.read_text()) if path.is_file() and not args.no_cache else None
        if cached is not None and _stale(cached, want):
            log(f"cached {path} is from {cached['checkpoint']}, not {want}: re-evaluating")
            cached = None
        if cached is not None:
            out[s.label] = cached
        else:
            todo.append((s, path))
    if todo:
        ckpt = checkpoint_for(args, task, variant)
        res = run_evaluation(checkpoint=ckpt, settings=[s for s, _ in todo], task=task, trials=trials,
                             num_worlds=min(args.num_worlds, trials), seed=args.seed, backend=args.backend,
                             sim_threads=args.sim_threads, max_steps=args.max_steps, out_json=None, log=log)
        for s, path in todo:
            summary = dict(res["settings"][s.label], checkpoint=str(ckpt), model=res["model"], commit=res["commit"])
            report.write_json(path, summary)
            out[s.label] = json.loads(path.read_text())
    return {s.label: out[s.label] for s in settings}


def cycle_length(args, variant_task=("gear", "favla")) -> int:
    """The visual cycle length: --cycle-length or min(8, H/2) of the (task, FAVLA) checkpoint."""
    if args.cycle_length:
        return args.cycle_length
    return default_cycle_length(_model_config(args, variant_task).action_horizon)


def _model_config(args, variant_task):
    from favla.policy.loading import peek_model_config

    return peek_model_config(checkpoint_for(args, *variant_task))


def check_calls_per_cycle(args, flag: str, values, cycle: int, variant_task=("gear", "favla")) -> None:
    """Reject, as ``favla.evaluate`` does and with its reason, AE calls per cycle that do not fit the cycle."""
    from favla.policy.config import calls_per_cycle_error

    for n in values:
        if not 1 <= n <= cycle:
            mc = _model_config(args, variant_task)
            why = calls_per_cycle_error(flag, n, cycle, model=mc.name, action_horizon=mc.action_horizon,
                                        cycle_given=bool(args.cycle_length))
            raise SystemExit(f"{pathlib.Path(sys.argv[0]).stem}: {why}")


def static_setting(args, n: int, cycle: int) -> Setting:
    check_calls_per_cycle(args, "--static-n", [n], cycle)
    return make_settings([n], [], cycle_length=cycle, seed=args.seed)[0]


def adaptive_setting(args, cycle: int) -> Setting:
    check_calls_per_cycle(args, "--n-max", [args.n_max], cycle)
    return make_settings([], [args.n_max], cycle_length=cycle, seed=args.seed)[0]


def write_outputs(args, name: str, *, title: str, table_md: str, data: dict, notes: str = "") -> pathlib.Path:
    """``<out>/<name>.json`` + ``<out>/<name>.md`` with provenance (command, commit, machine, date)."""
    out = pathlib.Path(args.out)
    meta = {"command": " ".join([pathlib.Path(sys.argv[0]).name] + sys.argv[1:]), "commit": git_commit(),
            "machine": machine_info(), "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
            "quick": bool(args.quick), "note": args.note, "seed": args.seed, "max_steps": args.max_steps}
    report.write_json(out / f"{name}.json", {"title": title, "meta": meta, **data})
    banner = (QUICK_BANNER + "\n\n" if args.quick else "") + (f"**Note:** {args.note}\n\n" if args.note else "")
    md = (f"# {title}\n\n{banner}{table_md}\n{notes}\n\n"
          f"Command: `{meta['command']}` — commit {meta['commit']}, {meta['date']}, {meta['machine']['platform']}\n")
    report.write_text_atomic(out / f"{name}.md", md)
    log(f"wrote {out / name}.json / .md")
    return out / f"{name}.md"


class Timer:
    def __enter__(self):
        self.t0 = time.time()
        return self

    def __exit__(self, *exc):
        self.s = time.time() - self.t0
