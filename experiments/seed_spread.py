"""Training-seed spread: the same recipe trained with different seeds, evaluated on the same seeded trials.

A method's Wilson interval covers only the evaluation's randomness (which initial states it met). Training the same
config again with another ``--seed`` (initialisation, batch order, dropout) is a second draw of the method, and at
small scale it can move the success rate more than the trials do. This script puts both side by side: per method
and task, the success rate of each training run, their mean ± std over runs, the binomial standard deviation of a
single run's estimate, and the rate pooled over all runs' trials with its Wilson interval. ``--favla-static 1``
adds FAVLA's checkpoints at static n = 1, so the adaptive-vs-static question is asked of every run.

    python -m experiments.seed_spread --checkpoint-roots runs/s0 runs/s1 runs/s2 [--tasks wipe] \\
        [--methods pi0+Force FAVLA] [--favla-static 1] [--trials 100]

Each root holds one checkpoint dir per config, as ``--checkpoint-root`` of the other scripts (``favla.train
--seed S --checkpoint-dir ROOT/CONFIG``). A root's column is labelled with its training seed (read from the
checkpoint's ``train_config.json``) when the roots' seeds differ, else with its directory name; ``--labels``
overrides. Evaluations are cached per root in ``<out>/evals/<label>/``. Writes ``<out>/seed_spread.{json,md,png}``.
"""

from __future__ import annotations

import argparse
import copy
import json
import math
import pathlib

from experiments import common as C
from experiments.main_comparison import method_setting
from favla.policy.stats import mcnemar_exact, mean_std, wilson_interval


def train_seed(root: pathlib.Path, configs: list[str]) -> int | None:
    """The training seed shared by ``root``'s checkpoints of ``configs``, or None (missing or not shared)."""
    seeds = set()
    for name in configs:
        f = root / name / "train_config.json"
        seeds.add(json.loads(f.read_text()).get("train_config", {}).get("seed") if f.is_file() else None)
    return seeds.pop() if len(seeds) == 1 else None


def root_labels(roots: list[pathlib.Path], configs: list[str], given: list[str] | None) -> list[str]:
    """Column labels: ``given``, else ``seed S`` per root when every root has its own seed, else the dir names."""
    if given:
        if len(given) != len(roots) or len(set(given)) != len(given):
            raise SystemExit(f"--labels: expected {len(roots)} distinct labels (one per --checkpoint-roots), "
                             f"got {given}")
        return list(given)
    seeds = [train_seed(r, configs) for r in roots]
    if None not in seeds and len(set(seeds)) == len(seeds):
        return [f"seed {s}" for s in seeds]
    names = [r.name for r in roots]
    if len(set(names)) != len(names):
        raise SystemExit(f"--checkpoint-roots: the roots' names {names} repeat and their training seeds {seeds} "
                         f"do not tell them apart; pass --labels")
    return names


def spread(runs: list[dict]) -> dict:
    """Across-run statistics of one (method, task) from its per-run summaries."""
    rates = [r["success_rate"] for r in runs]
    k, n = sum(r["successes"] for r in runs), sum(r["trials"] for r in runs)
    mu, sd = mean_std(rates)
    n_run = n / len(runs)
    return {
        "success_rates": rates, "success_mean": mu, "success_std_over_runs": sd,
        # What one run's estimate would scatter by from the trials alone, at the runs' mean rate: an
        # across-run std well above it means the training seed, not the trials, dominates.
        "binomial_std_one_run": math.sqrt(mu * (1 - mu) / n_run),
        "pooled_successes": k, "pooled_trials": n, "pooled_rate": k / n, "pooled_ci95": list(wilson_interval(k, n)),
        "peak_force_means": [r["peak_force_mean"] for r in runs],
    }


def paired(first: list[dict], second: list[dict]) -> dict:
    """Two settings evaluated on the same checkpoint and the same seeded trials, run by run: per-run success
    difference (first - second) and, pooled over runs, the discordant trials and their exact McNemar p-value."""
    diffs, b, c = [], 0, 0
    for x, y in zip(first, second, strict=True):
        sx, sy = x["per_trial"]["success"], y["per_trial"]["success"]
        if len(sx) != len(sy):
            raise ValueError(f"paired: runs have {len(sx)} and {len(sy)} trials; pairing needs the same trials")
        diffs.append(x["success_rate"] - y["success_rate"])
        b += sum(1 for u, v in zip(sx, sy) if u and not v)
        c += sum(1 for u, v in zip(sx, sy) if v and not u)
    mu, sd = mean_std(diffs)
    return {"diffs": diffs, "diff_mean": mu, "diff_std": sd, "only_first": b, "only_second": c,
            "mcnemar_p": mcnemar_exact(b, c)}


def _for_root(args, root: pathlib.Path):
    """``args`` with ``checkpoint_root`` set to one run's root."""
    rargs = copy.copy(args)
    rargs.checkpoint_root = str(root)
    return rargs


def main(argv=None) -> None:
    p = C.parser(__doc__)
    for a in p._actions:  # one root per run replaces the other scripts' single root
        if a.dest == "checkpoint_root":
            a.help = argparse.SUPPRESS
    p.add_argument("--checkpoint-roots", nargs="+", required=True, help="one checkpoint root per training run")
    p.add_argument("--labels", nargs="+", default=None, help="column label per root (default: training seeds)")
    p.add_argument("--tasks", nargs="+", default=["wipe"])
    p.add_argument("--methods", nargs="+", default=["pi0+Force", "FAVLA"], choices=list(C.METHODS))
    p.add_argument("--favla-static", type=int, nargs="+", default=[], metavar="N",
                   help="also FAVLA's checkpoints at static n = N (the frequency ablation's rows, per run)")
    args = C.finalize_args(p.parse_args(argv))
    if args.quick:
        raise SystemExit("--quick: seed_spread compares trained runs; train them first (see the module docstring)")
    if len(args.checkpoint_roots) < 2:
        raise SystemExit(f"--checkpoint-roots: a spread needs at least 2 roots, got {args.checkpoint_roots}")
    roots = [pathlib.Path(r) for r in args.checkpoint_roots]
    # rows: (label, variant, static n or None for the method's own setting)
    entries = [(m, C.METHODS[m], None) for m in args.methods]
    entries += [(f"FAVLA static n={n}", "favla", n) for n in args.favla_static]
    configs = sorted({C.config_name(t, v) for t in args.tasks for _, v, _ in entries})
    labels = root_labels(roots, configs, args.labels)
    # The visual cycle follows each root's own checkpoint; one table needs one cycle for every column.
    cycles = {lab: C.cycle_length(_for_root(args, r), (args.tasks[0], "favla")) for lab, r in zip(labels, roots)}
    if len(set(cycles.values())) != 1:
        raise SystemExit(f"--checkpoint-roots: the roots' FAVLA checkpoints have different visual cycles {cycles}")
    cycle = next(iter(cycles.values()))
    if any(n > cycle for n in args.favla_static):
        raise SystemExit(f"--favla-static: n must be <= the visual cycle ({cycle} control steps), got "
                         f"{args.favla_static}")
    per_run: dict[str, dict[str, dict[str, dict]]] = {}  # method -> task -> label -> summary
    for lab, root in zip(labels, roots):
        rargs = _for_root(args, root)
        evals = pathlib.Path(args.out) / "evals" / C.slug(lab)
        for task in args.tasks:
            for m, v, n in entries:
                s = method_setting(rargs, v, cycle) if n is None else C.static_setting(rargs, n, cycle)
                summ = C.evaluate(rargs, task, v, [s], evals_dir=evals)[s.label]
                per_run.setdefault(m, {}).setdefault(task, {})[lab] = summ
    names = [m for m, _, _ in entries]
    stats = {m: {t: spread([per_run[m][t][lab] for lab in labels]) for t in args.tasks} for m in names}

    rows, force_rows, rates, errs = [], [], {}, {}
    for m in names:
        for t in args.tasks:
            st, runs = stats[m][t], per_run[m][t]
            lo, hi = st["pooled_ci95"]
            rows.append([m, t, *[f"{100 * runs[lab]['success_rate']:.0f}%" for lab in labels],
                         f"{100 * st['success_mean']:.1f} ± {100 * st['success_std_over_runs']:.1f}",
                         f"{100 * st['binomial_std_one_run']:.1f}",
                         f"{100 * st['pooled_rate']:.1f}% [{100 * lo:.1f}, {100 * hi:.1f}]"])
            stops = [runs[lab]["safety_stop_rate"] for lab in labels]
            force_rows.append([m, t, *[C.report.fmt_force(runs[lab]) for lab in labels],
                               *[f"{100 * x:.0f}%" for x in stops]])
            group = m if len(args.tasks) == 1 else f"{m} ({t})"
            rates[group] = {lab: 100 * runs[lab]["success_rate"] for lab in labels}
            errs[group] = {lab: tuple(100 * x for x in runs[lab]["success_ci95"]) for lab in labels}
    table = C.report.markdown_table(
        ["method", "task", *labels, "mean ± std over runs (%)", "binomial std of one run (%)",
         "pooled [95% CI]"], rows)
    table += ("\nPeak contact force per run (N, mean ± std over trials) and safety stops (the task's force limit "
              "exceeded; the episode fails):\n\n" + C.report.markdown_table(
                  ["method", "task", *[f"{lab} peak force" for lab in labels],
                   *[f"{lab} safety stops" for lab in labels]], force_rows))
    pairs: dict[str, dict[str, dict]] = {}
    if "FAVLA" in names:
        prow = []
        for n in args.favla_static:
            other = f"FAVLA static n={n}"
            for t in args.tasks:
                pr = paired([per_run["FAVLA"][t][lab] for lab in labels], [per_run[other][t][lab] for lab in labels])
                pairs.setdefault(f"FAVLA - {other}", {})[t] = pr
                prow.append([f"FAVLA (adaptive) - {other}", t, *[f"{100 * d:+.0f}" for d in pr["diffs"]],
                             f"{100 * pr['diff_mean']:+.1f} ± {100 * pr['diff_std']:.1f}",
                             f"{pr['only_first']} / {pr['only_second']}", f"{pr['mcnemar_p']:.3f}"])
        if prow:
            table += ("\nPaired: the same checkpoint and the same trials under two settings (points per run; "
                      "discordant trials pooled over runs, exact McNemar test):\n\n" + C.report.markdown_table(
                          ["difference", "task", *labels, "mean ± std", "only adaptive / only static succeeded",
                           "McNemar p"], prow))
    trials = {t: C.trials_for(args, t) for t in args.tasks}
    notes = (f"{len(roots)} training runs per method ({', '.join(labels)}), each evaluated on the same {trials} "
             f"seeded trials (evaluation seed {args.seed}); FAVLA adaptive N_max={args.n_max}, baselines static "
             f"n={args.static_n}; visual cycle {cycle} control steps. Roots: {[str(r) for r in roots]}.")
    C.write_outputs(args, "seed_spread", title="Training-seed spread: success rate per training run",
                    table_md=table, notes=notes,
                    data={"labels": labels, "roots": [str(r) for r in roots], "cycle_length": cycle,
                          "spread": stats, "paired": pairs, "results": per_run})
    C.report.plot_grouped(rates, f"{args.out}/seed_spread.png", ylabel="success rate (%)", errors=errs,
                          title="Success per training run (95% Wilson CI)")
    print(table)


if __name__ == "__main__":
    main()
