"""Trial by trial: do two evaluations of the same settings on the same seeded trials agree?

For checking a re-run against a committed result (the same recipe retrained on another machine, or the same
checkpoint evaluated again), where the success rates alone can agree by chance and hide that the episodes did not:

    python -m experiments.compare_evals A.json B.json

``A`` and ``B`` are ``favla.evaluate --json`` outputs (every setting they share is compared) or single-setting
summaries from an experiment's evaluation cache (``results/.../evals/...json``). Per setting: successes in each, the
trials where only one succeeded, their exact McNemar p, how many trials ended at the same step, and whether every
per-trial record (success, peak force, failure reason, steps, AE calls) is bit-identical. The machines are printed
when the files record them (``favla.bench.host_info``): bit-identical results are expected only from one machine.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys

from favla.policy.stats import mcnemar_exact

SINGLE = "(single setting)"


def load_settings(path: pathlib.Path) -> tuple[dict[str, dict], dict]:
    """``({setting label: summary}, {"machine": ..., "trained_on": ...})`` of one evaluation file."""
    try:
        data = json.loads(pathlib.Path(path).read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise SystemExit(f"{path}: cannot read an evaluation JSON ({e})") from None
    machines = {k: data.get(k) for k in ("machine", "trained_on")}
    if "settings" in data:
        return data["settings"], machines
    if "per_trial" in data:
        return {SINGLE: data}, machines
    raise SystemExit(f"{path}: neither a favla.evaluate output (key 'settings') nor one setting's summary "
                     f"(key 'per_trial')")


def compare_setting(a: dict, b: dict, label: str) -> dict:
    """Trial-by-trial agreement of two summaries of one setting (same trials, same seeds)."""
    ta, tb = a["per_trial"], b["per_trial"]
    if len(ta["success"]) != len(tb["success"]):
        raise SystemExit(f"setting {label!r}: per_trial.success has {len(ta['success'])} trials in one file and "
                         f"{len(tb['success'])} in the other; compare evaluations of the same trials")
    sa, sb = [bool(x) for x in ta["success"]], [bool(x) for x in tb["success"]]
    only_a = sum(x and not y for x, y in zip(sa, sb))
    only_b = sum(y and not x for x, y in zip(sa, sb))
    return {"setting": label, "trials": len(sa), "successes": [sum(sa), sum(sb)],
            "same_outcome": len(sa) - only_a - only_b, "only_a": only_a, "only_b": only_b,
            "mcnemar_p": mcnemar_exact(only_a, only_b),
            "same_steps": sum(x == y for x, y in zip(ta["steps"], tb["steps"])),
            "identical": ta == tb}


def compare(path_a: pathlib.Path, path_b: pathlib.Path) -> list[dict]:
    """One row per setting both files hold (a single-setting file pairs with the other file's only setting)."""
    a, _ = load_settings(path_a)
    b, _ = load_settings(path_b)
    if SINGLE in a or SINGLE in b:
        if len(a) != 1 or len(b) != 1:
            raise SystemExit("a single-setting summary can only be compared with one setting: the other file holds "
                             f"{sorted(b if SINGLE in a else a)}")
        (label_a, x), (label_b, y) = *a.items(), *b.items()
        pairs = [(label_b if label_a == SINGLE else label_a, x, y)]
    else:
        pairs = [(label, a[label], b[label]) for label in a if label in b]
        if not pairs:
            raise SystemExit(f"no setting in common: {sorted(a)} against {sorted(b)}")
    return [compare_setting(x, y, label) for label, x, y in pairs]


def markdown(rows: list[dict]) -> str:
    lines = ["| setting | trials | successes A / B | same outcome | only A / only B | McNemar p | same steps | "
             "bit-identical |", "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['setting']} | {r['trials']} | {r['successes'][0]} / {r['successes'][1]} | "
                     f"{r['same_outcome']} | {r['only_a']} / {r['only_b']} | {r['mcnemar_p']:.3g} | "
                     f"{r['same_steps']} | {'yes' if r['identical'] else 'no'} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> list[dict]:
    p = argparse.ArgumentParser(prog="python -m experiments.compare_evals", description=__doc__.split("\n\n")[0])
    p.add_argument("a", type=pathlib.Path, help="evaluation JSON A (e.g. the committed one)")
    p.add_argument("b", type=pathlib.Path, help="evaluation JSON B (e.g. the re-run)")
    args = p.parse_args(argv)
    rows = compare(args.a, args.b)
    for name, path in (("A", args.a), ("B", args.b)):
        machines = load_settings(path)[1]
        known = {k: v for k, v in machines.items() if v}
        print(f"{name}: {path}" + "".join(f"\n   {k}: {v}" for k, v in known.items()))
    print(markdown(rows))
    return rows


if __name__ == "__main__":
    main(sys.argv[1:])
