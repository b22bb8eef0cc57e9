"""CLI: compute and save normalization statistics (and the force-variance labels) for a dataset.

    python -m favla.data.stats --config gear              # data_dir from configs.get_config("gear")
    python -m favla.data.stats --data-dir DIR [--out FILE] [--mode zscore|quantile] [--no-labels]
    python -m favla.data.stats --config demo --data-dir DIR  # the config's label settings, another dataset
    python -m favla.data.stats --data-dir DIR --keys '{"images": {"head": "observation.images.top"}}'  # other layout
    python -m favla.data.stats --data-dir DIR --digest     # only the content digest: are two collections equal?

The dataset is validated first: metadata and schema, then every value read and every image decoded
(``--no-verify``: metadata and schema only; training itself checks only those when it opens a dataset). Nothing is
written into the dataset: stats go to the dataset's cache folder (``LeRobotDataset.derived_dir``:
``$FAVLA_CACHE_DIR/datasets/<fingerprint>/norm_stats.json``, where training looks for them) unless ``--out`` is
given; labels to ``labels_<hash>.parquet`` in the same folder (``favla.data.labels``) with the config's label
settings (``label_window/label_weights/label_alpha/label_sigma``; window defaults to the model's action horizon).
Prints a JSON summary (paths, frames, per-key mean/std, label sigma, label quantiles, and ``suggested_sigma``: the
sigma that maps this dataset's 90th percentile of sqrt(EMA variance) to tanh(1) = 0.76; set it as the config's
``label_sigma`` when the default saturates or flattens the labels: board wiping's forces vary ~2x more than gear's,
box flipping's ~2x less).
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
from typing import Any

import numpy as np

from favla.data import labels as labels_lib
from favla.data import normalize
from favla.data.lerobot import DatasetError, DatasetKeys, DatasetNotFoundError, KeysError, LeRobotDataset


def label_config_from_train_config(cfg: Any) -> labels_lib.LabelConfig:
    """``LabelConfig`` from a TrainConfig's ``label_*`` fields (None = documented defaults; W = action horizon)."""
    kw: dict[str, Any] = {}
    window = getattr(cfg, "label_window", None)
    if window is None:
        try:
            from favla.models import config as mcfg

            window = mcfg.get_model_config(cfg.model_config_name).action_horizon
        except Exception:  # model registry unavailable: the paper's chunk size
            window = labels_lib.LabelConfig().window
    kw["window"] = int(window)
    for field, key in (("label_weights", "weights"), ("label_alpha", "alpha"), ("label_sigma", "sigma")):
        value = getattr(cfg, field, None)
        if value is not None:
            kw[key] = tuple(value) if key == "weights" else float(value)
    return labels_lib.LabelConfig(**kw)


def run(data_dir: pathlib.Path, out: pathlib.Path | None, mode: str, label_cfg: labels_lib.LabelConfig | None,
        keys: DatasetKeys = DatasetKeys(), verify: bool = True) -> dict:
    ds = LeRobotDataset(data_dir, keys=keys)
    if verify:  # every byte read and every image decoded: a corrupt file fails here, not hours into training
        ds.verify()
    stats = normalize.compute_norm_stats(ds, mode=mode)
    path = normalize.save(stats, out if out is not None else normalize.default_path(ds))
    summary: dict[str, Any] = {
        "data_dir": str(data_dir), "norm_stats": str(path), "episodes": ds.num_episodes, "frames": ds.total_frames,
        "stats": {k: {"mean": np.round(v.mean, 5).tolist(), "std": np.round(v.std, 5).tolist()} for k, v in stats.keys.items()},
    }
    if label_cfg is not None:
        lab = labels_lib.load_or_compute_labels(ds, label_cfg)
        v = np.concatenate(lab.variance_target)
        suggested = labels_lib.pick_sigma(np.concatenate(lab.ema_variance), percentile=label_cfg.percentile,
                                          target=label_cfg.target)
        summary["labels"] = {"path": str(lab.path), "sigma": lab.sigma, "config": label_cfg.__dict__,
                             # sigma that maps this dataset's p90 of sqrt(EMA variance) to tanh(1) (label_sigma=...)
                             "suggested_sigma": round(float(suggested), 3),
                             "variance_target_quantiles": dict(zip(("p10", "p50", "p90", "max"),
                                                                   np.round(np.percentile(v, [10, 50, 90, 100]), 4).tolist()))}
    return summary


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m favla.data.stats", description=__doc__.split("\n")[0])
    p.add_argument("--config", help="training config name (configs.get_config): data_dir and label settings")
    p.add_argument("--data-dir", type=pathlib.Path, help="LeRobot v2.x/v3.0 dataset directory (overrides the config's)")
    p.add_argument("--out", type=pathlib.Path, default=None, help="stats JSON path (default: the dataset's cache folder, where training reads them)")
    p.add_argument("--mode", choices=normalize.MODES, default="zscore")
    p.add_argument("--no-labels", action="store_true", help="do not compute the force-variance labels")
    p.add_argument("--no-verify", action="store_true",
                   help="check the metadata and schema only (default: also read every value and decode every image)")
    p.add_argument("--digest", action="store_true",
                   help="print only the dataset's content digest (LeRobotDataset.content_digest) and exit")
    p.add_argument("--keys", default=None, help='column mapping as JSON (DatasetKeys fields), e.g. '
                   '\'{"images": {"head": "observation.images.top"}, "force": "observation.state[7:13]", "force_count": null}\'')
    args = p.parse_args(argv)
    if args.config is None and args.data_dir is None:
        p.error("give --config NAME or --data-dir DIR")
    data_dir, label_cfg, hint, cfg = args.data_dir, labels_lib.LabelConfig(), "", None
    if args.config is not None:
        import configs

        from favla.training.config import ConfigError

        try:
            cfg = configs.get_config(args.config)
        except ConfigError as e:
            p.error(str(e))
        label_cfg = label_config_from_train_config(cfg)
        if data_dir is None:
            data_dir, hint = cfg.resolved_data_dir, f"\ncreate it with: {cfg.collect_command()}"
    try:
        keys = DatasetKeys.parse(args.keys) if args.keys else getattr(cfg, "keys", DatasetKeys()) if args.config else DatasetKeys()
    except KeysError as e:
        p.error(str(e))
    try:
        if args.digest:
            ds = LeRobotDataset(data_dir, keys=keys)
            summary = {"data_dir": str(data_dir), "episodes": ds.num_episodes, "frames": ds.total_frames,
                       "content_digest": ds.content_digest()}
        else:
            summary = run(data_dir, args.out, args.mode, None if args.no_labels else label_cfg, keys,
                          verify=not args.no_verify)
    except DatasetError as e:
        print(f"error: {e}{hint if isinstance(e, DatasetNotFoundError) else ''}", file=sys.stderr)
        return 2
    print(json.dumps(summary, indent=1, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
