"""Where the Triton qkv_rope kernel departs from itself in Pallas' interpreter (session 28: 0.32 at full size
on a GPU, exact on the CPU). Prints the largest difference per head, per half and per 32-column block, with and
without RoPE (cos 1 / sin 0). Run on the device from the repository root: PYTHONPATH=. python experiments/gpu/qkv_check.py"""

import jax
import jax.numpy as jnp
import numpy as np

from favla.kernels import expert_kernels as ek

r = np.random.default_rng(0)
b, t, d, n, kv, h = 1, 32, 1024, 8, 1, 256
heads = n + 2 * kv
x = jnp.asarray(r.normal(size=(b, t, d)), jnp.bfloat16)
w = jnp.asarray(r.normal(size=(d, heads * h)) * d**-0.5, jnp.bfloat16)
pos = 568 + jnp.arange(t)[None]
rad = (pos[..., None].astype(jnp.float32) / 10_000.0 ** (2.0 * jnp.arange(h // 2, dtype=jnp.float32) / h)).reshape(t, -1)
tables = {"rope": (jnp.cos(rad), jnp.sin(rad)), "no_rope": (jnp.ones_like(rad), jnp.zeros_like(rad))}
for tile in ("32:32:128:1:4:3", "32:16:64:1:4:4", "32:32:128:1:4:1"):
    for name, (cos, sin) in tables.items():
        if True:
            kw = dict(num_heads=n, num_kv_heads=kv, tile=ek.Tile.parse(tile))
            tri = np.asarray(ek.qkv_rope(x, w, cos, sin, interpret=False, **kw), np.float32)
            ref = np.asarray(ek.qkv_rope(x, w, cos, sin, interpret=True, **kw), np.float32)
            dd = np.abs(tri - ref)[0].reshape(t, heads, 2, h // 2)  # [t, head, half, col]
            print(f"tile {tile} {name:8s} max {dd.max():.3g} (|ref| max {np.abs(ref).max():.3g}); "
                  f"per head {np.round(dd.max(axis=(0, 2, 3)), 3).tolist()}; per half {np.round(dd.max(axis=(0, 1, 3)), 3).tolist()}; "
                  f"per 32 cols {np.round(dd.reshape(t, heads, 2, -1, 32).max(axis=(0, 1, 2, 4)), 3).tolist()}; "
                  f"rows>0.05 {sorted(set(np.nonzero(dd > 0.05)[0].tolist()))[:12]}", flush=True)
