"""(3) Component ablation (paper Table "Ablation study on proposed components") on box flipping and board wiping:

- Vision-Only: pi0 (no force), static n;
- + Force-Injected AE: ``favla_adapter_only`` (force history in the VLM prefix + force adapter in the action expert,
  no variance head), static n;
- + Force Variance Prediction: FAVLA (variance head trained), static n (the prediction is not used at inference);
- + Force-Adaptive Inference: FAVLA with adaptive inference (N_max = ``--n-max``).

    python -m experiments.component_ablation [--checkpoint-root checkpoints] [--quick]

Writes ``<out>/component_ablation.{json,md}``.
"""

from __future__ import annotations

from experiments import common as C

ROWS = [
    ("Vision-Only", "pi0", "static"),
    ("+ Force-Injected AE", "favla_adapter_only", "static"),
    ("+ Force Variance Prediction", "favla", "static"),
    ("+ Force-Adaptive Inference", "favla", "adaptive"),
]


def main(argv=None) -> None:
    p = C.parser(__doc__)
    p.add_argument("--tasks", nargs="+", default=["box", "wipe"])
    args = C.finalize_args(p.parse_args(argv))
    cycle = C.cycle_length(args, (args.tasks[0], "favla"))
    data = {}
    for task in args.tasks:
        for row, variant, mode in ROWS:
            s = C.adaptive_setting(args, cycle) if mode == "adaptive" else C.static_setting(args, args.static_n, cycle)
            data.setdefault(row, {})[task] = C.evaluate(args, task, variant, [s])[s.label]
    rows = [[row, *[C.report.fmt_rate(data[row][t]) for t in args.tasks]] for row, _, _ in ROWS]
    table = C.report.markdown_table(["configuration", *args.tasks], rows)
    C.write_outputs(args, "component_ablation", title="Component ablation: success rate [95% Wilson CI]",
                    table_md=table, data={"results": data, "rows": ROWS, "cycle_length": cycle},
                    notes=f"Static rows use n={args.static_n}; the adaptive row N_max={args.n_max}.")
    print(table)


if __name__ == "__main__":
    main()
