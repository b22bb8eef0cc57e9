"""SUPERSEDED, never applied (measured: unrolling the stacked scan gives nothing, see NOTES.md). Apply the inference-unrolling change to favla/models (run once, from the repo root; idempotent).

What it does (same function, different program shape):
- ``transformer.forward(..., unroll=False)``: new keyword, passed to ``lax.scan`` over the stacked layers.
- ``vision.encode(..., unroll=False)``: likewise for the SigLIP blocks.
- ``model.prefill`` / ``model._velocity_cached``: ``unroll=True``; ``embed_prefix``: ``unroll=not train``;
  ``euler_integrate``: ``fori_loop(..., unroll=True)``. Training (``full_forward``) keeps the rolled scan (remat,
  compile time).
"""

from __future__ import annotations

import pathlib
import sys

ROOT = pathlib.Path(sys.argv[1] if len(sys.argv) > 1 else ".")

EDITS = {
    "favla/models/transformer.py": [
        ("    collect_index: int | None = None,\n    remat: bool = False,\n) -> tuple[list[Array | None], tuple[Array, Array], Array | None]:",
         "    collect_index: int | None = None,\n    remat: bool = False,\n    unroll: bool = False,\n) -> tuple[list[Array | None], tuple[Array, Array], Array | None]:"),
        ("        ``[depth, b, d_0]`` (the variance token's read-out).\n",
         "        ``[depth, b, d_0]`` (the variance token's read-out).\n"
         "      unroll: run the layers as straight-line code instead of a device while loop (inference: on a GPU each\n"
         "        loop iteration costs a predicate round trip and hides cross-layer fusion; see experiments/gpu/NOTES.md).\n"),
        ("jax.lax.scan(layer, xs0, (layer_params, kv_cache, hook_xs), length=depth)",
         "jax.lax.scan(\n        layer, xs0, (layer_params, kv_cache, hook_xs), length=depth, unroll=bool(unroll)\n    )"),
    ],
    "favla/models/vision.py": [
        ('def encode(params: dict[str, Any], cfg: VisionConfig, images: Float[Array, "b hh ww 3"], dtype) -> Array:\n'
         '    """Images in [-1, 1] -> ``[b, tokens, D_vlm]`` patch tokens."""',
         'def encode(\n    params: dict[str, Any], cfg: VisionConfig, images: Float[Array, "b hh ww 3"], dtype, unroll: bool = False\n'
         ') -> Array:\n    """Images in [-1, 1] -> ``[b, tokens, D_vlm]`` patch tokens (``unroll``: blocks as straight-line code)."""'),
        ('x, _ = jax.lax.scan(block, x, params["encoder"]["layers"])',
         'x, _ = jax.lax.scan(block, x, params["encoder"]["layers"], unroll=bool(unroll))'),
    ],
    "favla/models/model.py": [
        ('img_tok = vision.encode(params["vision"], cfg.vision, imgs, dtype)',
         'img_tok = vision.encode(params["vision"], cfg.vision, imgs, dtype, unroll=not train)'),
        ("        collect_index=collect,\n        remat=False,\n    )",
         "        collect_index=collect,\n        remat=False,\n        unroll=True,  # inference: straight-line layers (experiments/gpu/NOTES.md)\n    )"),
        ("        hook_xs=hook_xs,\n        remat=False,\n    )\n    return _action_out(params, cfg, out, cache.forcevla)",
         "        hook_xs=hook_xs,\n        remat=False,\n        unroll=True,\n    )\n    return _action_out(params, cfg, out, cache.forcevla)"),
        ("    return jax.lax.fori_loop(0, k, step, x1)",
         "    # Unrolled: K x depth straight-line layers, no device while loop between Euler steps.\n"
         "    return jax.lax.fori_loop(0, k, step, x1, unroll=True)"),
    ],
}


def main() -> None:
    for rel, edits in EDITS.items():
        p = ROOT / rel
        s = p.read_text()
        for old, new in edits:
            if new in s:
                continue
            if s.count(old) != 1:
                raise SystemExit(f"{rel}: expected exactly one match for {old[:60]!r}, found {s.count(old)}")
            s = s.replace(old, new)
        p.write_text(s)
        print("patched", rel)


if __name__ == "__main__":
    main()
