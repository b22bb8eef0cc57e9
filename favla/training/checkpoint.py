"""Orbax checkpoints of training runs, and loading a trained policy for inference.

Checkpoint format (``ckpt_dir`` = ``TrainConfig.checkpoint_dir``)::

    ckpt_dir/<step>/                  one orbax CheckpointManager step (written to a tmp dir, renamed when complete)
        params/                       StandardSave: the INFERENCE parameter tree (EMA weights when EMA is on,
                                      else the current weights), float32, the nested-dict tree of
                                      favla.models.model.init_params
        train_state/                  StandardSave: {"step": int32, "rng": uint32[2], "opt_state": optax state over
                                      the trainable leaves, ["raw_trainable": current trainable leaves, EMA only]}
        norm_stats/metadata           JsonSave: favla.data.normalize.NormStats as its JSON dict
        tokenizer/tokenizer.model     the SentencePiece model training tokenized with (TrainConfig.tokenizer_path;
                                      absent for the byte tokenizer): inference reads this copy, never the path
        config/metadata               JsonSave: {"format_version": 1, "train_config": TrainConfig.to_dict(),
                                      "model_config_name": "<variant>_<size>", "model_config_kwargs": {...},
                                      "model_config": dataclasses.asdict(ModelConfig), "trainable": [bool per leaf],
                                      "ema": bool, "step": int}

        favla_checksums.json          {"algorithm": "sha256", "files": {relative path: hex digest}} of every other file
                                      of the step, written (atomically) once orbax has finalized the step

``load_for_inference(ckpt_dir, step=None) -> (params, model_cfg, norm_stats, train_cfg)`` restores the latest (or
the given) step after checking the checksums of the files it reads: a truncated or bit-flipped file is one
``CheckpointError`` naming it, never a silently wrong tensor (a step written before checksums were stored loads
unverified). Resuming (``favla.training.trainer``) takes the newest step that verifies and restores, and moves the
steps above it aside as ``<step>.corrupt``. ``model_cfg`` is rebuilt with ``favla.models.config.get_model_config(name, **kwargs)`` exactly as
training built it (kwargs include the resolved dtype and LoRA setting) and checked against the stored dict.
Saves are atomic (orbax finalizes a step by renaming its tmp dir), so a run killed mid-save leaves the previous step
as the latest complete checkpoint.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import logging
import pathlib
import warnings
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp
from jaxtyping import PyTree

from favla.training.config import TrainConfig
from favla.training.state import TrainState, merge_leaves, split_leaves

FORMAT_VERSION = 1
ITEMS = ("params", "train_state", "norm_stats", "config")
CHECKSUM_FILE = "favla_checksums.json"
TOKENIZER_FILE = "tokenizer/tokenizer.model"  # in a step dir: the copy of the run's SentencePiece model


class CheckpointError(RuntimeError):
    """A checkpoint directory is missing, empty or inconsistent; the message names the path."""


def make_manager(ckpt_dir: str | pathlib.Path, *, max_to_keep: int | None = 3, read_only: bool = False
                 ) -> ocp.CheckpointManager:
    ckpt_dir = pathlib.Path(ckpt_dir).absolute()
    options = ocp.CheckpointManagerOptions(
        max_to_keep=None if read_only else max_to_keep,
        save_interval_steps=0 if read_only else 1,
        create=not read_only,
        read_only=read_only,
        # Synchronous saves: the train loop is not I/O bound at these model sizes, and a finished save() call
        # means the step is on disk (simpler kill/resume semantics).
        enable_async_checkpointing=False,
        cleanup_tmp_directories=not read_only,
    )
    # orbax warns "Given directory is read only" on every read-only open, which is what evaluation asks for.
    with _absl_quiet() if read_only else contextlib.nullcontext():
        return ocp.CheckpointManager(ckpt_dir, options=options, item_names=ITEMS)


@contextlib.contextmanager
def _absl_quiet():
    logger = logging.getLogger("absl")
    level = logger.level
    logger.setLevel(logging.ERROR)
    try:
        yield
    finally:
        logger.setLevel(level)


def _jsonable(x: Any) -> Any:
    if dataclasses.is_dataclass(x) and not isinstance(x, type):
        return _jsonable(dataclasses.asdict(x))
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, (np.ndarray, np.generic)) or isinstance(x, jax.Array):
        return np.asarray(x).tolist()
    return x


def save_checkpoint(
    mngr: ocp.CheckpointManager,
    state: TrainState,
    *,
    norm_stats_json: dict[str, Any],
    config_json: dict[str, Any],
    tokenizer_file: str | pathlib.Path | None = None,
) -> int:
    """Save ``state`` at ``state.step``; blocks until the step is complete on disk, checksums included. Returns
    the step. ``tokenizer_file``: the SentencePiece model training used, copied to ``<step>/`` :data:`TOKENIZER_FILE`
    (before the checksums, which cover it) so the checkpoint carries its own tokenizer.

    In a multi-process run every process calls this: orbax writes each process's shards in one coordinated save
    (process 0 the metadata and JSON items), then process 0 alone copies the tokenizer and hashes the finalized
    step, and every process returns once it has."""
    step = int(jax.device_get(state.step))
    ts: dict[str, Any] = {"step": state.step, "rng": state.rng, "opt_state": state.opt_state}
    if state.ema is not None:
        ts["raw_trainable"], _ = split_leaves(state.params, state.trainable)
    cfg = dict(config_json, format_version=FORMAT_VERSION, trainable=list(state.trainable),
               ema=state.ema is not None, step=step)
    mngr.save(
        step,
        args=ocp.args.Composite(
            params=ocp.args.StandardSave(state.inference_params()),
            train_state=ocp.args.StandardSave(ts),
            norm_stats=ocp.args.JsonSave(_jsonable(norm_stats_json)),
            config=ocp.args.JsonSave(_jsonable(cfg)),
        ),
        force=True,
    )
    mngr.wait_until_finished()
    from favla.training import distributed

    step_dir = pathlib.Path(mngr.directory) / str(step)
    if distributed.is_main():
        if tokenizer_file is not None:
            import shutil

            (step_dir / TOKENIZER_FILE).parent.mkdir(exist_ok=True)
            shutil.copyfile(tokenizer_file, step_dir / TOKENIZER_FILE)
        write_checksums(step_dir)
    distributed.barrier("checksums_written")
    return step


def _sha256(path: pathlib.Path) -> str:
    with open(path, "rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()


def _step_files(step_dir: pathlib.Path, items: tuple[str, ...] | None = None) -> list[pathlib.Path]:
    """Files of a step directory (all, or only those of ``items`` plus the step's own top-level files)."""
    out = []
    for path in sorted(step_dir.rglob("*")):
        rel = path.relative_to(step_dir)
        if not path.is_file() or rel.name == CHECKSUM_FILE or rel.name.startswith("."):
            continue
        if items is not None and len(rel.parts) > 1 and rel.parts[0] not in items:
            continue
        out.append(path)
    return out


def write_checksums(step_dir: str | pathlib.Path) -> pathlib.Path:
    """Store the SHA-256 of every file of a finalized step in ``<step>/favla_checksums.json`` (atomic)."""
    from favla.io import write_text_atomic

    step_dir = pathlib.Path(step_dir)
    files = {str(p.relative_to(step_dir)): _sha256(p) for p in _step_files(step_dir)}
    return write_text_atomic(step_dir / CHECKSUM_FILE, json.dumps({"algorithm": "sha256", "files": files}, indent=0))


def verify_step(step_dir: str | pathlib.Path, items: tuple[str, ...] | None = None) -> bool:
    """Check the files of ``items`` (default: all) of a step against its stored checksums.

    Returns False for a step without a checksum file (written before they were stored: nothing to verify), True when
    every file matches; raises ``CheckpointError`` naming the first missing, truncated or changed file."""
    step_dir = pathlib.Path(step_dir)
    path = step_dir / CHECKSUM_FILE
    if not path.is_file():
        return False
    try:
        stored = json.loads(path.read_text())["files"]
    except (json.JSONDecodeError, KeyError, TypeError) as e:
        raise CheckpointError(f"{path}: unreadable checksum file ({e}); the step cannot be verified") from None
    for rel, digest in sorted(stored.items()):
        parts = pathlib.PurePath(rel).parts
        if items is not None and len(parts) > 1 and parts[0] not in items:
            continue
        f = step_dir / rel
        if not f.is_file():
            raise CheckpointError(f"{f}: missing (the step's checksums list it); the checkpoint is incomplete")
        if _sha256(f) != digest:
            raise CheckpointError(f"{f}: checksum mismatch (the file changed or was truncated since it was saved, "
                                  f"{f.stat().st_size} bytes now); use another step (--step) or a backup")
    return True


def _restore(mngr: ocp.CheckpointManager, step: int, **args) -> dict[str, Any]:
    """``mngr.restore`` of some items, its failures as one ``CheckpointError`` naming the step and item (orbax
    otherwise logs a traceback per array it could not read, then raises from deep inside tensorstore)."""
    where = f"{mngr.directory}/{step}"
    missing = [k for k in args if not (pathlib.Path(mngr.directory) / str(step) / k).is_dir()]
    if missing:
        raise CheckpointError(f"{where}: item {missing[0]!r} is missing (the checkpoint is incomplete or was "
                              f"edited); use another step (--step)")
    logger = logging.getLogger("absl")
    level = logger.level
    logger.setLevel(logging.CRITICAL)
    try:
        return mngr.restore(step, args=ocp.args.Composite(**args))
    except Exception as e:  # tensorstore / orbax / JSON errors of many types: name the item, keep the first line
        root = e
        while root.__cause__ is not None:  # the innermost error says what is wrong (e.g. a truncated file)
            root = root.__cause__
        first = str(root).strip().splitlines()[0] if str(root).strip() else type(root).__name__
        raise CheckpointError(f"{where}: cannot read {', '.join(args)} ({first[:300]}); the files are truncated "
                              f"or corrupt: use another step (--step)") from None
    finally:
        logger.setLevel(level)


def _abstract(tree: Any) -> Any:
    """ShapeDtypeStructs (with shardings where the leaves have them) as a restore target."""
    return jax.tree.map(
        lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=getattr(x, "sharding", None)), tree
    )


def restore_train_state(mngr: ocp.CheckpointManager, template: TrainState, step: int | None = None, *,
                        verify: bool = True) -> TrainState:
    """Restore a full train state into the structure / shardings of ``template`` (e.g. a freshly built state,
    abstract or concrete). ``step`` None = latest. ``verify`` False skips the checksums (the caller checked them:
    in a multi-process run process 0 hashes the files once for all). Every process of a multi-process run calls
    this; orbax reads each process's shards."""
    step = mngr.latest_step() if step is None else step
    if step is None:
        raise CheckpointError(f"{mngr.directory}: no complete checkpoint to resume from")
    ts_t: dict[str, Any] = {"step": template.step, "rng": template.rng, "opt_state": template.opt_state}
    if template.ema is not None:
        ts_t["raw_trainable"] = split_leaves(template.params, template.trainable)[0]
    if verify:
        verify_step(pathlib.Path(mngr.directory) / str(step))
    stored_cfg = _restore(mngr, step, config=ocp.args.JsonRestore())["config"]
    if bool(stored_cfg.get("ema")) != (template.ema is not None):
        raise CheckpointError(
            f"{mngr.directory}/{step}: checkpoint ema={stored_cfg.get('ema')} but this run has "
            f"ema_decay={'set' if template.ema is not None else 'None'}; resume with the same ema_decay"
        )
    if list(stored_cfg.get("trainable", [])) != list(template.trainable):
        raise CheckpointError(f"{mngr.directory}/{step}: trainable mask differs from this run's (LoRA setting?)")
    out = _restore(mngr, step, params=ocp.args.StandardRestore(_abstract(template.params)),
                   train_state=ocp.args.StandardRestore(_abstract(ts_t)))
    ts = out["train_state"]
    params = out["params"]
    ema = None
    if template.ema is not None:
        # "params" holds the EMA weights in the trainable slots; the raw weights were saved separately.
        ema, _ = split_leaves(params, template.trainable)
        params = merge_leaves(params, template.trainable, ts["raw_trainable"])
    return template.replace(step=ts["step"], rng=ts["rng"], params=params, opt_state=ts["opt_state"], ema=ema)


def read_config(ckpt_dir: str | pathlib.Path, step: int | None = None) -> tuple[int, dict[str, Any]]:
    """(step, stored config JSON) of the latest / given step, without reading any arrays."""
    mngr = _open_read_only(ckpt_dir)
    step = _pick_step(mngr, ckpt_dir, step)
    return step, _restore(mngr, step, config=ocp.args.JsonRestore())["config"]


def _open_read_only(ckpt_dir: str | pathlib.Path) -> ocp.CheckpointManager:
    path = pathlib.Path(ckpt_dir)
    if not path.is_dir():
        raise CheckpointError(f"{path}: checkpoint directory does not exist")
    return make_manager(path, max_to_keep=None, read_only=True)


def _pick_step(mngr: ocp.CheckpointManager, ckpt_dir: Any, step: int | None) -> int:
    steps = mngr.all_steps()
    if not steps:
        raise CheckpointError(f"{ckpt_dir}: no complete checkpoint steps found")
    if step is None:
        return max(steps)
    if step not in steps:
        raise CheckpointError(f"{ckpt_dir}: step {step} not found; available steps {sorted(steps)}")
    return step


def model_config_from_json(cfg_json: dict[str, Any]):
    """Rebuild the ModelConfig exactly as training built it (name + kwargs), checked against the stored dict.

    A checkpoint written while ``ModelConfig`` still held the implementation fields (``remat``,
    ``vision_attention``, the kernel switches: ``favla.models.impl.ImplConfig`` now) stores them in both dicts; they
    are dropped here, since they change no parameter and no output."""
    from favla.models import config as mcfg
    from favla.models import impl

    kwargs = impl.split_fields(_tuplify(cfg_json.get("model_config_kwargs", {})))[0]
    model_cfg = mcfg.get_model_config(cfg_json["model_config_name"], **kwargs)
    stored = cfg_json.get("model_config")
    stored = None if stored is None else impl.split_fields(stored)[0]
    if stored is not None and _jsonable(model_cfg) != stored:
        rebuilt = _jsonable(model_cfg)
        diff = sorted(k for k in stored if not _stored_agrees(rebuilt.get(k), stored[k]))
        new = sorted(_new_keys(rebuilt, stored))
        # Fields added since training only take their defaults; say so, and warn only where a stored field now
        # rebuilds to another value.
        if diff:
            warnings.warn(f"model config rebuilt from the checkpoint differs from the stored one in fields {diff} "
                          f"(model defaults changed since training?){f'; new fields at defaults: {new}' if new else ''}",
                          stacklevel=2)
    return model_cfg


def _stored_agrees(rebuilt: Any, stored: Any) -> bool:
    """Whether a rebuilt config value equals the stored one, except for sub-config fields the stored one lacks
    (added since training, e.g. ``lora.freeze_vision``)."""
    if isinstance(rebuilt, dict) and isinstance(stored, dict):
        return all(k in rebuilt and _stored_agrees(rebuilt[k], v) for k, v in stored.items())
    return rebuilt == stored


def _new_keys(rebuilt: dict[str, Any], stored: dict[str, Any], prefix: str = "") -> list[str]:
    """Fields (``a.b`` inside sub-configs) of ``rebuilt`` that ``stored`` lacks."""
    out = []
    for k, v in rebuilt.items():
        if k not in stored:
            out.append(prefix + k)
        elif isinstance(v, dict) and isinstance(stored[k], dict):
            out += _new_keys(v, stored[k], f"{prefix}{k}.")
    return out


def _tuplify(x: Any) -> Any:
    if isinstance(x, list):
        return tuple(_tuplify(v) for v in x)
    if isinstance(x, dict):
        return {k: _tuplify(v) for k, v in x.items()}
    return x


def norm_stats_from_json(d: dict[str, Any]):
    """favla.data.normalize.NormStats from its stored JSON dict."""
    from favla.training import data as tdata

    return tdata.norm_stats_from_dict(d)


def load_for_inference(ckpt_dir: str | pathlib.Path, step: int | None = None
                       ) -> tuple[PyTree, Any, Any, TrainConfig]:
    """Load a trained policy: ``(params, model_cfg, norm_stats, train_cfg)``.

    ``params``: the inference weights (EMA when training used EMA) as a nested dict of jax arrays (float32) on the
    default device, ready for ``favla.models.model.sample_actions(params, model_cfg, ...)``. ``model_cfg``: the
    ``favla.models.config.ModelConfig`` used in training (compute dtype as trained; use ``dataclasses.replace`` to
    change it). ``norm_stats``: ``favla.data.normalize.NormStats`` the data were normalized with. ``train_cfg``: the
    ``TrainConfig``. ``step`` None = latest complete step. Raises ``CheckpointError`` naming the path on problems.
    """
    mngr = _open_read_only(ckpt_dir)
    step = _pick_step(mngr, ckpt_dir, step)
    verify_step(pathlib.Path(mngr.directory) / str(step), items=("params", "config", "norm_stats"))
    meta = _restore(mngr, step, config=ocp.args.JsonRestore(), norm_stats=ocp.args.JsonRestore())
    cfg_json = meta["config"]
    if cfg_json.get("format_version") != FORMAT_VERSION:
        raise CheckpointError(f"{ckpt_dir}/{step}: unsupported checkpoint format {cfg_json.get('format_version')}")
    train_cfg = TrainConfig.from_dict(cfg_json["train_config"])
    model_cfg = model_config_from_json(cfg_json)
    # Restore onto one device with the structure the model builds (no sharding info needed from the writer).
    from favla.models import model as fmodel

    abstract = jax.eval_shape(lambda: fmodel.init_params(model_cfg, jax.random.PRNGKey(0)))
    dev = jax.sharding.SingleDeviceSharding(jax.devices()[0])
    target = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=dev), abstract)
    params = _restore(mngr, step, params=ocp.args.StandardRestore(target))["params"]
    try:
        norm_stats = norm_stats_from_json(meta["norm_stats"])
    except (KeyError, TypeError, ValueError) as e:
        raise CheckpointError(f"{ckpt_dir}/{step}: invalid norm stats ({e})") from None
    return params, model_cfg, norm_stats, train_cfg


def export_for_inference(ckpt_dir: str | pathlib.Path, out_dir: str | pathlib.Path, step: int | None = None
                         ) -> pathlib.Path:
    """Copy one step of ``ckpt_dir`` without its optimizer state (``train_state``) into ``out_dir``: a smaller
    checkpoint that ``load_for_inference`` (and every policy loader) reads but training cannot resume. The copy gets
    fresh checksums. Refuses an existing ``out_dir``."""
    import shutil

    out = pathlib.Path(out_dir)
    if out.exists():
        raise CheckpointError(f"{out}: already exists; remove it or pick another output dir")
    mngr = _open_read_only(ckpt_dir)
    step = _pick_step(mngr, ckpt_dir, step)
    src = pathlib.Path(mngr.directory)
    verify_step(src / str(step), items=("params", "config", "norm_stats"))
    tmp = out.with_name(out.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    shutil.copytree(src / str(step), tmp / str(step), ignore=shutil.ignore_patterns("train_state", CHECKSUM_FILE))
    for f in src.iterdir():
        if f.is_file():
            shutil.copy2(f, tmp / f.name)
    write_checksums(tmp / str(step))
    tmp.rename(out)
    return out


def checkpoint_steps(ckpt_dir: str | pathlib.Path) -> list[int]:
    """Complete checkpoint steps in ``ckpt_dir`` (sorted); [] when there are none."""
    path = pathlib.Path(ckpt_dir)
    if not path.is_dir():
        return []
    return sorted(make_manager(path, max_to_keep=None, read_only=True).all_steps())


def dump_json(path: pathlib.Path, obj: Any) -> None:
    """Atomic JSON write (tmp + rename)."""
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(_jsonable(obj), indent=2, sort_keys=True))
    tmp.replace(path)
