"""(2) Average peak contact force (paper Table "Average peak contact forces") on gear assembly and box flipping.

Same methods and settings as the main comparison (the evaluations are shared through the cache). The peak force of
a trial is the maximum contact-force magnitude on the wrist F/T sensor during the episode (N); the table gives
mean ± std over trials (all trials, successful or not).

    python -m experiments.peak_force [--checkpoint-root checkpoints] [--quick]

Writes ``<out>/peak_force.{json,md,png}``.
"""

from __future__ import annotations

from experiments import common as C
from experiments.main_comparison import method_setting


def main(argv=None) -> None:
    p = C.parser(__doc__)
    p.add_argument("--tasks", nargs="+", default=["gear", "box"])
    p.add_argument("--methods", nargs="+", default=list(C.METHODS), choices=list(C.METHODS))
    args = C.finalize_args(p.parse_args(argv))
    cycle = C.cycle_length(args, (args.tasks[0], "favla"))
    vals, errs, data = {}, {}, {}
    for task in args.tasks:
        vals[task], errs[task] = {}, {}
        for m in args.methods:
            s = method_setting(args, C.METHODS[m], cycle)
            summ = C.evaluate(args, task, C.METHODS[m], [s])[s.label]
            data.setdefault(m, {})[task] = summ
            mu, sd = summ["peak_force_mean"], summ["peak_force_std"] or 0.0
            vals[task][m] = mu
            errs[task][m] = (mu - sd, mu + sd)
    rows = [[m, *[f"{C.report.fmt_force(data[m][t])} N" for t in args.tasks],
             *[f"{100 * data[m][t]['safety_stop_rate']:.0f}%" for t in args.tasks]] for m in args.methods]
    table = C.report.markdown_table(["method", *[f"{t} peak force" for t in args.tasks],
                                     *[f"{t} safety stops" for t in args.tasks]], rows)
    C.write_outputs(args, "peak_force", title="Average peak contact force (N), mean ± std over trials",
                    table_md=table, data={"results": data, "cycle_length": cycle},
                    notes="Lower is safer. Safety stop = the task's force limit was exceeded (episode fails).")
    C.report.plot_grouped(vals, f"{args.out}/peak_force.png", ylabel="peak contact force (N)", errors=errs,
                          title="Average peak contact force" + (" — TINY-SCALE SMOKE RUN" if args.quick else ""))
    print(table)


if __name__ == "__main__":
    main()
