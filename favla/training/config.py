"""Training configuration: one frozen dataclass that fully describes a training run.

A ``TrainConfig`` is created from a named preset in the ``configs`` package (``configs.get_config("gear")``) and
overridden from the command line by tyro (``python -m favla.train --config gear --batch-size 2``). Everything a run
needs is in it (task, model variant/size and overrides, data and checkpoint locations, optimizer and schedule,
logging, sharding, force-variance label settings), and it is saved as JSON into every checkpoint so that a checkpoint
alone is enough to rebuild the model for inference.

Paper defaults (Appendix "Training Details"): 30k steps, batch 8, AdamW, cosine decay 2.5e-5 -> 1e-6, LoRA from pi0
weights. openpi's optimizer settings: b1 0.9, b2 0.95, weight decay 1e-10, global-norm clip 1.0. Those
learning rates are for LoRA fine-tuning a pre-trained pi0; the task presets in ``configs`` use larger rates for the
small models trained from scratch on simulated data and say so.
"""

from __future__ import annotations

import ast
import dataclasses
import json
import pathlib
from typing import Annotated, Any, Literal, get_args

import tyro

from favla.data.keys import DatasetKeys, KeysError

Task = Literal["usb", "gear", "box", "wipe"]
Variant = Literal["favla", "favla_adapter_only", "pi0", "pi0_force", "ta_vla", "forcevla"]
ModelSize = Literal["full", "small", "tiny"]
WandbMode = Literal["offline", "online", "disabled"]

VARIANTS: tuple[str, ...] = get_args(Variant)
TASKS: tuple[str, ...] = get_args(Task)

# Demonstrations per task that the missing-dataset hint asks `python -m sim_tasks.collect` for (the paper's dataset
# sizes; "demo" is the demo preset's).
EPISODES: dict[str, int] = {"usb": 80, "gear": 80, "box": 50, "wipe": 50, "demo": 8}


def default_episodes(task: str) -> int:
    """How many demonstrations a task's dataset holds by default (:data:`EPISODES`; 80 for a task not listed)."""
    return EPISODES.get(task, 80)


class ConfigError(ValueError):
    """A training configuration value is invalid; the message names the field."""


# ``--keys '{"images": {"head": "observation.images.cam_high"}, "force": null}'``: the column mapping as JSON on the
# command line (fields not given keep DatasetKeys' defaults); stored in checkpoints as its dict.
_KEYS_ARG = tyro.constructors.PrimitiveConstructorSpec(
    nargs=1, metavar="JSON", instance_from_str=lambda args: DatasetKeys.parse(args[0]),
    is_instance=lambda x: isinstance(x, DatasetKeys), str_from_instance=lambda k: [k.to_json()])


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Everything that defines one training run (see module docstring)."""

    # --- identity -----------------------------------------------------------------------------------------------
    name: str = "gear"
    """Run name: default checkpoint dir is ./checkpoints/<name>; also the wandb run name."""
    task: Task = "gear"
    """Simulated task whose dataset is trained on (usb, gear, box, wipe)."""
    variant: Variant = "favla"
    """Model variant (FAVLA or a baseline/ablation)."""
    model_size: ModelSize = "small"
    """Model size preset of favla.models.config: full (pi0-sized), small, tiny."""
    model_overrides: tuple[str, ...] = ()
    """Extra ModelConfig fields as key=value (Python literals), e.g. --model-overrides num_denoise_steps=5."""
    dtype: Literal["auto", "float32", "bfloat16"] = "auto"
    """Compute dtype: auto = bfloat16 on GPU/TPU, float32 on CPU. Trainable parameters are stored in float32 (see
    frozen_in_compute_dtype for the frozen ones)."""
    frozen_in_compute_dtype: bool = True
    """With LoRA: store the frozen pretrained matmul weights in the compute dtype (exact, every use casts them to it;
    halves their memory and traffic under bf16). False keeps them in float32."""
    lora: Literal["auto", "on", "off"] = "auto"
    """LoRA fine-tuning: auto = on when --init-from is given and the model size is full, else off."""
    freeze_vision: bool = False
    """With LoRA: freeze SigLIP too (it has no LoRA factors, so it then does not change at all). Off by default: as in
    openpi's pi0 LoRA fine-tune, LoRA freezes the Gemma experts' pretrained weights and SigLIP trains in full."""

    # --- data -----------------------------------------------------------------------------------------------------
    data_dir: str | None = None
    """LeRobot dataset directory (v2.0, v2.1 or v3.0; images or videos); default ./data/<task>."""
    keys: Annotated[DatasetKeys, _KEYS_ARG] = DatasetKeys()
    """Dataset column mapping as JSON (favla.data.keys.DatasetKeys): cameras, state, action, force (null: no F/T
    data, pi0 only), force_count, task, timestamp; "column[a:b]" selects a slice, e.g. --keys '{"images": {"head":
    "observation.images.cam_high", "wrist": "observation.images.cam_left_wrist"}, "state": "observation.state[0:7]",
    "action": "action[0:7]", "force": null}'. Fields not given keep their defaults (what sim_tasks.collect writes)."""
    episodes: int | None = None
    """Number of episodes the missing-dataset hint tells collect to write (default: the task's preset)."""
    augment: bool = True
    """Image augmentation (crop/rotation on non-wrist cameras, colour jitter on all) during training."""
    label_window: int | None = None
    """Force-variance label window W (frames); None = the action horizon (paper: W = chunk size)."""
    label_weights: tuple[float, ...] | None = None
    """Per-axis weights w_j of the six F/T channels for the variance label; None = the data pipeline's default."""
    label_alpha: float | None = None
    """EMA coefficient alpha of the variance label; None = the data pipeline's default."""
    label_sigma: float | None = None
    """tanh normalization scale sigma of the variance label; None = the data pipeline's default."""
    prefix_delay: int = 0
    """Largest prefix delay D (frames): each sample pairs the VLM prefix (images, instruction, force history,
    variance label) of frame t - d, d ~ U{0..D} (clamped at the episode start), with the action expert's inputs
    (state, latest force) and the action targets of frame t: what the k-th AE call of a visual cycle sees at
    inference (favla.data.loader). D = C - 1 covers a cycle of C steps (3 for the tiny models, 7 for small/full);
    0 = the same frame for both."""
    prefix_delay_p0: float | None = None
    """With ``prefix_delay`` D > 0: the probability of d = 0, the other delays 1..D sharing the rest equally (e.g.
    0.5 keeps half the samples on a fresh prefix, like the first AE call of every cycle); None = d ~ U{0..D}."""
    force_dropout: float = 0.0
    """Probability per training sample that its force inputs (the prefix's history and the action expert's latest
    window, of every frame the sample reads) are zeroed, i.e. set to the normalized mean reading: the sample must be
    solved from the images and the state. A remedy for a policy that keys its actions on its own contact force, the
    "copycat" shortcut of imitation from observation histories (ChauffeurNet's past-motion dropout); 0 = off.
    Inference always sees the force."""
    num_workers: int = 2
    """Host threads the data loader may use."""
    tokenizer_path: str | None = None
    """SentencePiece model (e.g. PaliGemma's) for the instruction, copied into every checkpoint; None = the offline
    byte-level tokenizer (the small and tiny models' vocabulary; the full model refuses it), "byte" = that tokenizer
    on purpose (a full-size model from scratch)."""

    # --- optimization ---------------------------------------------------------------------------------------------
    batch_size: int = 8
    """Global batch size (samples per optimizer step, summed over the devices)."""
    num_train_steps: int = 30_000
    """Optimizer steps of the whole run (a resumed run continues to this step)."""
    peak_lr: float = 2.5e-5
    """Learning rate at the end of the linear warmup (then cosine decay to end_lr)."""
    end_lr: float = 1e-6
    """Learning rate at the end of the cosine decay."""
    warmup_steps: int = 1_000
    """Linear warmup steps from 0 to peak_lr."""
    decay_steps: int | None = None
    """Cosine decay length (warmup included); None = num_train_steps."""
    b1: float = 0.9
    """AdamW beta1."""
    b2: float = 0.95
    """AdamW beta2."""
    weight_decay: float = 1e-10
    """AdamW decoupled weight decay."""
    clip_grad_norm: float = 1.0
    """Global gradient-norm clip."""
    ema_decay: float | None = None
    """EMA of the trainable parameters (e.g. 0.99); None = off. Inference loads the EMA weights when present."""
    seed: int = 0
    """Seeds the initialisation, the batch order, dropout and the flow-matching noise."""

    # --- initialization -------------------------------------------------------------------------------------------
    init_from: str | None = None
    """pi0 checkpoint in openpi's parameter layout (dir holding params/ or the params dir); None = from scratch."""

    # --- checkpoints and logging ----------------------------------------------------------------------------------
    checkpoint_dir: str | None = None
    """Default ./checkpoints/<name>."""
    save_interval: int = 1_000
    """Steps between checkpoints (one is also written at the last step)."""
    max_to_keep: int | None = 3
    """Checkpoints kept (oldest deleted first), at least 1 (the final one); None keeps all."""
    resume: bool = False
    """Continue from the latest checkpoint in checkpoint_dir that verifies (a checkpoint_dir without one is an
    error: a mistyped path must not start a new run)."""
    overwrite: bool = False
    """Delete an existing checkpoint_dir before training (otherwise an existing one without --resume is an error)."""
    log_interval: int = 50
    """Steps between logged metrics (their mean over the interval)."""
    wandb_mode: WandbMode = "offline"
    """wandb: offline (the default: files only, no network), online (uploads) or disabled."""
    wandb_project: str = "favla"
    """wandb project name."""
    wandb_dir: str | None = None
    """Parent dir of wandb's run files (wandb writes <wandb_dir>/wandb/...); default <checkpoint_dir>."""
    progress_bar: bool = True
    """Show a tqdm progress bar (steps, mean loss since the last log)."""

    # --- devices --------------------------------------------------------------------------------------------------
    fsdp_devices: int = 1
    """Devices per FSDP group: the mesh is (batch = n_devices / fsdp_devices, fsdp = fsdp_devices), over the devices
    of every process in a multi-process run."""
    ordered_reduction: bool = False
    """Sum the devices' partial losses and gradients in a fixed order of the mesh positions (all-to-all and
    all-gather carry them, copies only; favla.training.reduction) instead of XLA's all-reduces, whose order is the
    collective library's: N processes x M devices then train bit-identically to 1 x N*M (and fsdp_devices changes
    nothing either). Each device draws its own samples' randomness (the step key folded with its mesh position),
    so the random draws depend on the device count. Costs memory: every device holds the whole parameters and
    gradients during the step (FSDP still shards the optimizer state). Off: XLA's all-reduces (the default)."""

    # --- processes (multi-host, favla.training.distributed) -------------------------------------------------------
    coordinator_address: str | None = None
    """HOST:PORT of process 0's coordination service, the same on every process of a multi-process run; None = from
    the environment (SLURM, Open MPI, $JAX_COORDINATOR_ADDRESS) or a single process. Not part of the saved run."""
    num_processes: int | None = None
    """Processes of a multi-process run (one per host, usually); None = from the environment or 1."""
    process_id: int | None = None
    """This process's index in 0..num_processes-1 (0 writes checkpoints' once-only files and logs); None = from the
    environment."""

    # ---------------------------------------------------------------------------------------------------------------
    def __post_init__(self) -> None:
        _positive(self, "batch_size", "num_train_steps", "save_interval", "log_interval", "fsdp_devices")
        if not isinstance(self.prefix_delay, int) or isinstance(self.prefix_delay, bool) or self.prefix_delay < 0:
            raise ConfigError(f"prefix_delay: expected an integer >= 0 (frames; the visual cycle length - 1 "
                              f"covers every AE call of a cycle), got {self.prefix_delay!r}")
        if not 0.0 <= self.force_dropout <= 1.0:
            raise ConfigError(f"force_dropout: expected a probability in [0, 1] (0 = off), got {self.force_dropout!r}")
        if self.prefix_delay_p0 is not None:
            p0 = self.prefix_delay_p0
            if isinstance(p0, bool) or not isinstance(p0, (int, float)) or not 0.0 <= p0 <= 1.0:
                raise ConfigError(f"prefix_delay_p0: expected a probability in [0, 1] or None (uniform delays), "
                                  f"got {p0!r}")
            if self.prefix_delay == 0:
                raise ConfigError(f"prefix_delay_p0: set to {p0!r} but prefix_delay is 0 (no delays to draw); "
                                  f"pass --prefix-delay D > 0 or drop --prefix-delay-p0")
        if self.max_to_keep is not None and (not isinstance(self.max_to_keep, int) or isinstance(self.max_to_keep, bool)
                                             or self.max_to_keep < 1):
            raise ConfigError(f"max_to_keep: expected an integer >= 1 (1 keeps only the final checkpoint) or None "
                              f"(keep all), got {self.max_to_keep!r}")
        if self.warmup_steps < 0:
            raise ConfigError(f"warmup_steps: expected >= 0, got {self.warmup_steps}")
        if self.decay_steps is not None and self.decay_steps <= self.warmup_steps:
            raise ConfigError(f"decay_steps: expected > warmup_steps ({self.warmup_steps}), got {self.decay_steps}")
        if not (self.peak_lr > 0 and self.end_lr >= 0):
            raise ConfigError(f"peak_lr/end_lr: expected peak > 0 and end >= 0, got {self.peak_lr}, {self.end_lr}")
        if self.ema_decay is not None and not 0.0 < self.ema_decay < 1.0:
            raise ConfigError(f"ema_decay: expected in (0, 1) or None, got {self.ema_decay}")
        if self.label_weights is not None and len(self.label_weights) != 6:
            raise ConfigError(f"label_weights: expected 6 values (fx fy fz tx ty tz), got {len(self.label_weights)}")
        if self.task not in TASKS:
            raise ConfigError(f"task: expected one of {TASKS}, got {self.task!r}")
        if self.variant not in VARIANTS:
            raise ConfigError(f"variant: expected one of {VARIANTS}, got {self.variant!r}")
        if self.num_processes is not None and (not isinstance(self.num_processes, int) or self.num_processes < 1):
            raise ConfigError(f"num_processes: expected a positive integer, got {self.num_processes!r}")
        if self.process_id is not None:
            top = self.num_processes - 1 if self.num_processes is not None else None
            if not isinstance(self.process_id, int) or self.process_id < 0 or (top is not None and self.process_id > top):
                raise ConfigError(f"process_id: expected an integer in 0..{'num_processes-1' if top is None else top}"
                                  f", got {self.process_id!r}")
        if self.freeze_vision and not self.use_lora():
            raise ConfigError(f"freeze_vision: applies only under LoRA (lora='on', or 'auto' with --init-from and "
                              f"--model-size full), got lora={self.lora!r}; pass --lora on or drop --freeze-vision")
        parse_overrides(self.model_overrides)  # fail early on malformed key=value
        if not isinstance(self.keys, DatasetKeys):
            raise ConfigError(f"keys: expected a DatasetKeys, got {self.keys!r}")

    # --- derived values -------------------------------------------------------------------------------------------
    @property
    def resolved_data_dir(self) -> pathlib.Path:
        return pathlib.Path(self.data_dir if self.data_dir is not None else f"./data/{self.task}")

    @property
    def resolved_checkpoint_dir(self) -> pathlib.Path:
        return pathlib.Path(self.checkpoint_dir if self.checkpoint_dir is not None else f"./checkpoints/{self.name}")

    @property
    def resolved_wandb_dir(self) -> pathlib.Path:
        return pathlib.Path(self.wandb_dir) if self.wandb_dir is not None else self.resolved_checkpoint_dir

    @property
    def resolved_decay_steps(self) -> int:
        return self.decay_steps if self.decay_steps is not None else max(self.num_train_steps, self.warmup_steps + 1)

    @property
    def model_config_name(self) -> str:
        return f"{self.variant}_{self.model_size}"

    def resolved_dtype(self, platform: str | None = None) -> str:
        """The compute dtype: ``auto`` picks bfloat16 on accelerators and float32 on CPU."""
        if self.dtype != "auto":
            return self.dtype
        if platform is None:
            import jax

            platform = jax.default_backend()
        return "float32" if platform == "cpu" else "bfloat16"

    def use_lora(self) -> bool:
        if self.lora == "auto":
            return self.init_from is not None and self.model_size == "full"
        return self.lora == "on"

    def collect_command(self) -> str:
        """The exact command that creates this config's dataset."""
        episodes = self.episodes if self.episodes is not None else default_episodes(self.task)
        return f"python -m sim_tasks.collect --task {self.task} --episodes {episodes} --out {self.resolved_data_dir}"

    def without_launch(self) -> TrainConfig:
        """This config with the launch fields (:data:`LAUNCH_FIELDS`) unset: what a checkpoint stores, since a
        resumed run may have another process layout."""
        return dataclasses.replace(self, **{k: None for k in LAUNCH_FIELDS})

    # --- serialization --------------------------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, sort_keys=True)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TrainConfig:
        """Inverse of ``to_dict`` (JSON turns tuples into lists; unknown keys are an error naming them). A LoRA run
        saved without ``freeze_vision`` reads back with it True: LoRA froze SigLIP before the field existed."""
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ConfigError(f"TrainConfig: unknown fields {unknown}")
        fixed = {k: tuple(v) if isinstance(v, list) else v for k, v in d.items()}
        if "keys" in fixed:
            try:
                fixed["keys"] = DatasetKeys.from_dict(fixed["keys"])
            except KeysError as e:
                raise ConfigError(f"keys: {e}") from None
        cfg = cls(**fixed)
        if "freeze_vision" not in d and cfg.use_lora():
            cfg = dataclasses.replace(cfg, freeze_vision=True)
        return cfg


LAUNCH_FIELDS = ("coordinator_address", "num_processes", "process_id")
"""How this launch joins its processes; not part of the run (a checkpoint of 2 processes resumes on 1)."""


def _positive(cfg: TrainConfig, *names: str) -> None:
    for n in names:
        v = getattr(cfg, n)
        if not isinstance(v, int) or v <= 0:
            raise ConfigError(f"{n}: expected a positive integer, got {v!r}")


def parse_overrides(items: tuple[str, ...]) -> dict[str, Any]:
    """Parse ``("key=value", ...)``; values are Python literals (``5``, ``0.1``, ``'bfloat16'``, ``(16, 32)``).

    A bare word that is not a literal (``dtype=bfloat16``) is kept as a string.
    """
    out: dict[str, Any] = {}
    for item in items:
        if "=" not in item:
            raise ConfigError(f"model_overrides: expected key=value, got {item!r}")
        key, raw = item.split("=", 1)
        key = key.strip().replace("-", "_")
        if not key.isidentifier():
            raise ConfigError(f"model_overrides: {key!r} is not a field name")
        try:
            val = ast.literal_eval(raw)
        except (ValueError, SyntaxError):
            val = raw
        out[key] = val
    return out
