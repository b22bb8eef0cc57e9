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


def _bilinear(img: Float[Array, "h w 3"], sy: Float[Array, "h w"], sx: Float[Array, "h w"], cval: float) -> Float[Array, "h w 3"]:
    """Sample ``img`` at fractional pixel coordinates (bilinear; outside the image -> ``cval``)."""
    h, w = img.shape[:2]
    y0, x0 = jnp.floor(sy), jnp.floor(sx)
    wy, wx = (sy - y0)[..., None], (sx - x0)[..., None]
    flat = img.reshape(h * w, img.shape[-1])

    def tap(yy, xx):
        inside = ((yy >= 0) & (yy <= h - 1) & (xx >= 0) & (xx <= w - 1))[..., None]
        idx = (jnp.clip(yy, 0, h - 1) * w + jnp.clip(xx, 0, w - 1)).astype(jnp.int32)
        return jnp.where(inside, flat[idx], cval)

    top = tap(y0, x0) * (1 - wx) + tap(y0, x0 + 1) * wx
    bottom = tap(y0 + 1, x0) * (1 - wx) + tap(y0 + 1, x0 + 1) * wx
    return top * (1 - wy) + bottom * wy


def _warp(u: Float[Array, " 3"], img: Float[Array, "h w 3"], crop_scale: float, max_rotate_deg: float) -> Float[Array, "h w 3"]:
    """Crop + resize back + rotate, as one resampling; ``u`` = three uniform(-1, 1) draws (dy, dx, angle)."""
    h, w = img.shape[:2]
    theta = jnp.deg2rad(max_rotate_deg) * u[2]
    # Crop offset (in pixels) keeps the unrotated crop inside the image.
    off_y = u[0] * (1.0 - crop_scale) * (h - 1) / 2.0
    off_x = u[1] * (1.0 - crop_scale) * (w - 1) / 2.0
    cy, cx = (h - 1) / 2.0, (w - 1) / 2.0
    yy, xx = jnp.meshgrid(jnp.arange(h, dtype=jnp.float32), jnp.arange(w, dtype=jnp.float32), indexing="ij")
    dy, dx = (yy - cy) * crop_scale, (xx - cx) * crop_scale
    cos, sin = jnp.cos(theta), jnp.sin(theta)
    sy = cy + off_y + cos * dy - sin * dx
    sx = cx + off_x + sin * dy + cos * dx
    # Snap coordinates within float rounding of a pixel centre, so the identity warp is exact.
    sy = jnp.where(jnp.abs(sy - jnp.round(sy)) < 1e-4, jnp.round(sy), sy)
    sx = jnp.where(jnp.abs(sx - jnp.round(sx)) < 1e-4, jnp.round(sx), sx)
    return _bilinear(img, sy, sx, -1.0)


def _color(u: Float[Array, " 3"], img: Float[Array, "h w 3"], brightness: float, contrast: float, saturation: float) -> Float[Array, "h w 3"]:
    """Brightness, contrast, saturation jitter; ``u`` = three uniform(-1, 1) draws."""
    x = (img + 1.0) / 2.0
    x = jnp.clip(x * (1.0 + brightness * u[0]), 0.0, 1.0)
    mean = jnp.mean(x @ _GREY)
    x = jnp.clip((x - mean) * (1.0 + contrast * u[1]) + mean, 0.0, 1.0)
    grey = (x @ _GREY)[..., None]
    x = jnp.clip((x - grey) * (1.0 + saturation * u[2]) + grey, 0.0, 1.0)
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
        # One draw of all parameters per camera: independent per sample, and a single PRNG op to compile.
        u = jax.random.uniform(jax.random.fold_in(rng, i), (x.shape[0], 6), minval=-1.0, maxval=1.0)
        y = x.astype(jnp.float32)
        if name not in wrist_names and (crop_scale != 1.0 or max_rotate_deg != 0.0):
            y = jax.vmap(lambda uu, im: _warp(uu[:3], im, crop_scale, max_rotate_deg))(u, y)
        if brightness or contrast or saturation:
            y = jax.vmap(lambda uu, im: _color(uu[3:], im, brightness, contrast, saturation))(u, y)
        out[name] = y.astype(x.dtype)
    return out


def augment_batch(rng: PRNGKeyArray, batch, *, wrist_names: tuple[str, ...] = ("wrist",), **kw):
    """``augment_images`` on ``batch.obs.images`` (a ``favla.types.Batch``); other fields unchanged. Jittable."""
    images = augment_images(rng, batch.obs.images, wrist_names=tuple(wrist_names), **kw)
    return batch.replace(obs=batch.obs.replace(images=images))
