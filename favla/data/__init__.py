"""FAVLA data pipeline: LeRobot v2.1 reader, force-variance labels, normalization, tokenizer, transforms, loader.

Typical use (training)::

    from favla.data import lerobot, normalize, loader
    ds = lerobot.LeRobotDataset("data/gear")                      # validates the schema up front
    stats = normalize.load_or_compute(ds)                          # <data>/meta/favla_norm_stats.json
    dl = loader.DataLoader(ds, model_cfg, stats, batch_size=8, seed=0)
    for step, batch in dl.iterate(start_step=0):                   # favla.types.Batch (numpy), prefetched
        ...

Policy runtime: ``favla.data.transforms.ObservationBuilder(model_cfg, stats, tokenizer, instruction).stream(B)``.
"""

from favla.data.lerobot import DatasetError, DatasetKeys, DatasetNotFoundError, LeRobotDataset  # noqa: F401
