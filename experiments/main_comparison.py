"""(1) Main comparison (paper Fig. "Comparison of the success rate"): pi0, pi0+Force, TA-VLA, ForceVLA and FAVLA on
the four tasks, success rate with 95% Wilson intervals.

Baselines run plain chunked execution (static n = ``--static-n``, default 1: one prefill + one denoise per visual
cycle, temporal ensemble on, like FAVLA); FAVLA runs force-adaptive inference (N_max = ``--n-max``).

    python -m experiments.main_comparison [--checkpoint-root checkpoints] [--tasks usb gear box wipe] [--quick]

Writes ``<out>/main_comparison.{json,md,png}``.
"""

from __future__ import annotations

from experiments import common as C


def method_setting(args, variant: str, cycle: int):
    if variant == "favla":
        return C.adaptive_setting(args, cycle)
    return C.static_setting(args, args.static_n, cycle)


def main(argv=None) -> None:
    p = C.parser(__doc__)
    p.add_argument("--tasks", nargs="+", default=list(C.TASKS))
    p.add_argument("--methods", nargs="+", default=list(C.METHODS), choices=list(C.METHODS))
    args = C.finalize_args(p.parse_args(argv))
    cycle = C.cycle_length(args, (args.tasks[0], "favla"))
    rates, errs, rows, data = {}, {}, [], {}
    for task in args.tasks:
        rates[task], errs[task] = {}, {}
        for m in args.methods:
            v = C.METHODS[m]
            s = method_setting(args, v, cycle)
            summ = C.evaluate(args, task, v, [s])[s.label]
            data.setdefault(m, {})[task] = summ
            rates[task][m] = 100 * summ["success_rate"]
            errs[task][m] = tuple(100 * x for x in summ["success_ci95"])
    header = ["method", *args.tasks, "average"]
    for m in args.methods:
        cells = [C.report.fmt_rate(data[m][t]) for t in args.tasks]
        avg = sum(data[m][t]["success_rate"] for t in args.tasks) / len(args.tasks)
        rows.append([m, *cells, f"{100 * avg:.1f}%"])
    table = C.report.markdown_table(header, rows)
    notes = (f"Success rate [95% Wilson CI]; trials per task: "
             f"{ {t: C.trials_for(args, t) for t in args.tasks} }; FAVLA adaptive N_max={args.n_max}, "
             f"baselines static n={args.static_n}; visual cycle {cycle} control steps; seed {args.seed}.")
    C.write_outputs(args, "main_comparison", title="Main comparison: success rate on the four tasks",
                    table_md=table, data={"results": data, "cycle_length": cycle}, notes=notes)
    C.report.plot_grouped(rates, f"{args.out}/main_comparison.png", ylabel="success rate (%)", errors=errs,
                          title="Success rate (95% Wilson CI)" + (" — TINY-SCALE SMOKE RUN" if args.quick else ""))
    print(table)


if __name__ == "__main__":
    main()
