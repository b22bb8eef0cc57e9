"""Train a FAVLA model or a baseline: ``python -m favla.train --config NAME [overrides]``.

``--config`` picks a preset from the ``configs`` registry (``python -m favla.train --list`` prints them); every
``TrainConfig`` field can then be overridden with a kebab-case flag, e.g.::

    python -m favla.train --config gear                                   # FAVLA on ./data/gear, preset defaults
    python -m favla.train --config gear_pi0 --model-size tiny --num-train-steps 3 --batch-size 2 \\
        --data-dir DIR --checkpoint-dir DIR
    python -m favla.train --config gear --resume                          # continue after a crash / kill
    python -m favla.train --config gear_paper --init-from ~/openpi/pi0_base   # paper recipe from pi0 weights
    python -m favla.train --config demo --model-overrides num_denoise_steps=5 --wandb-mode disabled

``python -m favla.train --config gear --help`` lists all flags with the preset's values as defaults.
"""

from __future__ import annotations

import argparse
import sys

import tyro


def parse_args(argv: list[str] | None = None):
    """(TrainConfig, list_only) from the command line."""
    import configs

    argv = list(sys.argv[1:] if argv is None else argv)
    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--config", default=None)
    pre.add_argument("--list", action="store_true")
    known, rest = pre.parse_known_args(argv)
    if known.list:
        return None, True
    if known.config is None:
        if any(a in ("-h", "--help") for a in rest):
            print(__doc__)
            return None, True
        raise SystemExit(f"error: --config NAME is required; known configs: {', '.join(configs.list_configs())}")
    base = configs.get_config(known.config)
    cfg = tyro.cli(type(base), default=base, args=rest, prog=f"python -m favla.train --config {known.config}",
                   description=__doc__)
    return cfg, False


def config_table() -> str:
    """The registry as an aligned table: what each named config trains, on what data, for how long."""
    import configs

    header = ("name", "task", "variant", "model", "lora", "batch", "steps", "peak_lr", "data")
    rows = [header]
    for name in configs.list_configs():
        c = configs.get_config(name)
        rows.append((name, c.task, c.variant, c.model_size, c.lora, str(c.batch_size), str(c.num_train_steps),
                     f"{c.peak_lr:g}", str(c.resolved_data_dir)))
    widths = [max(len(r[i]) for r in rows) for i in range(len(header))]
    return "\n".join("  ".join(v.ljust(w) for v, w in zip(r, widths)).rstrip() for r in rows)


def main(argv: list[str] | None = None) -> int:
    from favla.cache import enable_compilation_cache
    from favla.training.config import ConfigError

    try:
        cfg, list_only = parse_args(argv)
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if list_only:
        print(config_table())
        return 0
    enable_compilation_cache()
    from favla.data.lerobot import DatasetError
    from favla.training import data as tdata
    from favla.training.trainer import train

    try:
        result = train(cfg)
    except (ConfigError, tdata.MissingDatasetError, DatasetError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    last = result.history[-1] if result.history else {}
    summary = ", ".join(f"{k}={last[k]:.4g}" for k in ("loss", "action_loss", "variance_loss") if k in last)
    # the last step's own losses (the progress bar and wandb show means over each log interval)
    summary = f" (last step: {summary})" if summary else " (no steps left to run)"  # e.g. --resume of a finished run
    print(f"done: {cfg.name} step {int(result.state.step)}{summary}; checkpoints in {result.checkpoint_dir}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
