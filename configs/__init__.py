"""Named training configurations: the presets ``python -m favla.train --config NAME`` starts from.

``get_config(name)`` returns a frozen ``favla.training.config.TrainConfig``; ``list_configs()`` lists the names.

Names
-----
- ``usb``, ``gear``, ``box``, ``wipe``: FAVLA on that task's simulated dataset (``./data/<task>``).
- ``<task>_<variant>`` for the baselines and the ablation: ``pi0``, ``pi0_force``, ``ta_vla``, ``forcevla``,
  ``favla_adapter_only`` (e.g. ``gear_pi0``, ``wipe_forcevla``). Same data, schedule and seed as the FAVLA preset of
  the task, so that runs differ only in the model.
- ``<task>_paper``: the paper's recipe (full-size model, LoRA, pi0 initialization expected via ``--init-from``
  (without it the full model starts from random weights, as ``favla.bench.train`` uses it),
  batch 8, 30k steps, 2.5e-5 -> 1e-6 cosine; flow-matching noise on the padded action channels, as pi0 was trained:
  ``favla.training.trainer.default_noise_on_padding``). For a GPU with a pi0 checkpoint in openpi's layout.
- ``demo``: a tiny model for ``make demo`` and smoke tests (few minutes on a laptop CPU).

Why the task presets differ from the paper: the paper LoRA-fine-tunes a pre-trained 3.3B pi0, for which 2.5e-5 is a
fine-tuning rate. The presets here train the ``small`` model FROM SCRATCH on a few dozen simulated demonstrations,
where such a rate barely moves randomly initialized weights; we use a from-scratch transformer recipe instead:
batch 32, peak 3e-4 after 500 warmup steps, cosine to 3e-6 over 20k steps, EMA 0.999 of the weights for evaluation.
AdamW betas, weight decay and clipping stay at openpi's values.
"""

from __future__ import annotations

import dataclasses

from favla.training.config import TASKS, ConfigError, TrainConfig, default_episodes

BASELINES: tuple[str, ...] = ("pi0", "pi0_force", "ta_vla", "forcevla", "favla_adapter_only")


# Label sigma (N) per task: the value that maps the task's 90th percentile of sqrt(EMA force variance) on expert
# demonstrations to tanh(1) = 0.76 (W = 32), as `python -m favla.data.stats` suggests: box 0.916 (60 episodes), wipe
# 4.52, usb 2.01, gear 2.18 (30 each). usb and gear keep the data pipeline's default of 2 N (None).
# tests/test_data_sim.py re-measures these on fresh expert episodes so a change to a scene or an expert that moves
# the force statistics cannot silently flatten (a box sigma of 7.5 gives labels <= 0.15, adaptive n stuck at 1) or
# saturate the labels.
_LABEL_SIGMA = {"box": 0.92, "wipe": 4.5}


def _task_preset(task: str) -> TrainConfig:
    return TrainConfig(
        label_sigma=_LABEL_SIGMA.get(task),
        name=task,
        task=task,
        variant="favla",
        model_size="small",
        batch_size=32,
        num_train_steps=20_000,
        peak_lr=3e-4,
        end_lr=3e-6,
        warmup_steps=500,
        ema_decay=0.999,
        save_interval=2_000,
        log_interval=100,
    )


def _paper_preset(task: str) -> TrainConfig:
    # Appendix "Training Details": pi0 weights + LoRA, 30k iterations, batch 8, cosine 2.5e-5 -> 1e-6.
    return TrainConfig(
        label_sigma=_LABEL_SIGMA.get(task),
        name=f"{task}_paper",
        task=task,
        variant="favla",
        model_size="full",
        lora="on",
        batch_size=8,
        num_train_steps=30_000,
        peak_lr=2.5e-5,
        end_lr=1e-6,
        warmup_steps=1_000,
        save_interval=5_000,
        log_interval=100,
    )


def _demo() -> TrainConfig:
    return TrainConfig(
        name="demo",
        task="gear",
        variant="favla",
        model_size="tiny",
        data_dir="./data/demo",
        episodes=default_episodes("demo"),
        batch_size=8,
        num_train_steps=300,
        peak_lr=1e-3,
        end_lr=1e-5,
        warmup_steps=20,
        save_interval=100,
        log_interval=10,
        max_to_keep=1,
        # Rematerialization saves memory on big models; at this size it only costs compile time.
        model_overrides=("remat=False",),
        ema_decay=0.99,
    )


def _build_registry() -> dict[str, TrainConfig]:
    reg: dict[str, TrainConfig] = {}
    for task in TASKS:
        base = _task_preset(task)
        reg[task] = base
        for variant in BASELINES:
            name = f"{task}_{variant}"
            reg[name] = dataclasses.replace(base, name=name, variant=variant)
        reg[f"{task}_paper"] = _paper_preset(task)
    reg["demo"] = _demo()
    return reg


_REGISTRY = _build_registry()


def list_configs() -> list[str]:
    """All registered config names, sorted."""
    return sorted(_REGISTRY)


def get_config(name: str) -> TrainConfig:
    """The named ``TrainConfig``; unknown names raise ``ConfigError`` listing the known ones."""
    try:
        return _REGISTRY[name]
    except KeyError:
        raise ConfigError(f"config: unknown name {name!r}; known configs: {', '.join(list_configs())}") from None
