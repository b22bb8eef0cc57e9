"""Run all five experiment scripts in order (sharing cached evaluations): ``python -m experiments.run_all [--quick]``.

Extra arguments are passed to every script (e.g. ``--checkpoint-root``, ``--trials``, ``--seed``).
"""

from __future__ import annotations

import sys
import time

from experiments import component_ablation, frequency_ablation, frequency_trace, main_comparison, peak_force


def main(argv=None) -> None:
    argv = list(sys.argv[1:] if argv is None else argv)
    for mod in (main_comparison, peak_force, component_ablation, frequency_ablation, frequency_trace):
        t0 = time.time()
        print(f"==== {mod.__name__} ====", flush=True)
        mod.main(argv)
        print(f"==== {mod.__name__} done in {time.time() - t0:.0f}s ====", flush=True)


if __name__ == "__main__":
    main()
