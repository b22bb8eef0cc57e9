"""FAVLA data pipeline: LeRobot reader (v2.x, v3.0, image or video features), force-variance labels, normalization, tokenizer, transforms, loader.

Modules:

- ``lerobot``: ``LeRobotDataset(root, keys=DatasetKeys())`` validates the dataset up front (``DatasetError`` names
  the file and the field) and serves low-dim arrays and PNG-decoded frames from byte-budgeted caches.
- ``labels``: force-variance labels ``nutilde_t = tanh(sqrt(EMA_alpha(sum_j w_j Var(f_{t:t+W-1}^(j)))) / sigma)``
  over the 200 Hz samples of the next W frames; stored in the dataset's cache folder (``derived_dir``).
- ``normalize``: ``NormStats`` (z-score or quantile) for state/actions/force; kept in the dataset's cache folder.
- ``tokenizer``: ``make_tokenizer(path=None)``: SentencePiece (Gemma) or the offline byte tokenizer (vocab 259).
- ``transforms``: ``ObservationBuilder`` — the one raw -> ``Observation`` transform, random-access (training) and
  streaming (policy) forms with identical output.
- ``augment``: jitted crop/rotate/colour augmentation (``augment_batch`` inside the train step).
- ``loader``: ``DataLoader`` — deterministic ``batch(step)``, prefetching ``iterate(start_step)``.
- ``stats``: CLI ``python -m favla.data.stats --config NAME`` (or ``--data-dir DIR``).
- ``synthetic``: a reference writer of the layout and a tiny synthetic dataset for tests.

Typical use (training)::

    from favla.data import lerobot, normalize, loader
    ds = lerobot.LeRobotDataset("data/gear")                      # validates the schema up front
    stats = normalize.load_or_compute(ds)                          # ds.derived_dir / norm_stats.json
    dl = loader.DataLoader(ds, model_cfg, stats, batch_size=8, seed=0)
    for step, batch in dl.iterate(start_step=0):                   # favla.types.Batch (numpy), prefetched
        ...

Policy runtime: ``stream = ObservationBuilder(model_cfg, stats, tokenizer, instruction).stream(B)``, then
``obs = stream.push(env_obs)`` every control step and ``stream.reset(mask)`` at episode starts.
"""

from favla.data.lerobot import DatasetError, DatasetKeys, DatasetNotFoundError, LeRobotDataset  # noqa: F401
