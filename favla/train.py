"""Train a FAVLA model or a baseline: ``python -m favla.train --config NAME [overrides]``.

``--config`` picks a preset from the ``configs`` registry (``python -m favla.train --list`` prints them); every
``TrainConfig`` field can then be overridden with a kebab-case flag, e.g.::

    python -m favla.train --config gear                                   # FAVLA on ./data/gear, preset defaults
    python -m favla.train --config gear_pi0 --model-size tiny --num-train-steps 3 --batch-size 2 \\
        --data-dir DIR --checkpoint-dir DIR
    python -m favla.train --config gear --resume                          # continue after a crash / kill (reads the
                                                                          # saved config: no need to repeat flags)
    python -m favla.train --config gear_paper --init-from ~/openpi/pi0_base   # paper recipe from pi0 weights
    python -m favla.train --config demo --model-overrides num_denoise_steps=5 --wandb-mode disabled
    python -m favla.train --config gear --coordinator-address host0:29500 --num-processes 2 --process-id 0  # + id 1
                                                                          # on the second host (docs/training.md)

``python -m favla.train --config gear --help`` lists all flags with the preset's values as defaults.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import traceback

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
    prog = f"python -m favla.train --config {known.config}"
    cfg = tyro.cli(type(base), default=base, args=rest, prog=prog, description=__doc__)
    if cfg.resume:
        from favla.training import distributed

        # reading the checkpoint starts a JAX backend: join the other processes first
        distributed.initialize(cfg)
        saved = saved_config(cfg)
        if saved is not None:  # the flags given now apply on top of the saved run; run() checks them against it
            cfg = tyro.cli(type(base), default=dataclasses.replace(saved, resume=True), args=rest, prog=prog,
                           description=__doc__)
    return cfg, False


def saved_config(cfg):
    """The ``TrainConfig`` of the latest checkpoint in ``cfg``'s checkpoint directory, or None if there is none:
    ``--resume`` starts from it, so a resumed run needs none of the original run's flags again."""
    from favla.training import checkpoint as ckpt
    from favla.training.config import TrainConfig

    if not ckpt.checkpoint_steps(cfg.resolved_checkpoint_dir):
        return None
    _, stored = ckpt.read_config(cfg.resolved_checkpoint_dir)
    saved = TrainConfig.from_dict(stored["train_config"])
    # the saved dtype is the resolved one ("float32"); keep the preset's "auto" when it resolves to the same
    if cfg.dtype == "auto" and cfg.resolved_dtype() == saved.dtype:
        saved = dataclasses.replace(saved, dtype="auto")
    return saved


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
    from favla.training.checkpoint import CheckpointError
    from favla.training.pi0_import import Pi0ImportError
    from favla.training.trainer import train

    from favla.training import distributed

    known = (ConfigError, tdata.MissingDatasetError, DatasetError, CheckpointError, Pi0ImportError)
    try:
        distributed.initialize(cfg)
        # several processes: an error on any one ends every one with its message
        with distributed.failure_guard(plain=known):
            result = train(cfg)
    except known as e:
        print(f"error: {e}", file=sys.stderr)
        return distributed.leave(2)
    except BaseException:
        if not distributed.multi_process():
            raise
        traceback.print_exc()
        return distributed.leave(1)
    last = result.history[-1] if result.history else {}
    summary = ", ".join(f"{k}={last[k]:.4g}" for k in ("loss", "action_loss", "variance_loss") if k in last)
    # the last step's own losses (the progress bar and wandb show means over each log interval)
    summary = f" (last step: {summary})" if summary else " (no steps left to run)"  # e.g. --resume of a finished run
    print(f"done: {cfg.name} step {int(result.state.step)}{summary}; checkpoints in {result.checkpoint_dir}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
