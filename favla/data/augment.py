"""Image augmentation as jitted JAX ops (paper, Appendix "Training Details"), applied inside the train step.

Non-wrist cameras: random crop of ``crop_scale`` (95 %) of each side at a random position, resized back to the
full size, combined with a random rotation in ``[-max_rotate_deg, +max_rotate_deg]`` (15 deg) about the image centre,
as ONE bilinear resampling (regions rotated in from outside the image are black, -1). All cameras: colour jitter
with factors drawn uniformly from ``[1 - d, 1 + d]`` (d = 0.2) for brightness (scale), contrast (blend with the
image's mean grey) and saturation (blend with the per-pixel grey), clipped to the valid range.

Every sample in the batch (and every camera) gets its own random draw from ``rng``; shapes and the [-1, 1] range
are kept. With all ranges set to zero the ops are the identity.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float, PRNGKeyArray

_GREY = jnp.array([0.299, 0.587, 0.114])


def _warp(key: PRNGKeyArray, img: Float[Array, "h w 3"], crop_scale: float, max_rotate_deg: float) -> Float[Array, "h w 3"]:
    h, w = img.shape[:2]
    k_off, k_rot = jax.random.split(key)
    theta = jnp.deg2rad(max_rotate_deg) * jax.random.uniform(k_rot, (), minval=-1.0, maxval=1.0)
    # Crop offset (in pixels) keeps the unrotated crop inside the image.
    max_off = jnp.array([(1.0 - crop_scale) * (h - 1) / 2.0, (1.0 - crop_scale) * (w - 1) / 2.0])
    off = max_off * jax.random.uniform(k_off, (2,), minval=-1.0, maxval=1.0)
    cy, cx = (h - 1) / 2.0, (w - 1) / 2.0
    yy, xx = jnp.meshgrid(jnp.arange(h, dtype=jnp.float32), jnp.arange(w, dtype=jnp.float32), indexing="ij")
    dy, dx = (yy - cy) * crop_scale, (xx - cx) * crop_scale
    cos, sin = jnp.cos(theta), jnp.sin(theta)
    sy = cy + off[0] + cos * dy - sin * dx
    sx = cx + off[1] + sin * dy + cos * dx

    def channel(c):
        return jax.scipy.ndimage.map_coordinates(c, [sy, sx], order=1, mode="constant", cval=-1.0)

    return jax.vmap(channel, in_axes=2, out_axes=2)(img)


def _color(key: PRNGKeyArray, img: Float[Array, "h w 3"], brightness: float, contrast: float, saturation: float) -> Float[Array, "h w 3"]:
    kb, kc, ks = jax.random.split(key, 3)
    x = (img + 1.0) / 2.0
    b = 1.0 + brightness * jax.random.uniform(kb, (), minval=-1.0, maxval=1.0)
    x = jnp.clip(x * b, 0.0, 1.0)
    c = 1.0 + contrast * jax.random.uniform(kc, (), minval=-1.0, maxval=1.0)
    mean = jnp.mean(x @ _GREY)
    x = jnp.clip((x - mean) * c + mean, 0.0, 1.0)
    s = 1.0 + saturation * jax.random.uniform(ks, (), minval=-1.0, maxval=1.0)
    grey = (x @ _GREY)[..., None]
    x = jnp.clip((x - grey) * s + grey, 0.0, 1.0)
    return x * 2.0 - 1.0


@functools.partial(
    jax.jit, static_argnames=("wrist_names", "crop_scale", "max_rotate_deg", "brightness", "contrast", "saturation")
)
def augment_images(
    rng: PRNGKeyArray,
    images: dict[str, Float[Array, "b h w 3"]],
    *,
    wrist_names: tuple[str, ...] = ("wrist",),
    crop_scale: float = 0.95,
    max_rotate_deg: float = 15.0,
    brightness: float = 0.2,
    contrast: float = 0.2,
    saturation: float = 0.2,
) -> dict[str, Float[Array, "b h w 3"]]:
    """Augment every camera's batch of [-1, 1] images (see the module docstring); returns a new dict."""
    out = {}
    for i, name in enumerate(sorted(images)):
        x = images[name]
        keys = jax.random.split(jax.random.fold_in(rng, i), (x.shape[0], 2))  # per sample: (warp, colour)
        y = x.astype(jnp.float32)
        if name not in wrist_names:
            y = jax.vmap(lambda k, im: _warp(k[0], im, crop_scale, max_rotate_deg))(keys, y)
        y = jax.vmap(lambda k, im: _color(k[1], im, brightness, contrast, saturation))(keys, y)
        out[name] = y.astype(x.dtype)
    return out


def augment_batch(rng: PRNGKeyArray, batch, *, wrist_names: tuple[str, ...] = ("wrist",), **kw):
    """``augment_images`` on ``batch.obs.images`` (a ``favla.types.Batch``); other fields unchanged. Jittable."""
    images = augment_images(rng, batch.obs.images, wrist_names=tuple(wrist_names), **kw)
    return batch.replace(obs=batch.obs.replace(images=images))
