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

from favla.training.config import ConfigError, TrainConfig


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


def batch_bytes(batch_size: int, model_cfg: Any) -> int:
    """Host bytes of one training batch (float32 images of every camera at the model's size dominate; state, force
    windows, prompt and action chunks are added), for the memory check before any batch is built."""
    img = len(model_cfg.camera_names) * model_cfg.image_size ** 2 * 3 * 4
    lowdim = 4 * (model_cfg.state_dim + 6 * (model_cfg.force_history_len + model_cfg.force_latest_len)
                  + model_cfg.action_horizon * (model_cfg.action_dim + 6 + 1) + 2 * model_cfg.max_token_len + 1)
    return int(batch_size) * (img + lowdim)


def available_memory_bytes() -> int | None:
    """``MemAvailable`` of /proc/meminfo (None where the platform has none)."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return None


def check_batch_memory(cfg: TrainConfig, model_cfg: Any, in_flight: int, rows: int | None = None) -> None:
    """Raise ``ConfigError`` when ``in_flight`` batches of ``rows`` samples (default ``batch_size``; a process of a
    multi-process run holds only its share) need more host memory than is available: the loader would otherwise
    be OOM-killed without a word."""
    rows = cfg.batch_size if rows is None else rows
    need = batch_bytes(rows, model_cfg) * in_flight
    have = available_memory_bytes()
    if have is not None and need > 0.8 * have:
        share = "" if rows == cfg.batch_size else f" (this process's share of {cfg.batch_size})"
        raise ConfigError(f"batch_size: {rows} samples{share} need ~{need / 2**30:.1f} GiB of host memory "
                          f"({in_flight} batches in flight at {batch_bytes(rows, model_cfg) / 2**30:.2f} GiB "
                          f"each), more than the {have / 2**30:.1f} GiB available; lower --batch-size")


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


def model_reads_force(model_cfg: Any) -> bool:
    """Whether a model config has any input or target that comes from F/T data (every variant but pi0)."""
    return any(bool(getattr(model_cfg, f, False)) for f in (
        "use_prefix_force", "use_force_adapter", "use_variance_head", "use_ta_force_token", "predict_future_force",
        "use_forcevla"))


def make_label_config(cfg: TrainConfig, model_cfg: Any):
    from favla.data import labels as labels_lib

    return labels_lib.LabelConfig(**label_kwargs(cfg, model_cfg))


def check_tokenizer(cfg: TrainConfig, model_cfg: Any):
    """The instruction tokenizer of ``cfg`` (``tokenizer_path``), checked against the model's token embedding
    (``model_cfg.vocab_size`` rows); a mismatch is one ``ConfigError`` line naming ``--tokenizer-path`` and the fix.

    - A SentencePiece file must exist, load, and have exactly ``vocab_size`` pieces (PaliGemma's 257152 for the full
      model): ids of another vocabulary index the wrong rows of the embedding.
    - None (the default) is the byte tokenizer, whose 259 ids are the small and tiny models' whole embedding. The
      full model's embedding is PaliGemma's (``<task>_paper``): it needs the SentencePiece model pi0 was trained
      with, or ``"byte"`` to train it from scratch with byte ids on purpose (``favla.bench.train``), never with
      ``init_from`` (pi0's embedding rows would be read by byte ids)."""
    from favla.data.tokenizer import BYTE, ByteTokenizer, make_tokenizer, sentencepiece_path

    rows, model = int(model_cfg.vocab_size), str(model_cfg.name)
    sp = sentencepiece_path(cfg.tokenizer_path)
    fix = (f"pass the SentencePiece model of a {rows}-token vocabulary with --tokenizer-path FILE (pi0 / PaliGemma: "
           "paligemma_tokenizer.model, which openpi downloads from big_vision)")
    if sp is None:
        if rows == ByteTokenizer.vocab_size:
            return ByteTokenizer()
        if cfg.tokenizer_path == BYTE and cfg.init_from is None:
            return ByteTokenizer()
        what = ("--tokenizer-path byte with --init-from: pi0's embedding rows would be read by byte ids"
                if cfg.tokenizer_path == BYTE else
                f"--tokenizer-path is not set: the byte tokenizer's {ByteTokenizer.vocab_size} ids would index "
                f"{model}'s {rows}-row (PaliGemma) embedding")
        extra = "" if cfg.init_from is not None else " (or --tokenizer-path byte to train it from scratch with byte ids)"
        raise ConfigError(f"tokenizer_path: {what}; {fix}{extra}")
    try:
        tok = make_tokenizer(sp)
    except FileNotFoundError:
        raise ConfigError(f"tokenizer_path: --tokenizer-path {sp} does not exist; {fix}") from None
    except (RuntimeError, OSError) as e:
        raise ConfigError(f"tokenizer_path: --tokenizer-path {sp} is not a SentencePiece model "
                          f"({str(e).splitlines()[0] if str(e) else type(e).__name__}); {fix}") from None
    if tok.vocab_size != rows:
        raise ConfigError(f"tokenizer_path: --tokenizer-path {sp} has {tok.vocab_size} pieces, but {model}'s token "
                          f"embedding has {rows} rows; {fix}")
    return tok


def make_train_data(cfg: TrainConfig, model_cfg: Any, *, put_fn: Callable[[Any], Any] | None = None,
                    rows: tuple[int, int] | None = None) -> TrainData:
    """Build the training data for ``cfg`` (see module docstring).

    The columns are read through ``cfg.keys``. Normalization statistics are read from (or computed once into) the
    dataset's cache folder (``LeRobotDataset.derived_dir``, outside the dataset: nothing in ``data_dir`` is ever
    written) by ``favla.data.normalize``; labels likewise by ``favla.data.labels`` (keyed by the label settings).
    A variant that reads force refuses a dataset without F/T data. ``put_fn`` runs in the loader's background
    threads (device transfer / sharding). ``rows``: the rows of every global batch this process loads (its share
    in a multi-process run, ``favla.training.sharding.process_rows``; None = all); there process 0 verifies the
    dataset and writes its stats and labels first, and the others read them after it.
    """
    from favla.data import labels as labels_lib
    from favla.data import lerobot, loader, normalize
    from favla.training import distributed

    tokenizer = check_tokenizer(cfg, model_cfg)  # before the data and the model: a wrong one fails in one line
    check_dataset(cfg)
    prefetch = 4
    local_rows = None if rows is None else rows[1] - rows[0]
    # the prefetched batches, the step's, the next one
    check_batch_memory(cfg, model_cfg, in_flight=prefetch + 2, rows=local_rows)
    dataset = lerobot.LeRobotDataset(cfg.resolved_data_dir, keys=cfg.keys)
    if not dataset.has_force and model_reads_force(model_cfg):
        raise lerobot.DatasetError(
            f"{dataset.info_path}: no force column (keys.force is null) but variant {cfg.variant!r} reads F/T data; "
            f"map the dataset's [K, 6] or [6] F/T column with --keys '{{\"force\": \"COLUMN\"}}', or train the "
            f"pi0 baseline (--config {cfg.task}_pi0), which needs none")
    # sim_tasks.collect records the task; synthetic data says "synthetic" and foreign data may say nothing
    collected_for = dataset.extras.get("task")
    if collected_for not in (None, "synthetic") and collected_for != cfg.task:
        raise ConfigError(f"task: {cfg.task!r}, but {cfg.resolved_data_dir} holds {collected_for!r} demonstrations "
                          f"(meta/info.json); pass --task {collected_for} or the {cfg.task} dataset's --data-dir")
    label_config = make_label_config(cfg, model_cfg)

    def derive():
        # every value and image once per version of the files (recorded in the project cache): a corrupt PNG in
        # the middle of an episode fails here, before any step, instead of training silently around it
        dataset.verify_once(log=print if distributed.is_main() else None)
        labels_lib.load_or_compute_labels(dataset, label_config)
        return normalize.load_or_compute(dataset)

    stats = distributed.main_first(derive)
    dl = loader.DataLoader(
        dataset, model_cfg, stats, cfg.batch_size, cfg.seed,
        label_config=label_config,
        tokenizer=tokenizer,
        num_workers=cfg.num_workers,
        put_fn=put_fn,
        prefix_delay=cfg.prefix_delay,
        prefix_delay_p0=cfg.prefix_delay_p0,
        prefetch=prefetch,
        rows=rows,
    )

    def iterator(start_step: int) -> Iterator[Any]:
        gen = dl.iterate(start_step)
        try:
            for _, batch in gen:
                yield batch
        finally:
            gen.close()

    return TrainData(
        norm_stats=stats,
        norm_stats_json=stats.to_json(),
        iterator=iterator,
        augment_fn=make_augment_fn(model_cfg),
        num_frames=int(dataset.total_frames),
        num_episodes=int(dataset.num_episodes),
    )


def make_augment_fn(model_cfg: Any) -> Callable[[Any, Any], Any] | None:
    """Jittable ``augment(rng, batch) -> batch`` from ``favla.data.augment`` (None if that module is absent)."""
    try:
        from favla.data import augment
    except ImportError:
        return None
    wrist = tuple(c for c in model_cfg.camera_names if "wrist" in c)
    if hasattr(augment, "augment_batch"):
        return lambda rng, batch: augment.augment_batch(rng, batch, wrist_names=wrist)

    def fn(rng, batch):
        images = augment.augment_images(rng, batch.obs.images, wrist_names=wrist)
        return batch.replace(obs=batch.obs.replace(images=images))

    return fn


def norm_stats_from_dict(d: dict[str, Any]) -> Any:
    """``NormStats`` from its JSON dict (as stored in checkpoints)."""
    from favla.data import normalize

    return normalize.NormStats.from_json(d)
