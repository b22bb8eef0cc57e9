"""Training: configs, the jitted train step, checkpoints, sharding, pi0 import, logging.

- ``config.TrainConfig``: frozen run configuration (presets in the ``configs`` package, CLI ``python -m favla.train``).
- ``trainer.train(cfg)`` / ``trainer.Trainer``: builds model + data + optimizer, runs the loop, saves, resumes.
- ``state``: ``TrainState`` and ``make_train_step`` (frozen-leaf split for LoRA, EMA, host-side learning rate).
- ``optimizer``: warmup-cosine schedule and AdamW (clip 1.0, b1 .9, b2 .95, wd 1e-10 by default).
- ``checkpoint``: orbax checkpoints (format in its docstring) and ``load_for_inference(ckpt_dir, step=None)``.
- ``sharding``: ``(batch, fsdp)`` mesh, FSDP parameter specs, batch sharding (each process's rows of the batch).
- ``distributed``: multi-process runs (``jax.distributed``): joining, process-0 writes, failure propagation.
- ``pi0_import``: openpi-layout pi0 checkpoints -> our parameter tree (``--init-from``).
- ``data``: ``TrainConfig`` -> ``favla.data`` loader (missing-dataset error with the collect command).
- ``logger``: wandb (offline by default) + tqdm.
"""
