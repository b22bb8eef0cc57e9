"""Parameter counts per module, from ``jax.eval_shape`` (nothing is allocated, so ``favla_full`` is instant).

    python -m favla.models.summary --config favla_full --json
    python -m favla.models.summary --config pi0_small

Keys: ``vision`` (SigLIP), ``vlm`` (Gemma VLM incl. its embedding table), ``expert`` (action expert),
``force_tokenizer`` (TCN), ``force_adapter``, ``variance_head`` (incl. its query token), ``force_proj`` (d_f -> expert
widths), ``action_io`` (state/action/time projections), ``ta_vla``, ``forcevla``, ``lora`` (all LoRA factors, not
counted in vision/vlm/expert), ``trainable`` (what ``trainable_mask`` leaves trainable) and ``total``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math

import jax

from favla.models import config as mcfg
from favla.models import lora, model

KEYS = (
    "vision",
    "vlm",
    "expert",
    "force_tokenizer",
    "force_adapter",
    "variance_head",
    "force_proj",
    "action_io",
    "ta_vla",
    "forcevla",
    "lora",
)


def param_counts(cfg: mcfg.ModelConfig) -> dict[str, int]:
    """Per-module parameter counts for ``cfg`` (see module docstring for the keys)."""
    shapes = jax.eval_shape(lambda: model.init_params(cfg, jax.random.key(0)))
    mask = model.trainable_mask(shapes, cfg)
    counts = {k: 0 for k in KEYS}
    trainable = 0
    flat = jax.tree_util.tree_flatten_with_path(shapes)[0]
    flat_mask = jax.tree.leaves(mask)
    for (path, leaf), train in zip(flat, flat_mask):
        n = math.prod(leaf.shape)
        key = "lora" if lora.is_lora_path(path) else path[0].key
        counts[key] += n
        trainable += n if train else 0
    counts["trainable"] = trainable
    counts["total"] = sum(counts[k] for k in KEYS)
    return counts


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", default="favla_full", help="model config name <variant>_<size>")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--lora", choices=("default", "on", "off"), default="default", help="override cfg.lora")
    parser.add_argument("--freeze-vision", action="store_true", help="with LoRA, count SigLIP as frozen too")
    args = parser.parse_args(argv)
    overrides = {} if args.lora == "default" else {"lora": args.lora == "on"}
    if args.freeze_vision:
        lora_cfg = mcfg.get_model_config(args.config, **overrides).lora
        if lora_cfg is None:
            parser.error(f"--freeze-vision: applies only under LoRA, and {args.config} with --lora {args.lora} has "
                         "none; pass --lora on")
        overrides["lora"] = dataclasses.replace(lora_cfg, freeze_vision=True)
    counts = param_counts(mcfg.get_model_config(args.config, **overrides))
    if args.json:
        print(json.dumps(counts))
        return
    for k, v in counts.items():
        print(f"{k:>16s} {v:>15,d}  ({v / 1e6:9.2f} M)")


if __name__ == "__main__":
    main()
