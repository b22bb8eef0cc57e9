"""(5) Frequency-trace figure (paper Fig. "Visualization of adaptive frequency prediction"): one FAVLA episode with
adaptive inference — (a) raw force, (b) future force variance computed post hoc from the recorded force (the training
label's formula), (c) the predicted frequency ratio n_t (with ν̃_t and the AE call times).

    python -m experiments.frequency_trace [--checkpoint-root checkpoints] [--task gear] [--quick]

Writes ``<out>/frequency_trace.{png,json,md}``. The notebook ``experiments/notebooks/frequency_traces.ipynb`` makes
the same figure interactively.
"""

from __future__ import annotations

import numpy as np

from experiments import common as C


def main(argv=None) -> None:
    p = C.parser(__doc__)
    p.add_argument("--task", default="gear")
    p.add_argument("--world", type=int, default=0, help="which world of the batch to plot")
    args = C.finalize_args(p.parse_args(argv))
    import sim_tasks
    from favla.evaluate import rollout_batch, trace_for_world
    from favla.policy.loading import load_policy_parts

    ckpt = C.checkpoint_for(args, args.task, "favla")
    parts = load_policy_parts(ckpt)
    cycle = C.cycle_length(args, (args.task, "favla"))
    setting = C.adaptive_setting(args, cycle)
    env = sim_tasks.make_env(args.task, num_worlds=args.world + 1, backend=args.backend, image_size=parts.image_size)
    policy = parts.make(setting.runtime, instruction=env.instruction, action_limits=env.action_limits)
    res = rollout_batch(env, policy, seed=args.seed, max_steps=args.max_steps, trace=True)
    tr = trace_for_world(res, args.world, label_cfg=parts.label_config())
    C.report.plot_frequency_trace(tr, f"{args.out}/frequency_trace.png",
                                  title=f"{args.task}: force-adaptive frequency ({parts.model_name})"
                                  + (" — TINY-SCALE SMOKE RUN" if args.quick else ""))
    m = res["metrics"]
    corr = (float(np.corrcoef(tr["nu"], tr["future_variance"])[0, 1])
            if tr["nu"].std() > 0 and tr["future_variance"].std() > 0 else float("nan"))
    summary = {"task": args.task, "checkpoint": str(ckpt), "steps": int(res["steps"][args.world]),
               "success": bool(m["success"][args.world]), "peak_force": float(m["peak_force"][args.world]),
               "mean_n": float(tr["n"].mean()), "ae_calls": int(tr["ae_call"].sum()),
               "corr_nu_future_variance": corr, "setting": setting.label}
    table = C.report.markdown_table(list(summary), [list(summary.values())])
    C.write_outputs(args, "frequency_trace", title="Frequency trace of one adaptive episode", table_md=table,
                    data={"summary": summary, "trace": tr},
                    notes="Figure: `frequency_trace.png`. corr = Pearson correlation of ν̃_t with the post-hoc "
                          "future force variance label.")
    print(table)


if __name__ == "__main__":
    main()
