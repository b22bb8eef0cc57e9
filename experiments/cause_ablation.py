"""Why more action-expert calls did not help: one switch at a time, paired trials, several training seeds.

A grid of (task, method, recipe, training seed) checkpoints, each evaluated under every temporal-ensemble mode at
static n = 1, 2, 4 and adaptive N_max on the same seeded trials. Two trial splits: ``tune`` (``--tune-seed``,
where recipes and modes are chosen) and ``report`` (``--seed``, the numbers that are reported). Stages:

- ``collect``: one scripted-expert dataset per task (``sim_tasks.collect``), shared by every recipe;
- ``train``: one ``favla.train`` run per grid cell; a recipe (:data:`RECIPES`) is a list of extra training flags;
- ``eval``: one ``favla.evaluate`` run per (checkpoint, ensemble mode, split);
- ``summarize``: success pooled over training seeds with Wilson intervals, McNemar tests against static n = 1 and
  between rows, AE calls per cycle, peak force; ``<root>/summary.json`` and ``<root>/summary.md``.

``--force-mask M`` evaluates the same checkpoints with force inputs zeroed (``favla.evaluate --force-mask``, an
intervention) into their own folders; ``--force-mask-table RECIPE:MODE`` pairs them against the unmasked evaluations.

Every stage is resumable: a job whose output exists is skipped, training resumes from its last checkpoint. Jobs run
as subprocesses, ``--jobs`` at a time (logs in ``<root>/logs``); ``--deadline`` stops starting jobs after that many
seconds and ``--hard-deadline`` terminates the running ones (a device call's time limit).

    python -m experiments.cause_ablation --root runs/cause --tasks gear wipe --seeds 0 1 2 \\
        --recipes base delay delay_f40 --stages collect train eval summarize --jobs 2
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import pathlib
import shlex
import subprocess
import sys
import time

REPO = pathlib.Path(__file__).resolve().parent.parent
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from favla.policy.config import FORCE_MASKS  # noqa: E402
from favla.policy.ensemble import MODES  # noqa: E402
from favla.policy.stats import wilson_interval  # noqa: E402

# Extra `favla.train` flags per recipe, cumulative in the order the causes are tested. The tiny model's cycle is
# C = 4 control steps, so a prefix delay of C - 1 = 3 covers every call of a cycle.
RECIPES: dict[str, list[str]] = {
    "base": [],
    "delay": ["--prefix-delay", "3"],
    "delay_f40": ["--prefix-delay", "3", "--model-overrides", "remat=False", "force_latest_len=40"],
    # half the samples on a fresh prefix (the first call of every cycle), the other half delayed 1..3 frames
    "delay_p0": ["--prefix-delay", "3", "--prefix-delay-p0", "0.5"],
    # the delayed prefix, and the expert told each sample's delay (ModelConfig.prefix_age_embedding)
    "delay_age": ["--prefix-delay", "3", "--model-overrides", "remat=False", "prefix_age_embedding=3"],
    # the default training on demonstrations of the disturb scene (RECIPE_DATA): a policy learns to react only to
    # what it saw
    "disturb_demos": [],
    # the default, with half the samples trained without their force inputs (TrainConfig.force_dropout): the
    # copycat test, fixed at ChauffeurNet's 50% before any evaluation
    "drop_force": ["--force-dropout", "0.5"],
}
# Recipes that train on another scene variant's demonstrations: {recipe: variant}; that dataset is
# <root>/data/<task>_<variant>, collected with ``sim_tasks.collect --variant``.
RECIPE_DATA: dict[str, str] = {"disturb_demos": "disturb"}
# The CPU-scale training recipe (experiments/results/cpu_scale/README.md), shared by every cell.
TRAIN_FLAGS = ["--model-size", "tiny", "--batch-size", "32", "--num-train-steps", "8000", "--peak-lr", "1e-3",
               "--end-lr", "1e-5", "--warmup-steps", "200", "--save-interval", "1000", "--log-interval", "500",
               "--ema-decay", "0.999", "--max-to-keep", "1", "--wandb-mode", "disabled", "--no-progress-bar"]
METHODS = {"favla": "", "pi0": "_pi0", "pi0_force": "_pi0_force", "ta_vla": "_ta_vla", "forcevla": "_forcevla",
           # the component ablation's "+ Force-Injected AE" row: force tokens and adapter, no variance head
           "favla_adapter_only": "_favla_adapter_only"}
SPLITS = ("tune", "report")


@dataclasses.dataclass
class Job:
    name: str
    cmd: list[str]
    done: pathlib.Path  # exists once the job finished: an evaluation's JSON, else a marker the runner writes on rc 0
    after: tuple[str, ...] = ()
    threads: int = 1


def _train_flags(recipe: str, override_steps: int | None, model_size: str = "tiny",
                 peak_lr: float | None = None) -> list[str]:
    flags = list(TRAIN_FLAGS)
    flags[flags.index("--model-size") + 1] = model_size
    if peak_lr is not None:
        flags[flags.index("--peak-lr") + 1] = str(peak_lr)
    if override_steps is not None:
        flags[flags.index("--num-train-steps") + 1] = str(override_steps)
        flags[flags.index("--save-interval") + 1] = str(max(1, override_steps // 4))
    extra = RECIPES[recipe]
    if "--model-overrides" not in extra:
        extra = [*extra, "--model-overrides", "remat=False"]
    return flags + extra


def _has_checkpoint(ck: pathlib.Path) -> bool:
    """Whether a training job's checkpoint dir holds a finished step (orbax names them by the step number)."""
    return ck.is_dir() and any(p.name.isdigit() and p.is_dir() for p in ck.iterdir())


def ckpt_dir(root: pathlib.Path, task: str, method: str, recipe: str, seed: int) -> pathlib.Path:
    return root / "ckpt" / f"s{seed}" / f"{task}_{method}_{recipe}"


def eval_json(root: pathlib.Path, task: str, method: str, recipe: str, seed: int, mode: str, split: str):
    return root / "evals" / split / f"{task}_{method}_{recipe}_s{seed}_{mode}.json"


def split_dir(split: str, variant: str | None, force_mask: str | None = None) -> str:
    """The evaluations folder of ``split`` on the scene ``variant`` (``<split>_<variant>``; the split itself for
    the default scene), with the force inputs ``force_mask`` zeroed (``..._mask-<mask>``; ``favla.evaluate
    --force-mask``), so that evaluations of the same checkpoints on another variant or under an intervention are
    never pooled with them."""
    folder = split if variant in (None, "default") else f"{split}_{variant}"
    return folder if force_mask in (None, "none") else f"{folder}_mask-{force_mask}"


def _dataset(root: pathlib.Path, task: str, variant: str | None) -> tuple[str, pathlib.Path]:
    """(collect job name, dataset dir) of ``task``'s demonstrations on scene ``variant`` (None: the default)."""
    stem = task if variant is None else f"{task}_{variant}"
    return f"collect_{stem}", root / "data" / stem


def build_jobs(args) -> list[Job]:
    root, py = pathlib.Path(args.root), sys.executable
    jobs: list[Job] = []
    evals: list[tuple[int, int, Job]] = []
    for task in args.tasks:
        if "collect" in args.stages:
            for variant in [None, *sorted({RECIPE_DATA[r] for r in args.recipes if r in RECIPE_DATA})]:
                name, out = _dataset(root, task, variant)
                jobs.append(Job(name, [py, "-m", "sim_tasks.collect", "--task", task, "--episodes",
                                       str(args.episodes), "--out", str(out), "--image-size", str(args.image_size),
                                       "--workers", str(args.collect_workers),
                                       *(["--variant", variant] if variant else [])],
                                root / "markers" / name, threads=args.collect_workers))
        for method in args.methods:
            for recipe in args.recipes:
                collect, rdata = _dataset(root, task, RECIPE_DATA.get(recipe))
                for seed in args.seeds:
                    ck = ckpt_dir(root, task, method, recipe, seed)
                    tname = f"train_{task}_{method}_{recipe}_s{seed}"
                    if "train" in args.stages:
                        jobs.append(Job(tname, [py, "-m", "favla.train", "--config", f"{task}{METHODS[method]}",
                                                "--data-dir", str(rdata), "--checkpoint-dir", str(ck), "--seed",
                                                str(seed),
                                                *_train_flags(recipe, args.train_steps, args.model_size, args.peak_lr),
                                                # --resume needs a checkpoint to continue (favla.train refuses one
                                                # without: a mistyped dir must not start over silently)
                                                *(["--resume"] if _has_checkpoint(ck) else [])],
                                        ck / "DONE", after=(collect,)))
                    if "eval" not in args.stages:
                        continue
                    adaptive = ["--n-max", str(args.n_max)] if method == "favla" else []
                    for split in args.splits:
                        tune = split == "tune"
                        if tune and args.tune_seeds is not None and seed not in args.tune_seeds:
                            continue
                        static = [str(n) for n in (args.tune_static_n if tune else args.static_n)]
                        trials = args.tune_trials if tune else args.trials
                        folder = split_dir(split, args.variant, args.force_mask)
                        for mode in args.modes:
                            out = eval_json(root, task, method, recipe, seed, mode, folder)
                            evals.append((args.splits.index(split), args.modes.index(mode), Job(
                                f"eval_{folder}_{task}_{method}_{recipe}_s{seed}_{mode}",
                                [py, "-m", "favla.evaluate", "--checkpoint", str(ck), "--trials", str(trials),
                                 "--num-worlds", str(min(args.num_worlds, trials)), "--static-n", *static,
                                 *adaptive, "--ensemble", mode, "--seed", str(args.tune_seed if tune else args.seed),
                                 "--json", str(out)]
                                + (["--max-steps", str(args.max_steps)] if args.max_steps else [])
                                + (["--variant", args.variant] if args.variant not in (None, "default") else [])
                                + (["--force-mask", args.force_mask] if args.force_mask != "none" else []),
                                out, after=(tname,))))
    # Evaluations in the order of --splits, then --modes: a deadline leaves out the last-named first. With
    # --tune-first the tune split's evaluations come before the training jobs (the runner starts the first job
    # whose dependencies are done), so a choice made on it is ready while the other seeds train.
    evals = [j for *_, j in sorted(evals, key=lambda e: e[:2])]
    if args.tune_first:
        tune = [j for j in evals if j.name.startswith("eval_tune_")]
        collect = [j for j in jobs if j.name.startswith("collect_")]
        return collect + tune + [j for j in jobs if j not in collect] + [j for j in evals if j not in tune]
    return jobs + evals


def run_jobs(jobs: list[Job], *, root: pathlib.Path, slots: int, deadline: float, hard_deadline: float) -> dict:
    """Run ``jobs`` respecting ``after``; returns {name: "done" | "skipped" | "failed rc" | "not started" | ...}."""
    logs = root / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    names = {j.name for j in jobs}
    status = {j.name: "done (before)" for j in jobs if j.done.exists()}
    pending = [j for j in jobs if j.name not in status]
    running: dict[str, tuple[subprocess.Popen, Job, float]] = {}
    t0 = time.monotonic()
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    while pending or running:
        now = time.monotonic() - t0
        for name, (proc, job, started) in list(running.items()):
            rc = proc.poll()
            if rc is None and now > hard_deadline:
                proc.terminate()
                try:
                    proc.wait(20)
                except subprocess.TimeoutExpired:
                    proc.kill()
                rc = "deadline"
            if rc is None:
                continue
            del running[name]
            if rc == 0 and not job.name.startswith("eval_"):  # evaluations write their own output
                job.done.parent.mkdir(parents=True, exist_ok=True)
                job.done.write_text(f"{time.monotonic() - t0 - started:.1f}\n")
            ok = rc == 0 and job.done.exists()
            status[name] = f"done {time.monotonic() - t0 - started:.0f}s" if ok else f"failed ({rc})"
            print(f"[{now:7.1f}s] {name}: {status[name]}", flush=True)
        if now > deadline:
            for j in pending:
                status[j.name] = "not started (deadline)"
            pending = []
        launched = True
        while launched and len(running) < slots:
            launched = False
            for j in pending:
                deps = [d for d in j.after if d in names]
                if any(status.get(d, "").startswith("failed") or status.get(d, "").startswith("not") for d in deps):
                    status[j.name] = "not started (dependency failed)"
                    pending.remove(j)
                    launched = True
                    break
                if all(status.get(d, "").startswith("done") for d in deps):
                    log = open(logs / f"{j.name}.log", "w")
                    jenv = dict(env, OMP_NUM_THREADS=str(j.threads))
                    proc = subprocess.Popen(j.cmd, stdout=log, stderr=subprocess.STDOUT, env=jenv, cwd=REPO)
                    running[j.name] = (proc, j, time.monotonic() - t0)
                    pending.remove(j)
                    print(f"[{now:7.1f}s] start {j.name}: {shlex.join(j.cmd[1:])}", flush=True)
                    launched = True
                    break
        time.sleep(0.5)
    return status


# ---------------------------------------------------------------------------------------------------------------
# Summary


def _pooled(records: list[dict]) -> dict:
    """Pool per-trial success over runs (same trials per run); records are evaluate's setting summaries."""
    succ = [s for r in records for s in r["per_trial"]["success"]]
    k, n = sum(map(bool, succ)), len(succ)
    lo, hi = wilson_interval(k, n)
    per_run = [r["success_rate"] for r in records]
    peak = [p for r in records for p in r["per_trial"]["peak_force"]]
    calls = [c for r in records for c in r["per_trial"]["ae_calls_per_cycle"]]
    names = records[0].get("failure_code_names") or []
    reasons: dict[str, int] = {}
    for r in records:
        for code in r["per_trial"]["failure_reason"]:
            name = names[code] if code < len(names) else str(code)
            if name != "none":
                reasons[name] = reasons.get(name, 0) + 1
    return {"success_rate": k / n, "ci_low": lo, "ci_high": hi, "trials": n, "runs": len(records),
            "failure_reasons": dict(sorted(reasons.items(), key=lambda kv: -kv[1])),
            "per_run": per_run, "peak_force_n": sum(peak) / len(peak),
            "safety_stop_rate": sum(r["safety_stop_rate"] * r["trials"] for r in records) / n,
            "ae_calls_per_cycle": sum(calls) / len(calls)}


def _mcnemar(a: list[dict], b: list[dict]) -> dict:
    """Paired exact McNemar over the concatenated trials of matching runs (``seed_spread.paired``): trials only
    ``a`` / only ``b`` succeeded, and p."""
    from experiments.seed_spread import paired

    r = paired(a, b)
    return {"only_first": r["only_first"], "only_second": r["only_second"], "p": r["mcnemar_p"]}


def load_grid(root: pathlib.Path, split: str) -> dict:
    """{(task, method, recipe, mode): {setting label: [summary per training seed, ordered by seed]}}."""
    grid: dict = {}
    for f in sorted((root / "evals" / split).glob("*.json")):
        d = json.loads(f.read_text())
        task, method, recipe, seed, mode = _parse_name(f.stem)
        if d["task"] != task:
            raise ValueError(f"{f}: evaluated on task {d['task']!r}, but its name says {task!r}")
        for label, summ in d["settings"].items():
            base_label = label.split(" [")[0]  # "static n=1 [ens=act]" -> "static n=1"
            grid.setdefault((task, method, recipe, mode), {}).setdefault(base_label, {})[seed] = summ
    return grid


def _parse_name(stem: str) -> tuple[str, str, str, int, str]:
    for task in ("usb", "gear", "box", "wipe"):
        if stem.startswith(task + "_"):
            rest = stem[len(task) + 1:]
            for method in sorted(METHODS, key=len, reverse=True):
                if rest.startswith(method + "_"):
                    rest = rest[len(method) + 1:]
                    recipe, seed, mode = rest.rsplit("_", 2)
                    return task, method, recipe, int(seed[1:]), mode
    raise ValueError(f"evaluation file name {stem!r}: expected <task>_<method>_<recipe>_s<seed>_<mode>")


def summarize(root: pathlib.Path, split: str) -> dict:
    grid = load_grid(root, split)
    out: dict = {}
    for (task, method, recipe, mode), settings in sorted(grid.items()):
        seeds = sorted(set.intersection(*(set(v) for v in settings.values())))
        if not seeds:
            continue
        recs = {label: [v[s] for s in seeds] for label, v in settings.items()}
        row = {"seeds": seeds, "settings": {label: _pooled(r) for label, r in recs.items()}}
        ref = recs.get("static n=1")
        if ref is not None:
            for label, r in recs.items():
                if label != "static n=1":
                    row["settings"][label]["mcnemar_vs_static_1"] = _mcnemar(r, ref)
        out.setdefault(task, {}).setdefault(method, {}).setdefault(recipe, {})[mode] = row
    return out


def cumulative(root: pathlib.Path, split: str, task: str, method: str, path: list[tuple[str, str]]) -> list[dict]:
    """The ablation that adds one switch at a time: rows ``path`` = [(recipe, ensemble mode), ...], each setting
    pooled over the training seeds all rows share, and paired (exact McNemar, same trials and seeds) against the
    previous row and against the first."""
    grid = load_grid(root, split)
    cells = [grid.get((task, method, recipe, mode)) for recipe, mode in path]
    missing = [f"{r}:{m}" for (r, m), c in zip(path, cells) if c is None]
    if missing:
        raise SystemExit(f"--path: no {split} evaluations of {task}/{method} for {missing}")
    labels = [lab for lab in cells[0] if all(lab in c for c in cells)]
    seeds = sorted(set.intersection(*(set(c[lab]) for c in cells for lab in labels)))
    rows = []
    for i, ((recipe, mode), c) in enumerate(zip(path, cells)):
        row = {"recipe": recipe, "ensemble": mode, "seeds": seeds, "settings": {}}
        for lab in labels:
            recs = [c[lab][s] for s in seeds]
            cell = _pooled(recs)
            if i > 0:
                cell["mcnemar_vs_previous"] = _mcnemar(recs, [cells[i - 1][lab][s] for s in seeds])
                cell["mcnemar_vs_first"] = _mcnemar(recs, [cells[0][lab][s] for s in seeds])
            row["settings"][lab] = cell
        rows.append(row)
    return rows


def cumulative_markdown(rows: list[dict]) -> str:
    labels = list(rows[0]["settings"])
    head = "| recipe + ensemble | " + " | ".join(labels) + " |"
    lines = [f"training seeds {rows[0]['seeds']}; success [95% CI] (vs previous row: only this / only previous, p)",
             "", head, "|" + "---|" * (len(labels) + 1)]
    for row in rows:
        cells = [_cell_vs_previous(row["settings"][lab]) for lab in labels]
        lines.append(f"| {row['recipe']} + {row['ensemble']} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _cell_vs_previous(c: dict) -> str:
    """A pooled cell as ``rate% [low, high]``, with its paired test against the row above when it has one."""
    txt = f"{100 * c['success_rate']:.1f}% [{100 * c['ci_low']:.1f}, {100 * c['ci_high']:.1f}]"
    mc = c.get("mcnemar_vs_previous")
    if mc:
        txt += f" ({mc['only_first']}/{mc['only_second']}, p = {mc['p']:.3f})"
    return txt


# The paper's component ablation (Table "Ablation study on proposed components"): each row adds one component to
# the one above; (row, method, setting prefix).
COMPONENT_ROWS = (("Vision-Only", "pi0", "static n=1"),
                  ("+ Force-Injected AE", "favla_adapter_only", "static n=1"),
                  ("+ Force Variance Prediction", "favla", "static n=1"),
                  ("+ Force-Adaptive Inference", "favla", "adaptive"))


def component_table(root: pathlib.Path, split: str, task: str, recipe: str, mode: str) -> list[dict]:
    """The component ablation of one task (:data:`COMPONENT_ROWS`, every method trained with ``recipe`` and
    evaluated under ensemble ``mode``): each row pooled over the training seeds all rows share, paired (exact
    McNemar on the same trials) against the row above. A row whose evaluations are missing raises."""
    grid = load_grid(root, split)
    cells = []
    for row, method, want in COMPONENT_ROWS:
        settings = grid.get((task, method, recipe, mode), {})
        label = next((lab for lab in settings if lab.startswith(want)), None)
        if label is None:
            raise SystemExit(f"--components: no {split} evaluation of {task}/{method} ({recipe}, {mode}) at {want}")
        cells.append((row, method, label, settings[label]))
    seeds = sorted(set.intersection(*(set(c[3]) for c in cells)))
    out = []
    for i, (row, method, label, by_seed) in enumerate(cells):
        recs = [by_seed[s] for s in seeds]
        cell = {"row": row, "method": method, "setting": label, "seeds": seeds} | _pooled(recs)
        if i > 0:
            cell["mcnemar_vs_previous"] = _mcnemar(recs, [cells[i - 1][3][s] for s in seeds])
        out.append(cell)
    return out


def component_markdown(tables: dict[str, list[dict]]) -> str:
    tasks = list(tables)
    lines = ["success [95% CI] (vs the row above: trials only this / only the row above succeeded, p)", "",
             "| configuration | " + " | ".join(tasks) + " |", "|" + "---|" * (len(tasks) + 1)]
    for i, (row, _, _) in enumerate(COMPONENT_ROWS):
        lines.append(f"| {row} | " + " | ".join(_cell_vs_previous(tables[t][i]) for t in tasks) + " |")
    return "\n".join(lines)


def force_mask_table(root: pathlib.Path, split: str, variant: str | None, task: str, method: str, recipe: str,
                     mode: str) -> list[dict]:
    """The force-mask intervention of one cell: its unmasked evaluations and, for every mask evaluated
    (``--force-mask``), the same checkpoints with those force inputs zeroed, pooled over the training seeds all rows
    share and paired (exact McNemar, same trials) against the unmasked row, setting by setting."""
    key = (task, method, recipe, mode)
    base = load_grid(root, split_dir(split, variant)).get(key)
    if base is None:
        raise SystemExit(f"--force-mask-table: no unmasked {split} evaluations of {task}/{method} ({recipe}, {mode})")
    masked = {m: g[key] for m in FORCE_MASKS[1:] if (g := load_grid(root, split_dir(split, variant, m))).get(key)}
    if not masked:
        raise SystemExit(f"--force-mask-table: no evaluation of {task}/{method} ({recipe}, {mode}) under a force mask "
                         f"(run the eval stage with --force-mask M, M of {list(FORCE_MASKS[1:])})")
    cells = {"none": base} | masked
    labels = [lab for lab in base if all(lab in c for c in cells.values())]
    seeds = sorted(set.intersection(*(set(c[lab]) for c in cells.values() for lab in labels)))
    rows = []
    for m, c in cells.items():
        row = {"mask": m, "seeds": seeds, "settings": {}}
        for lab in labels:
            recs = [c[lab][s] for s in seeds]
            cell = _pooled(recs)
            if m != "none":
                cell["mcnemar_vs_previous"] = _mcnemar(recs, [base[lab][s] for s in seeds])  # vs unmasked
            row["settings"][lab] = cell
        rows.append(row)
    return rows


def force_mask_markdown(tables: dict[str, list[dict]]) -> str:
    lines = []
    for task, rows in tables.items():
        labels = list(rows[0]["settings"])
        lines += [f"### {task} (training seeds {rows[0]['seeds']})", "",
                  "success [95% CI] (vs unmasked: trials only masked / only unmasked succeeded, p)", "",
                  "| force inputs zeroed | " + " | ".join(labels) + " |", "|" + "---|" * (len(labels) + 1)]
        lines += [f"| {r['mask']} | " + " | ".join(_cell_vs_previous(r["settings"][lab]) for lab in labels) + " |"
                  for r in rows]
        lines += ["", "| force inputs zeroed | setting | peak force N | AE calls / cycle | failures |", "|---|---|---|---|---|"]
        for r in rows:
            for lab in labels:
                c = r["settings"][lab]
                fails = ", ".join(f"{k} {v}" for k, v in c["failure_reasons"].items())
                lines.append(f"| {r['mask']} | {lab} | {c['peak_force_n']:.1f} | {c['ae_calls_per_cycle']:.2f} | "
                             f"{fails} |")
        lines.append("")
    return "\n".join(lines)


FREQUENCY_KEYS = {"static n=1": "static_1", "static n=2": "static_2", "static n=4": "static_4"}


def frequency_table(summary: dict, task: str, method: str, recipe: str, mode: str) -> dict:
    """``sim_frequency.json``'s entry of one task: static n = 1, 2, 4 and adaptive (pooled over training seeds), each
    with its AE calls per cycle, and the paired McNemar p of adaptive against static n = 1."""
    row = summary[task][method][recipe][mode]
    out: dict = {}
    for label, cell in row["settings"].items():
        key = FREQUENCY_KEYS.get(label, "adaptive" if label.startswith("adaptive") else None)
        if key is None:
            continue
        out[key] = {"success_rate": cell["success_rate"], "ci_low": cell["ci_low"], "ci_high": cell["ci_high"],
                    "trials": cell["trials"], "seeds": row["seeds"], "ae_calls_per_cycle": cell["ae_calls_per_cycle"],
                    "peak_force_n": cell["peak_force_n"], "safety_stop_rate": cell["safety_stop_rate"]}
        if key == "adaptive" and "mcnemar_vs_static_1" in cell:
            out["mcnemar_p_adaptive_vs_static_1"] = cell["mcnemar_vs_static_1"]["p"]
    out["recipe"], out["ensemble"] = recipe, mode
    return out


MAIN_KEYS = ("success_rate", "ci_low", "ci_high", "trials", "peak_force_n", "safety_stop_rate")


def evaluated_scale(root: pathlib.Path, split: str, tasks: list[str], methods: list[str], recipe: str,
                    mode: str) -> dict:
    """What the evaluations of a table actually ran: ``{"model": [...], "image_size": [...], "steps": [...]}`` from
    the ``favla.evaluate`` JSONs of these cells (model config name, image size, checkpoint step; sorted distinct
    values), so that a table's scale never comes from a summarizing command's flags. Missing keys are skipped."""
    seen: dict[str, set] = {"model": set(), "image_size": set(), "steps": set()}
    for f in sorted((root / "evals" / split).glob("*.json")):
        try:
            task, method, rec, _, md = _parse_name(f.stem)
        except ValueError:
            continue
        if task in tasks and method in methods and rec == recipe and md == mode:
            d = json.loads(f.read_text())
            for key, field in (("model", "model"), ("image_size", "image_size"), ("steps", "step")):
                if d.get(field) is not None:
                    seen[key].add(d[field])
    return {k: sorted(v) for k, v in seen.items()}


def main_table(summary: dict, task: str, recipe: str, mode: str, favla_setting: str = "adaptive") -> dict:
    """``sim_main.json``'s entry of one task: each method trained with ``recipe`` and evaluated under ensemble
    ``mode``; FAVLA at its ``favla_setting`` (the first setting label starting with it), the baselines at static
    n = 1 (they have no variance head to adapt with), pooled over the training seeds; a method without that row
    or setting is left out."""
    out: dict = {}
    methods = summary.get(task, {})
    for method, recipes in methods.items():
        row = recipes.get(recipe, {}).get(mode)
        if row is None:
            continue
        want = favla_setting if method == "favla" else "static n=1"
        label = next((lab for lab in row["settings"] if lab.startswith(want)), None)
        if label is None:
            continue
        cell = row["settings"][label]
        out[method] = {k: cell[k] for k in MAIN_KEYS} | {"seeds": row["seeds"], "setting": label}
    return out


def markdown(summary: dict, split: str) -> str:
    lines = [f"## split: {split}", ""]
    for task, methods in summary.items():
        lines += [f"### {task}", "", "| method | recipe | ensemble | seeds | setting | success [95% CI] | per run | "
                  "AE calls/cycle | peak N | vs static n=1 (only this / only n=1, p) |", "|" + "---|" * 10]
        for method, recipes in methods.items():
            for recipe, modes in recipes.items():
                for mode, row in modes.items():
                    for label, s in row["settings"].items():
                        mc = s.get("mcnemar_vs_static_1")
                        mcs = f"{mc['only_first']} / {mc['only_second']}, p = {mc['p']:.3f}" if mc else ""
                        runs = " ".join(f"{100 * x:.0f}" for x in s["per_run"])
                        lines.append(f"| {method} | {recipe} | {mode} | {len(row['seeds'])} | {label} | "
                                     f"{100 * s['success_rate']:.1f}% [{100 * s['ci_low']:.1f}, "
                                     f"{100 * s['ci_high']:.1f}] | {runs} | {s['ae_calls_per_cycle']:.2f} | "
                                     f"{s['peak_force_n']:.1f} | {mcs} |")
        lines.append("")
    return "\n".join(lines)


def _meta(argv) -> dict:
    """What reproduces a summary: the command, the commit, this machine and the date."""
    import datetime
    import platform

    try:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=REPO, capture_output=True, text=True,
                                check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        commit = None
    args = sys.argv[1:] if argv is None else list(argv)
    return {"command": shlex.join(["python", "-m", "experiments.cause_ablation", *args]), "commit": commit,
            "machine": f"{platform.platform()}, {os.cpu_count()} CPUs",
            "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
            "evaluations": "each per-trial record: <root>/evals/<split>/*.json (favla.evaluate JSON with its own "
                           "command, commit, machine and date)"}


def parse_args(argv=None) -> argparse.Namespace:
    """The command line (see the module docstring), checked: the two splits' episode seeds must not overlap."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--root", default="runs/cause", help="datasets, checkpoints, evaluations and logs go here")
    p.add_argument("--tasks", nargs="+", default=["gear", "wipe"], choices=["usb", "gear", "box", "wipe"])
    p.add_argument("--methods", nargs="+", default=["favla"], choices=list(METHODS))
    p.add_argument("--recipes", nargs="+", default=list(RECIPES), choices=list(RECIPES))
    p.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2], help="training seeds")
    p.add_argument("--modes", nargs="+", default=list(MODES), choices=list(MODES), help="ensemble modes")
    p.add_argument("--splits", nargs="+", default=list(SPLITS), choices=list(SPLITS))
    p.add_argument("--stages", nargs="+", default=["collect", "train", "eval", "summarize"],
                   choices=["collect", "train", "eval", "summarize"])
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--image-size", type=int, default=32)
    p.add_argument("--collect-workers", type=int, default=2)
    p.add_argument("--train-steps", type=int, default=None, help="override the recipe's 8000 (smoke runs)")
    p.add_argument("--model-size", default="tiny", choices=["tiny", "small"],
                   help="the model of every cell (small: pair with --image-size 96, the scale probe for usb/box)")
    p.add_argument("--peak-lr", type=float, default=None, help="override the recipe's 1e-3 (the tiny model's)")
    p.add_argument("--trials", type=int, default=100)
    p.add_argument("--num-worlds", type=int, default=50)
    p.add_argument("--static-n", nargs="+", type=int, default=[1, 2, 4])
    p.add_argument("--n-max", type=int, default=4)
    p.add_argument("--max-steps", type=int, default=None)
    p.add_argument("--seed", type=int, default=0, help="evaluation seed of the report split")
    p.add_argument("--tune-seed", type=int, default=1000, help="evaluation seed of the tune split")
    p.add_argument("--tune-trials", type=int, default=100, help="trials per setting of the tune split")
    p.add_argument("--tune-static-n", nargs="+", type=int, default=[1, 2, 4], help="static settings of the tune split")
    p.add_argument("--tune-seeds", nargs="+", type=int, default=None,
                   help="training seeds evaluated on the tune split (default: all of --seeds)")
    p.add_argument("--tune-first", action="store_true", help="run the tune split's evaluations before training")
    p.add_argument("--path", nargs="+", default=None, metavar="RECIPE:MODE",
                   help="summarize: also the cumulative ablation along these rows (e.g. base:act base:none "
                        "delay:none), per task, for the first --methods entry, on the last --splits entry")
    p.add_argument("--frequency", default=None, metavar="RECIPE:MODE",
                   help="summarize: also write <root>/sim_frequency.json (the frequency ablation of these defaults, "
                        "per task, last --splits entry)")
    p.add_argument("--main", default=None, metavar="RECIPE:MODE",
                   help="write <root>/sim_main.json: every method of --methods under that recipe and ensemble "
                        "(FAVLA adaptive, the baselines static n = 1)")
    p.add_argument("--components", default=None, metavar="RECIPE:MODE",
                   help="summarize: also write <root>/component_ablation.{json,md} (pi0, favla_adapter_only, FAVLA "
                        "static n = 1 and adaptive under that recipe and ensemble, per task, last --splits entry)")
    p.add_argument("--variant", default=None, help="evaluate on this scene variant (e.g. disturb): evaluations in "
                   "evals/<split>_<variant>/, summaries as summary_<variant>.{json,md} and likewise")
    p.add_argument("--force-mask", default="none", choices=FORCE_MASKS,
                   help="evaluate with these force inputs zeroed (favla.evaluate --force-mask, an intervention): "
                        "evaluations in evals/<split>[_<variant>]_mask-<mask>/, summaries as summary[_<variant>]"
                        "_mask-<mask>.{json,md}")
    p.add_argument("--force-mask-table", default=None, metavar="RECIPE:MODE",
                   help="summarize: also write <root>/force_mask[_<variant>].{json,md}: the first --methods entry's "
                        "evaluations under every force mask evaluated, paired against the unmasked ones, per task, "
                        "last --splits entry")
    p.add_argument("--jobs", type=int, default=2, help="subprocesses at a time")
    p.add_argument("--deadline", type=float, default=float("inf"), help="seconds after which no job starts")
    p.add_argument("--hard-deadline", type=float, default=float("inf"), help="seconds after which jobs are ended")
    args = p.parse_args(argv)
    if args.tune_seed < args.seed + args.trials and args.seed < args.tune_seed + args.tune_trials:
        raise SystemExit(f"--tune-seed {args.tune_seed}: the tune split's episode seeds overlap the report split's "
                         f"({args.seed}..{args.seed + args.trials - 1}); pick a seed >= {args.seed + args.trials}")
    return args


def main(argv=None) -> dict:
    args = parse_args(argv)
    root = pathlib.Path(args.root)
    status = run_jobs(build_jobs(args), root=root, slots=args.jobs, deadline=args.deadline,
                      hard_deadline=args.hard_deadline)
    (root / "status.json").write_text(json.dumps(status, indent=1))
    summary = {}
    vsfx = "" if args.variant in (None, "default") else f"_{args.variant}"  # a variant's summaries beside the default's
    sfx = vsfx + ("" if args.force_mask == "none" else f"_mask-{args.force_mask}")
    folder = lambda split: split_dir(split, args.variant, args.force_mask)  # noqa: E731
    if "summarize" in args.stages:
        summary = {split: summarize(root, folder(split)) for split in args.splits}
        (root / f"summary{sfx}.json").write_text(json.dumps(summary, indent=1))
        text = "\n".join(markdown(summary[s], s) for s in args.splits)
        if args.path:
            path = [tuple(x.split(":", 1)) for x in args.path]
            bad = [x for x in args.path if ":" not in x or x.split(":")[0] not in RECIPES
                   or x.split(":", 1)[1] not in MODES]
            if bad:
                raise SystemExit(f"--path: expected RECIPE:MODE with a recipe of {list(RECIPES)} and a mode of "
                                 f"{list(MODES)}, got {bad}")
            summary["cumulative"] = {}
            for task in args.tasks:
                rows = cumulative(root, folder(args.splits[-1]), task, args.methods[0], path)
                summary["cumulative"][task] = rows
                text += f"\n## cumulative ablation: {task}, {args.methods[0]}, {args.splits[-1]} split\n\n"
                text += cumulative_markdown(rows) + "\n"
            (root / f"summary{sfx}.json").write_text(json.dumps(summary, indent=1))
        if args.frequency:
            recipe, mode = args.frequency.split(":", 1)
            freq = {task: frequency_table(summary[args.splits[-1]], task, args.methods[0], recipe, mode)
                    for task in args.tasks if task in summary[args.splits[-1]]}
            freq["meta"] = _meta(argv)
            (root / f"sim_frequency{sfx}.json").write_text(json.dumps(freq, indent=1))
        if args.main:
            recipe, mode = args.main.split(":", 1)
            main = {task: {m: v for m, v in main_table(summary[args.splits[-1]], task, recipe, mode).items()
                           if m in args.methods} for task in args.tasks}
            # model, image size and steps as evaluated (the flags' values where no JSON records them); demos: the
            # collect flag
            ran = evaluated_scale(root, folder(args.splits[-1]), args.tasks, args.methods, recipe,
                                  mode)
            steps = args.train_steps or int(TRAIN_FLAGS[TRAIN_FLAGS.index("--num-train-steps") + 1])
            one = lambda v, default: (v[0] if len(v) == 1 else v) if v else default  # noqa: E731
            main["scale"] = {"model_size": one(sorted({m.rpartition("_")[2] for m in ran["model"]}), args.model_size),
                             "image_size": one(ran["image_size"], args.image_size), "demos": args.episodes,
                             "steps": one(ran["steps"], steps), "recipe": recipe, "ensemble": mode} | _meta(argv)
            (root / f"sim_main{sfx}.json").write_text(json.dumps(main, indent=1))
        if args.components:
            recipe, mode = args.components.split(":", 1)
            comp = {task: component_table(root, folder(args.splits[-1]), task, recipe, mode)
                    for task in args.tasks}
            (root / f"component_ablation{sfx}.json").write_text(json.dumps(comp | {"meta": _meta(argv)}, indent=1))
            (root / f"component_ablation{sfx}.md").write_text(component_markdown(comp) + "\n")
        if args.force_mask_table:
            recipe, mode = args.force_mask_table.split(":", 1)
            masks = {task: force_mask_table(root, args.splits[-1], args.variant, task, args.methods[0], recipe, mode)
                     for task in args.tasks}
            (root / f"force_mask{vsfx}.json").write_text(json.dumps(masks | {"meta": _meta(argv)}, indent=1))
            (root / f"force_mask{vsfx}.md").write_text(force_mask_markdown(masks) + "\n")
        (root / f"summary{sfx}.md").write_text(text)
    failed = [k for k, v in status.items() if v.startswith("failed")]
    print(f"{len(status)} jobs, {len(failed)} failed: {failed}", flush=True)
    return summary


if __name__ == "__main__":
    main()
