"""Experiment logging: wandb (offline by default, no network needed) and a console progress bar (tqdm).

``wandb_mode="offline"`` writes a real wandb run under ``<checkpoint_dir>/wandb/`` (sync later with
``wandb sync <dir>/wandb/offline-run-*``); ``"online"`` logs to the wandb server (needs ``wandb login``);
``"disabled"`` logs nothing. The wandb run id is kept in ``<checkpoint_dir>/wandb_id.txt`` so that a resumed run
continues the same wandb run.
"""

from __future__ import annotations

import uuid
from typing import Any

import tqdm

from favla.training.config import TrainConfig
from favla.io import write_text_atomic


class RunLogger:
    """wandb + tqdm for one training run. Use as a context manager. ``enabled`` False (the processes other than 0
    of a multi-process run) logs and shows nothing."""

    def __init__(self, cfg: TrainConfig, *, start_step: int, resuming: bool, extra_config: dict[str, Any],
                 enabled: bool = True):
        self.cfg = cfg
        self.enabled = enabled
        self.run = None
        if enabled and cfg.wandb_mode != "disabled":
            import wandb

            ckpt_dir = cfg.resolved_checkpoint_dir
            ckpt_dir.mkdir(parents=True, exist_ok=True)
            wandb_dir = cfg.resolved_wandb_dir
            wandb_dir.mkdir(parents=True, exist_ok=True)
            id_file = ckpt_dir / "wandb_id.txt"
            run_id = id_file.read_text().strip() if (resuming and id_file.exists()) else uuid.uuid4().hex[:8]
            self.run = wandb.init(
                project=cfg.wandb_project,
                name=cfg.name,
                id=run_id,
                resume="allow",
                mode=cfg.wandb_mode,
                dir=str(wandb_dir),
                config={"train": cfg.to_dict(), **extra_config},
                settings=wandb.Settings(console="off", silent=True, x_disable_stats=True),
            )
            write_text_atomic(id_file, run_id)
        self.bar = tqdm.tqdm(
            total=cfg.num_train_steps,
            initial=start_step,
            desc=cfg.name,
            dynamic_ncols=True,
            disable=not (cfg.progress_bar and enabled),
        )

    def log(self, step: int, metrics: dict[str, float]) -> None:
        """Log averaged metrics at ``step`` (the number of completed steps)."""
        if self.run is not None:
            self.run.log(metrics, step=step)
        shown = {k: metrics[k] for k in ("loss", "action_loss", "variance_loss", "grad_norm", "lr") if k in metrics}
        self.bar.set_postfix({k: f"{v:.3g}" for k, v in shown.items()}, refresh=False)

    def write(self, msg: str) -> None:
        """Print a line above the progress bar (nothing when not ``enabled``)."""
        if self.enabled:
            self.bar.write(msg)

    def advance(self, n: int = 1) -> None:
        self.bar.update(n)

    def close(self) -> None:
        self.bar.close()
        if self.run is not None:
            self.run.finish()
            self.run = None

    def __enter__(self) -> RunLogger:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()
