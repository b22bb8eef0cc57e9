"""(4) Frequency ablation (paper Fig. "Ablation study on frequency ratio") on USB insertion and gear assembly:
FAVLA with static n = 1, 2, 4 AE calls per visual cycle vs force-adaptive inference (N_max = ``--n-max``).

    python -m experiments.frequency_ablation [--checkpoint-root checkpoints] [--static 1 2 4] [--quick]

Writes ``<out>/frequency_ablation.{json,md,png}``.
"""

from __future__ import annotations

from experiments import common as C


def main(argv=None) -> None:
    p = C.parser(__doc__)
    p.add_argument("--tasks", nargs="+", default=["usb", "gear"])
    p.add_argument("--static", type=int, nargs="+", default=[1, 2, 4])
    args = C.finalize_args(p.parse_args(argv))
    cycle = C.cycle_length(args, (args.tasks[0], "favla"))
    settings = [C.static_setting(args, n, cycle) for n in args.static] + [C.adaptive_setting(args, cycle)]
    data, rates, errs = {}, {}, {}
    for task in args.tasks:
        res = C.evaluate(args, task, "favla", settings)
        data[task] = res
        rates[task] = {k: 100 * v["success_rate"] for k, v in res.items()}
        errs[task] = {k: tuple(100 * x for x in v["success_ci95"]) for k, v in res.items()}
    labels = [s.label for s in settings]
    rows = [[lab, *[C.report.fmt_rate(data[t][lab]) for t in args.tasks],
             *[f"{data[t][lab]['ae_calls_per_cycle_mean']:.2f}" for t in args.tasks]] for lab in labels]
    table = C.report.markdown_table(["setting", *args.tasks, *[f"{t} AE calls/cycle" for t in args.tasks]], rows)
    C.write_outputs(args, "frequency_ablation", title="Frequency ablation: static n vs force-adaptive (FAVLA)",
                    table_md=table, data={"results": data, "cycle_length": cycle},
                    notes=f"Visual cycle {cycle} control steps at 30 Hz.")
    C.report.plot_grouped(rates, f"{args.out}/frequency_ablation.png", ylabel="success rate (%)", errors=errs,
                          title="Static n vs adaptive" + (" — TINY-SCALE SMOKE RUN" if args.quick else ""))
    print(table)


if __name__ == "__main__":
    main()
