"""N_max sweep (not a paper figure): FAVLA's force-adaptive inference at N_max = 1, 2, 4, 8 (by default those that
fit the visual cycle) against static n = ``--static-n``, on the same seeded trials: success, peak force, safety stops and
the expert calls each setting spends.

    python -m experiments.n_max_sweep [--checkpoint-root checkpoints] [--tasks gear] [--values 1 2 4 8] [--quick]

N_max = 1 schedules n = 1 in every cycle, the same schedule as static n = 1, so the two rows agree trial by trial (a
check of the scheduler). Writes ``<out>/n_max_sweep.{json,md}`` and ``<out>/n_max_sweep_<task>.png``.
"""

from __future__ import annotations

from experiments import common as C
from favla.evaluate import make_settings
from sim_tasks.cli import positive_int


def main(argv=None) -> None:
    p = C.parser(__doc__)
    p.add_argument("--tasks", nargs="+", default=["gear"], choices=C.TASKS)
    p.add_argument("--values", type=positive_int, nargs="+", default=None,
                   help="N_max values, each at most the cycle length (default: 1, 2, 4, 8 where they fit)")
    args = C.finalize_args(p.parse_args(argv))
    cycle = C.cycle_length(args, (args.tasks[0], "favla"))
    if args.values is None:
        values = [v for v in (1, 2, 4, 8) if v <= cycle]
    else:
        C.check_calls_per_cycle(args, "--values", args.values, cycle, (args.tasks[0], "favla"))
        values = sorted(set(args.values))
    static = C.static_setting(args, args.static_n, cycle)
    sweep = make_settings([], values, cycle_length=cycle, seed=args.seed)
    data, rows = {}, []
    for task in args.tasks:
        res = C.evaluate(args, task, "favla", [static, *sweep])
        data[task] = res
        for s in [static, *sweep]:
            r = res[s.label]
            rows.append([task, s.label, C.report.fmt_rate(r), C.report.fmt_force(r),
                         f"{100 * r['safety_stop_rate']:.0f}%", f"{r['ae_calls_per_cycle_mean']:.2f}"])
        C.report.plot_n_max_sweep(values, [res[s.label] for s in sweep], f"{args.out}/n_max_sweep_{task}.png",
                                  reference=res[static.label], reference_label=static.label,
                                  title=f"{task}: FAVLA over N_max" + (" — TINY-SCALE SMOKE RUN" if args.quick else ""))
    table = C.report.markdown_table(["task", "setting", "success [95% CI]", "peak force N", "safety stops",
                                     "AE calls / cycle"], rows)
    C.write_outputs(args, "n_max_sweep", title="FAVLA: force-adaptive inference over N_max",
                    table_md=table, data={"results": data, "cycle_length": cycle, "n_max": values},
                    notes=f"Visual cycle {cycle} control steps at 30 Hz; N_max is bounded by it (one AE call per "
                          "control step at most).")
    print(table)


if __name__ == "__main__":
    main()
