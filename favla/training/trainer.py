"""The training loop: build model + data + optimizer from a ``TrainConfig``, train, checkpoint, resume.

``train(cfg)`` is what ``python -m favla.train`` runs; tests call it in-process. Steps:

1. Model config ``<variant>_<size>`` with the resolved compute dtype, LoRA setting and ``model_overrides``.
2. Data: LeRobot dataset at ``data_dir`` (a missing dataset is an error that prints the collect command),
   normalization statistics, force-variance labels, and a loader whose order is a pure function of (seed, step).
3. Parameters: fresh (``init_params``) or imported from a pi0 checkpoint in openpi's layout (``init_from``).
4. Train state on a ``(batch, fsdp)`` device mesh; one jitted step with donated state.
5. Orbax checkpoints every ``save_interval`` steps and at the end; ``resume`` continues from the latest one.

Several processes (``favla.training.distributed``, ``--num-processes``): every process runs this same loop on the
mesh of all processes' devices and loads only its rows of each global batch; orbax writes and restores each
checkpoint in one coordinated operation; process 0 alone writes the once-only files (checksums,
``train_config.json``), logs to wandb and prints.
"""

from __future__ import annotations

import dataclasses
import pathlib
import shutil
import time
from collections.abc import Callable, Iterator
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from favla.data.tokenizer import sentencepiece_path
from favla.training import checkpoint as ckpt
from favla.training import distributed
from favla.training import optimizer as optim
from favla.training import sharding as shard
from favla.training import state as tstate
from favla.training.config import ConfigError, TrainConfig, parse_overrides


@dataclasses.dataclass
class TrainResult:
    """What ``train`` returns: the final state, per-step metrics (host floats) and where checkpoints went."""

    state: tstate.TrainState
    history: list[dict[str, float]]
    checkpoint_dir: pathlib.Path
    start_step: int
    model_cfg: Any


def default_noise_on_padding(cfg: TrainConfig) -> bool:
    """``ModelConfig.noise_on_padding`` for a new run: on where the weights come from pi0 (``init_from``) or the model
    is pi0-sized (``model_size="full"``: the ``<task>_paper`` recipes, the only size a real pi0 checkpoint fits),
    since pi0 was trained with noise on all its padded action channels; off for the small and tiny models trained
    from scratch. ``--model-overrides noise_on_padding=...`` overrides it."""
    return cfg.init_from is not None or cfg.model_size == "full"


def model_config_kwargs(cfg: TrainConfig, platform: str | None = None,
                        saved_model_config: dict[str, Any] | None = None) -> dict[str, Any]:
    """The keyword arguments passed to ``get_model_config(cfg.model_config_name, **kwargs)`` (the architecture
    fields of ``model_overrides``; the ``ImplConfig`` fields among them are :func:`impl_config_kwargs`).

    ``saved_model_config``: the stored ``model_config`` of the run being resumed; its ``noise_on_padding`` (False
    where it predates the field) is kept, since ``init_from``, which the default follows, is read only at step 0."""
    from favla.models import impl

    noise = (default_noise_on_padding(cfg) if saved_model_config is None
             else bool(saved_model_config.get("noise_on_padding", False)))
    lora = ({"freeze_vision": True} if cfg.freeze_vision else True) if cfg.use_lora() else None
    kwargs: dict[str, Any] = {"dtype": cfg.resolved_dtype(platform), "lora": lora, "noise_on_padding": noise}
    kwargs.update(impl.split_fields(parse_overrides(cfg.model_overrides))[0])
    return kwargs


def impl_config_kwargs(cfg: TrainConfig) -> dict[str, Any]:
    """The ``ImplConfig`` fields of ``model_overrides`` (``remat=False``, ``train_attention=xla``, ...)."""
    from favla.models import impl

    return impl.split_fields(parse_overrides(cfg.model_overrides))[1]


def build_model_config(cfg: TrainConfig, platform: str | None = None,
                       saved_model_config: dict[str, Any] | None = None):
    """``(ModelConfig, its kwargs)`` for ``cfg``; the kwargs are what a checkpoint stores to rebuild it."""
    return build_configs(cfg, platform, saved_model_config)[::2]


def build_configs(cfg: TrainConfig, platform: str | None = None, saved_model_config: dict[str, Any] | None = None):
    """``(ModelConfig, ImplConfig, the ModelConfig's kwargs)`` for ``cfg`` (``saved_model_config``: see
    :func:`model_config_kwargs`)."""
    from favla.models import config as mcfg

    kwargs, impl_kw = model_config_kwargs(cfg, platform, saved_model_config), impl_config_kwargs(cfg)
    try:
        model_cfg, impl_cfg = mcfg.get_configs(cfg.model_config_name, **kwargs, **impl_kw)
    except (TypeError, ValueError) as e:
        raise ConfigError(f"model config {cfg.model_config_name} with {dict(kwargs, **impl_kw)}: {e}") from e
    return model_cfg, impl_cfg, kwargs


def drop_force(rng: jax.Array, batch: Any, p: float) -> Any:
    """``batch`` with each sample's force inputs zeroed with probability ``p`` (``TrainConfig.force_dropout``).

    One draw per sample covers both windows (``force_history`` of the prefix, ``force_latest`` of the expert) of
    ``obs`` and, for a delayed-prefix batch, of ``expert_obs``: the dropped sample sees no force anywhere. Zero is
    the normalized mean reading. Labels (variance, future force) stay as they are."""
    keep = jax.random.uniform(rng, (batch.obs.state.shape[0],)) >= p  # [b]

    def mask(obs):
        if obs is None:
            return None
        k = keep[:, None, None]
        return obs.replace(force_history=jnp.where(k, obs.force_history, 0).astype(obs.force_history.dtype),
                           force_latest=jnp.where(k, obs.force_latest, 0).astype(obs.force_latest.dtype))

    return batch.replace(obs=mask(batch.obs), expert_obs=mask(batch.expert_obs))


def make_loss_fn(model_cfg: Any, augment: Callable | None = None, impl: Any = None, force_dropout: float = 0.0):
    """``loss_fn(params, rng, batch, axis_name=None) -> (loss, metrics)`` over ``favla.models.model.compute_loss``.

    ``augment(rng, batch) -> batch`` (jitted image augmentation) runs inside the step when given; ``impl``: the
    ``ImplConfig`` the loss runs with (default ``ImplConfig()``). ``axis_name``: the batch is split over these
    mesh axes of a ``shard_map`` and the loss is this device's share (``compute_loss``; the ordered step).
    ``force_dropout``: :func:`drop_force`'s probability, drawn inside the step (0 = off, the step unchanged).
    """
    from favla.models import model as fmodel
    from favla.models.impl import ImplConfig

    impl = ImplConfig() if impl is None else impl

    def loss_fn(params, rng, batch, axis_name=None):
        if augment is not None:
            aug_rng, rng = jax.random.split(rng)
            batch = augment(aug_rng, batch)
        if force_dropout > 0:
            drop_rng, rng = jax.random.split(rng)
            batch = drop_force(drop_rng, batch, force_dropout)
        loss, metrics = fmodel.compute_loss(params, model_cfg, rng, batch, train=True, impl=impl,
                                            axis_name=axis_name)
        return loss, metrics

    return loss_fn


def _prepare_checkpoint_dir(cfg: TrainConfig) -> tuple[pathlib.Path, bool]:
    """Returns (dir, resuming). Refuses to silently mix a new run into an existing checkpoint dir. Every process
    reads the directory; process 0 alone deletes (``overwrite``) and creates it."""
    path = cfg.resolved_checkpoint_dir
    steps = ckpt.checkpoint_steps(path)
    distributed.barrier("checkpoint_dir_read")
    if cfg.overwrite and path.exists():
        if distributed.is_main():
            shutil.rmtree(path)
        steps = []
    if cfg.resume and not steps and not cfg.overwrite:
        raise ConfigError(
            f"resume: checkpoint_dir {path} holds no checkpoint to resume from (mistyped --checkpoint-dir?); "
            "drop --resume to start a new run there"
        )
    if steps and not cfg.resume:
        raise ConfigError(
            f"checkpoint_dir: {path} already holds checkpoints (steps {steps}); pass --resume to continue that "
            "run or --overwrite to start over"
        )
    if distributed.is_main():
        path.mkdir(parents=True, exist_ok=True)
    distributed.barrier("checkpoint_dir_ready")
    return path, bool(steps) and cfg.resume


# What a run's trajectory depends on: resuming with any of these changed would not continue the same run (paths,
# logging, save cadence, loader threads, sharding, ordered_reduction (noted) and num_train_steps may change;
# init_from is read only at step 0).
RESUME_FIXED = ("task", "variant", "model_size", "model_overrides", "dtype", "frozen_in_compute_dtype", "lora",
                "freeze_vision", "augment", "label_window", "label_weights", "label_alpha", "label_sigma",
                "tokenizer_path", "batch_size", "peak_lr", "end_lr", "warmup_steps", "b1", "b2", "weight_decay",
                "clip_grad_norm", "ema_decay", "seed", "prefix_delay", "prefix_delay_p0", "force_dropout", "keys")


def check_resume_config(cfg: TrainConfig, stored: dict[str, Any], ckpt_dir: pathlib.Path) -> list[str]:
    """Raise ``ConfigError`` naming every ``RESUME_FIXED`` field that differs from the checkpoint's saved config;
    returns notes on allowed changes that still alter the run. The cosine decay's length may change only with
    ``num_train_steps`` while ``decay_steps`` stays unset (a longer run stretches it: noted); ``--decay-steps`` set
    to the saved run's decay length keeps the old schedule for a longer run."""
    saved = TrainConfig.from_dict(stored["train_config"])
    diffs = [f"{k}: saved {getattr(saved, k)!r}, now {getattr(cfg, k)!r}" for k in RESUME_FIXED
             if getattr(saved, k) != getattr(cfg, k)]
    stretched = saved.decay_steps is None and cfg.decay_steps is None
    if not stretched and saved.resolved_decay_steps != cfg.resolved_decay_steps:
        diffs.append(f"decay length: saved {saved.resolved_decay_steps}, now {cfg.resolved_decay_steps} "
                     f"(--decay-steps {saved.resolved_decay_steps} keeps the saved schedule)")
    if diffs:
        raise ConfigError(f"resume: {ckpt_dir} was trained with other settings ({'; '.join(diffs)}); resume with "
                          "the saved values, or start a new run (--overwrite or another --checkpoint-dir)")
    notes = []
    if stretched and saved.num_train_steps != cfg.num_train_steps:
        notes.append(f"num_train_steps {saved.num_train_steps} -> {cfg.num_train_steps}: the cosine decay now ends "
                     f"at step {cfg.num_train_steps} (--decay-steps {saved.num_train_steps} keeps the saved schedule)")
    if saved.ordered_reduction != cfg.ordered_reduction:
        notes.append(f"ordered_reduction {saved.ordered_reduction} -> {cfg.ordered_reduction}: the steps from here sum "
                     "over the devices in another order and draw other noise (the same recipe, not the same "
                     "trajectory)")
    return notes


class Trainer:
    """Holds everything built for one run; ``run()`` trains. Built by ``train(cfg)``."""

    def __init__(self, cfg: TrainConfig, *, mesh: jax.sharding.Mesh | None = None, data: Any | None = None,
                 min_fsdp_size: int = 4096):
        from favla.models import model as fmodel
        from favla.training import data as tdata

        self.cfg = cfg
        self.mesh = mesh if mesh is not None else shard.make_mesh(cfg.fsdp_devices)
        n_dev = self.mesh.devices.size
        if cfg.batch_size % n_dev:
            raise ConfigError(f"batch_size: must be divisible by the number of devices ({n_dev}), got {cfg.batch_size}")
        # this process's rows of every global batch (all of them on one process)
        self.rows = shard.process_rows(self.mesh, cfg.batch_size)
        resuming = cfg.resume and not cfg.overwrite and bool(ckpt.checkpoint_steps(cfg.resolved_checkpoint_dir))
        self.model_cfg, self.impl_cfg, self.model_kwargs = build_configs(
            cfg, saved_model_config=_saved_model_config(cfg.resolved_checkpoint_dir) if resuming else None)
        # The pi0 checkpoint only matters at step 0: a resumed run may no longer have it.
        check_init = cfg.init_from is not None and not resuming
        if check_init:
            from favla.training import pi0_import

            pi0_import.params_dir(cfg.init_from)  # a missing path fails now, before the data and the model
        # Data first: a missing dataset should fail before any compile.
        self.data = data if data is not None else tdata.make_train_data(
            cfg, self.model_cfg, rows=self.rows,
            put_fn=lambda b: shard.shard_batch(b, self.mesh, global_batch_size=cfg.batch_size),
        )
        self.tx = optim.make_optimizer(cfg)
        self.schedule = optim.make_schedule(cfg)
        self._lr_table: np.ndarray | None = None

        root = jax.random.PRNGKey(cfg.seed)
        self.params_rng = jax.random.fold_in(root, 0)
        self.train_rng = jax.random.fold_in(root, 1)

        abstract_params = jax.eval_shape(self._init_params, self.params_rng)
        if check_init:  # names and shapes from the checkpoint's metadata, before any parameter is allocated
            pi0_import.check_pi0_checkpoint(cfg.init_from, abstract_params)
        self.trainable = tstate.mask_to_tuple(abstract_params, fmodel.trainable_mask(abstract_params, self.model_cfg))
        use_ema = cfg.ema_decay is not None
        self.abstract_state = jax.eval_shape(
            lambda p, r: tstate.init_train_state(p, self.trainable, self.tx, r, use_ema), abstract_params,
            self.train_rng,
        )
        self.state_sh = shard.state_shardings(self.abstract_state, self.mesh, min_fsdp_size)
        self.params_sh = self.state_sh.params
        self.loss_fn = make_loss_fn(self.model_cfg, self.data.augment_fn if cfg.augment else None, self.impl_cfg,
                                    cfg.force_dropout)
        self._step_fn = tstate.make_train_step(self.loss_fn, self.tx, cfg.ema_decay,
                                               ordered_mesh=self.mesh if cfg.ordered_reduction else None)
        self._jit_step = None

    # ------------------------------------------------------------------ state
    def _init_params(self, rng: jax.Array) -> Any:
        """Fresh parameters in the dtypes the train state stores (``frozen_in_compute_dtype``)."""
        from favla.models import model as fmodel

        params = fmodel.init_params(self.model_cfg, rng)
        return fmodel.cast_frozen_weights(params, self.model_cfg) if self.cfg.frozen_in_compute_dtype else params

    def init_state(self) -> tstate.TrainState:
        if jax.default_backend() == "cpu":
            # Eager init draws from NumPy (favla.models.init): on a CPU host that avoids a ~100 s XLA compile of the
            # whole initializer; on accelerators the jitted init builds the params in place, already sharded.
            params = self._init_params(self.params_rng)
        else:
            params = jax.jit(self._init_params, out_shardings=self.params_sh)(self.params_rng)
        if self.cfg.init_from is not None:
            from favla.training import pi0_import

            # the fresh values of the weights pi0 replaces are freed first; the checkpoint is then read and placed
            # one array at a time (two statements: the old tree must lose its last reference)
            params = pi0_import.without_pi0_leaves(params)
            params = pi0_import.load_pi0_params(self.cfg.init_from, params, self.model_cfg, shardings=self.params_sh)
        else:
            params = jax.device_put(params, self.params_sh)
        use_ema = self.cfg.ema_decay is not None
        return jax.jit(
            lambda p, r: tstate.init_train_state(p, self.trainable, self.tx, r, use_ema),
            out_shardings=self.state_sh,
            donate_argnums=0,
        )(params, self.train_rng)

    def abstract_state_with_shardings(self) -> tstate.TrainState:
        """The train state as ShapeDtypeStructs carrying this run's shardings (restore target, AOT lowering)."""
        return jax.tree.map(
            lambda x, s: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=s), self.abstract_state, self.state_sh
        )

    def restore_state(self, mngr, step: int | None = None) -> tstate.TrainState:
        return ckpt.restore_train_state(mngr, self.abstract_state_with_shardings(), step)

    def restore_verified(self, mngr, log: Callable[[str], None] = print) -> tstate.TrainState:
        """The newest step of ``mngr`` that verifies (checksums), continues this run (``check_resume_config``) and
        restores. A step that fails verification or restore is moved aside to ``<step>.corrupt`` (kept, never
        deleted) with a line saying so, and the next older step is tried; none left is a ``CheckpointError``."""
        ckpt_dir = pathlib.Path(mngr.directory)
        resolved = dataclasses.replace(self.cfg, dtype=self.model_kwargs["dtype"])  # the saved dtype is resolved
        tried = []
        for step in sorted(mngr.all_steps(), reverse=True):
            # process 0 hashes the files and tells the others; every process restores (orbax, coordinated)
            err = distributed.agree("verify", lambda: _verify_message(ckpt_dir / str(step)))
            if err is None:
                for note in check_resume_config(resolved, ckpt.read_config(ckpt_dir, step)[1], ckpt_dir):
                    log(f"resume: {note}")
                try:
                    state = ckpt.restore_train_state(mngr, self.abstract_state_with_shardings(), step, verify=False)
                except ckpt.CheckpointError as e:
                    err, state = str(e), None
                if distributed.all_true(err is None):
                    return state
                err = err or "the restore failed on another process"
            if distributed.is_main():
                aside = _move_aside(ckpt_dir / str(step))
                log(f"resume: step {step} does not verify ({err}); moved it to {aside.name}, trying an older step")
            distributed.barrier("moved_aside")
            tried.append(step)
            mngr.reload()
        raise ckpt.CheckpointError(f"resume: no step of {ckpt_dir} verifies (tried {tried}, moved aside as "
                                   f"<step>.corrupt); start over with --overwrite")

    # ------------------------------------------------------------------ step
    def lr_at(self, step: int) -> float:
        """The learning rate of step ``step``, read from a host table of the whole run's schedule.

        Evaluating the (jnp) schedule per step would queue a tiny program behind the running train step and block
        on it, so the next step could only be dispatched after the previous one finished. The table is computed once,
        on the CPU backend, with the same schedule function."""
        if self._lr_table is None:
            with jax.default_device(jax.local_devices(backend="cpu")[0]):
                steps = np.arange(self.cfg.num_train_steps, dtype=np.int32)
                self._lr_table = np.asarray(jax.jit(jax.vmap(self.schedule))(steps), np.float32)
        if 0 <= step < len(self._lr_table):
            return float(self._lr_table[step])
        return float(self.schedule(step))

    def step(self, state: tstate.TrainState, batch: Any, step: int) -> tuple[tstate.TrainState, dict[str, jax.Array]]:
        """One optimizer step (number ``step`` = ``state.step``) on a batch (sharded onto the mesh here)."""
        batch, lr = self._step_args(batch, step)
        if self._jit_step is None:
            batch_sh = jax.tree.map(lambda x: x.sharding, batch)
            rep = shard.replicated(self.mesh)
            self._jit_step = jax.jit(
                self._step_fn,
                in_shardings=(self.state_sh, batch_sh, rep),
                out_shardings=(self.state_sh, rep),
                donate_argnums=0,
            )
        return self._jit_step(state, batch, lr)

    def _step_args(self, batch: Any, step: int) -> tuple[Any, np.ndarray]:
        """The jitted step's batch (sharded onto the mesh) and learning rate for optimizer step ``step``."""
        return shard.shard_batch(batch, self.mesh), np.float32(self.lr_at(step))

    def compiled_step_text(self, state: tstate.TrainState, batch: Any, step: int) -> str:
        """The optimized HLO of :meth:`step` for these arguments (a profile reads kernel names against it); lowering
        does not consume the donated ``state``, and the compile is a persistent-cache hit after a first step."""
        if self._jit_step is None:
            raise RuntimeError("compiled_step_text: call step() once first (it builds the jitted step)")
        return self._jit_step.lower(state, *self._step_args(batch, step)).compile().as_text()

    def config_json(self) -> dict[str, Any]:
        from favla.bench import host_info

        # the launch fields (coordinator, process count) are not part of the run: a checkpoint resumes on any layout
        resolved = dataclasses.replace(self.cfg.without_launch(), dtype=self.model_kwargs["dtype"])
        return {
            "train_config": resolved.to_dict(),
            "model_config_name": self.cfg.model_config_name,
            "model_config_kwargs": self.model_kwargs,
            "model_config": dataclasses.asdict(self.model_cfg),
            # the machine that wrote this step: the same recipe on another CPU gives other weights (host_info)
            "trained_on": host_info(),
            "processes": distributed.process_count(),
        }

    # ------------------------------------------------------------------ loop
    def run(self, *, stop_after: int | None = None) -> TrainResult:
        """Train to ``num_train_steps`` (or stop after ``stop_after`` completed steps without a final save: tests use
        this to simulate a crash)."""
        from favla.training.logger import RunLogger

        cfg = self.cfg
        ckpt_dir, resuming = _prepare_checkpoint_dir(cfg)
        mngr = ckpt.make_manager(ckpt_dir, max_to_keep=cfg.max_to_keep)
        state = self.restore_verified(mngr, log=distributed.main_print) if resuming else self.init_state()
        start = int(jax.device_get(state.step))
        if distributed.is_main():
            ckpt.dump_json(ckpt_dir / "train_config.json", self.config_json())
        history: list[dict[str, float]] = []
        pending: list[dict[str, jax.Array]] = []
        norm_json = self.data.norm_stats_json
        extra = {"model": dataclasses.asdict(self.model_cfg), "num_params": _count(state.params),
                 "num_trainable": _count(tstate.split_leaves(state.params, state.trainable)[0]),
                 "devices": [str(d) for d in self.mesh.devices.flat]}
        batches: Iterator = self.data.iterator(start)
        for line in startup_lines(cfg, self.model_cfg, extra["num_params"], extra["num_trainable"], self.mesh,
                                  ckpt_dir, start):
            distributed.main_print(line, flush=True)
        eta = _EtaClock(start, cfg.num_train_steps)
        with RunLogger(cfg, start_step=start, resuming=resuming, extra_config=extra,
                       enabled=distributed.is_main()) as log:
            t_last = time.perf_counter()
            steps_since = 0
            try:
                for step in range(start, cfg.num_train_steps):
                    if stop_after is not None and step >= stop_after:
                        break
                    state, metrics = self.step(state, next(batches), step)
                    pending.append(metrics)
                    steps_since += 1
                    done = step + 1
                    if (msg := eta.tick(done, metrics)) is not None:
                        log.write(msg)
                    log.advance()
                    if done % cfg.log_interval == 0 or done == cfg.num_train_steps:
                        host = jax.device_get(pending)
                        history.extend({k: float(v) for k, v in m.items()} for m in host)
                        now = time.perf_counter()
                        avg = {k: float(np.mean([m[k] for m in host])) for k in host[0]}
                        avg["steps_per_sec"] = steps_since / max(now - t_last, 1e-9)
                        avg["samples_per_sec"] = avg["steps_per_sec"] * cfg.batch_size
                        log.log(done, avg)
                        pending, steps_since, t_last = [], 0, now
                    if done % cfg.save_interval == 0 or done == cfg.num_train_steps:
                        ckpt.save_checkpoint(mngr, state, norm_stats_json=norm_json, config_json=self.config_json(),
                                             tokenizer_file=sentencepiece_path(cfg.tokenizer_path))
            finally:
                close = getattr(batches, "close", None)
                if close is not None:
                    close()
        if pending:
            history.extend({k: float(v) for k, v in m.items()} for m in jax.device_get(pending))
        mngr.close()
        return TrainResult(state=state, history=history, checkpoint_dir=ckpt_dir, start_step=start,
                           model_cfg=self.model_cfg)


GPU_SIZES = ("small", "full")
"""Model sizes that train at a usable speed only on an accelerator (the small model: 25 s per step at batch 8 on a
2-core CPU, experiments/results/bench_train_cpu.md)."""


def startup_warnings(cfg: TrainConfig, platform: str | None = None) -> list[str]:
    """What is probably not what the user meant: a GPU-sized preset on a CPU, a warmup longer than the run."""
    platform = jax.default_backend() if platform is None else platform
    out = []
    if platform == "cpu" and cfg.model_size in GPU_SIZES:
        out.append(f"warning: the {cfg.model_size} model on a CPU trains slowly (the small one at 25 s per step at "
                   f"batch 8 on 2 cores): for a CPU run pass --model-size tiny (e.g. --config {cfg.name} --model-size tiny), or "
                   "use --config demo")
    if cfg.warmup_steps >= cfg.num_train_steps:
        out.append(f"warning: warmup_steps={cfg.warmup_steps} >= num_train_steps={cfg.num_train_steps}: the learning "
                   "rate never reaches peak_lr and the cosine decay never starts (pass --warmup-steps)")
    return out


def startup_lines(cfg: TrainConfig, model_cfg: Any, num_params: int, num_trainable: int, mesh: Any,
                  ckpt_dir: pathlib.Path, start: int) -> list[str]:
    """The banner a run prints before its first step, then :func:`startup_warnings`."""
    dev = mesh.devices.flat[0]
    kind = getattr(dev, "device_kind", "") or dev.platform
    devices = f"{mesh.devices.size} x {dev.platform} ({kind})"
    if (n_proc := len({d.process_index for d in mesh.devices.flat})) > 1:
        devices += f" in {n_proc} processes"
    lora = "" if model_cfg.lora is None else ", LoRA" + (", SigLIP frozen" if model_cfg.lora.freeze_vision else "")
    steps = f"{cfg.num_train_steps}" + (f" (resuming at {start})" if start else "")
    lines = [f"train {cfg.name}: {model_cfg.name} ({model_cfg.dtype}{lora}), {num_params / 1e6:.2f} M parameters "
             f"({num_trainable / 1e6:.2f} M trainable) on {devices}",
             f"  steps {steps}, batch {cfg.batch_size}, warmup {cfg.warmup_steps}, data {cfg.resolved_data_dir}, "
             f"checkpoints {ckpt_dir}"]
    return lines + startup_warnings(cfg, dev.platform)


class _EtaClock:
    """An ETA measured over steps after the compile: the clock starts once the first step has finished (its time is
    mostly compilation) and reports after :attr:`MEASURE` more steps."""

    MEASURE = 5

    def __init__(self, start: int, total: int):
        self.start, self.total, self.t0 = start, total, None

    def tick(self, done: int, metrics: Any) -> str | None:
        if done == self.start + 1 and done < self.total:
            jax.block_until_ready(metrics)
            self.t0 = time.perf_counter()
        elif self.t0 is not None and done == self.start + 1 + self.MEASURE:
            jax.block_until_ready(metrics)
            per_step = (time.perf_counter() - self.t0) / self.MEASURE
            left = (self.total - done) * per_step
            return (f"measured {per_step:.3g} s per step over {self.MEASURE} compiled steps: ETA "
                    f"{_duration(left)} for the remaining {self.total - done} steps")
        return None


def _duration(seconds: float) -> str:
    if seconds < 120:
        return f"{seconds:.0f} s"
    if seconds < 2 * 3600:
        return f"{seconds / 60:.0f} min"
    if seconds < 2 * 86400:
        return f"{seconds / 3600:.1f} h"
    return f"{seconds / 86400:.1f} days"


def _saved_model_config(ckpt_dir: pathlib.Path) -> dict[str, Any] | None:
    """The stored ``model_config`` of the newest step of ``ckpt_dir`` whose config reads ({} where it stores none),
    None when none reads (``Trainer.restore_verified`` then reports the steps)."""
    for step in reversed(ckpt.checkpoint_steps(ckpt_dir)):
        try:
            return ckpt.read_config(ckpt_dir, step)[1].get("model_config") or {}
        except Exception:  # an unreadable step is moved aside by restore_verified, with its reason
            continue
    return None


def _verify_message(step_dir: pathlib.Path) -> str | None:
    """None when ``step_dir``'s checksums verify (or it has none), else the ``CheckpointError`` message."""
    try:
        ckpt.verify_step(step_dir)
    except ckpt.CheckpointError as e:
        return str(e)
    return None


def _move_aside(path: pathlib.Path) -> pathlib.Path:
    """Rename a step directory to ``<step>.corrupt`` (``.corrupt2``, ... when taken): orbax ignores it from then
    on, and nothing is deleted."""
    for i in range(1, 1000):
        aside = path.with_name(f"{path.name}.corrupt{'' if i == 1 else i}")
        if not aside.exists():
            path.rename(aside)
            return aside
    raise ckpt.CheckpointError(f"{path}: cannot move the unverified step aside (too many .corrupt copies)")


def _count(tree: Any) -> int:
    return int(sum(np.prod(x.shape) for x in jax.tree.leaves(tree)))


def train(cfg: TrainConfig, *, stop_after: int | None = None, data: Any | None = None) -> TrainResult:
    """Run training for ``cfg`` (see module docstring). ``data`` may inject a prepared ``TrainData`` (tests). Joins
    the multi-process run that ``cfg`` or the environment describes first (``distributed.initialize``)."""
    distributed.initialize(cfg)
    return Trainer(cfg, data=data).run(stop_after=stop_after)


__all__ = ["TrainResult", "Trainer", "build_configs", "build_model_config", "default_noise_on_padding",
           "drop_force", "impl_config_kwargs", "make_loss_fn", "model_config_kwargs", "train"]
