"""Glue between a ``TrainConfig`` and the data pipeline (``favla.data``, workstream C).

``make_train_data(cfg, model_cfg)`` opens the LeRobot dataset at ``cfg.data_dir``, computes (or reads) the
normalization statistics and force-variance labels with the config's label settings, and returns a ``TrainData``
whose ``iterator(start_step)`` yields ``favla.types.Batch`` for steps ``start_step, start_step + 1, ...``; the batch
of step ``s`` is a pure function of (seed, s), which is what makes ``--resume`` exact.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Iterator
from typing import Any

from favla.training.config import TrainConfig


class MissingDatasetError(FileNotFoundError):
    """The config's dataset does not exist; the message has the exact command that creates it."""


@dataclasses.dataclass
class TrainData:
    """Everything the train loop needs from the data side."""

    norm_stats: Any
    """``favla.data.normalize.NormStats`` used to normalize the batches (saved with every checkpoint)."""
    norm_stats_json: dict[str, Any]
    iterator: Callable[[int], Iterator[Any]]
    """``iterator(start_step)`` -> iterator of Batch for steps start_step, start_step+1, ..."""
    augment_fn: Callable[[Any, Any], Any] | None = None
    """Jittable ``augment(rng, batch) -> batch`` applied inside the train step (None: no augmentation)."""
    num_frames: int = 0
    num_episodes: int = 0


def check_dataset(cfg: TrainConfig) -> None:
    """Raise ``MissingDatasetError`` with the collect command when ``data_dir`` holds no dataset."""
    root = cfg.resolved_data_dir
    if not (root / "meta" / "info.json").is_file():
        raise MissingDatasetError(
            f"data_dir: no LeRobot dataset at {root} (missing {root / 'meta' / 'info.json'}). Create it with:\n"
            f"    {cfg.collect_command()}\n"
            f"or point --data-dir at an existing dataset."
        )


def label_kwargs(cfg: TrainConfig, model_cfg: Any) -> dict[str, Any]:
    """Force-variance label settings for the data pipeline (None values = the pipeline's documented defaults)."""
    out: dict[str, Any] = {"window": cfg.label_window if cfg.label_window is not None else model_cfg.action_horizon}
    if cfg.label_weights is not None:
        out["weights"] = tuple(cfg.label_weights)
    if cfg.label_alpha is not None:
        out["alpha"] = cfg.label_alpha
    if cfg.label_sigma is not None:
        out["sigma"] = cfg.label_sigma
    return out


def make_train_data(cfg: TrainConfig, model_cfg: Any) -> TrainData:
    """Build the training data for ``cfg`` (see module docstring)."""
    check_dataset(cfg)
    raise NotImplementedError("favla.data.loader has not landed yet")


def norm_stats_from_dict(d: dict[str, Any]) -> Any:
    """``NormStats`` from its JSON dict (as stored in checkpoints)."""
    from favla.data import normalize

    return normalize.NormStats.from_dict(d)
