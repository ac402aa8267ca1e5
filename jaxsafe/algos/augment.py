"""DrQ image augmentation: replicate (edge) padding + a random crop per image (SPEC C.2).

The original applies ``ReplicationPad2d(image_pad)`` and kornia ``RandomCrop(84)`` to the
whole 9-channel stack: every image of a batch gets its own offset ``(dy, dx)`` uniform in
``[0, 2 * pad]^2``, and the crop has the input's size, so the result is the input shifted
by ``dy - pad`` rows and ``dx - pad`` columns with the border pixels repeated.

Here the crop is a ``lax.dynamic_slice`` of the edge-padded image, vmapped over per-image
offsets (jaxrl2 ``batched_random_crop``, brax ``_random_translate_pixels``, STYLE 12). It
works on any dtype and keeps it, so uint8 frames are augmented *before* the float
conversion inside the CNN (STYLE 10). The robot vector is never augmented.

Every function is pure and nests under any ``jax.vmap`` (seeds, hyper-parameters).
Shapes use ``B`` batch, ``H``/``W`` image rows/columns and ``C`` channels (9 = 3 frames
x RGB); images are channels-last.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from jaxsafe.types import PRNGKey


def pad_edge(images: jax.Array, pad: int) -> jax.Array:
    """Replicate padding of the two spatial axes (PyTorch ``ReplicationPad2d(pad)``).

    Shapes: ``[..., H, W, C] -> [..., H + 2 pad, W + 2 pad, C]`` (dtype kept).
    """
    widths = [(0, 0)] * (images.ndim - 3) + [(pad, pad), (pad, pad), (0, 0)]
    return jnp.pad(images, widths, mode="edge")


def crop_offsets(key: PRNGKey, batch_size: int, pad: int) -> jax.Array:
    """Per-image crop offsets ``(dy, dx)``, each uniform in ``{0, ..., 2 pad}``.

    One ``jax.random.randint(key, (B, 2), 0, 2 pad + 1)`` draw (tests rely on this).

    Returns:
        int32[B, 2].
    """
    return jax.random.randint(key, (batch_size, 2), 0, 2 * pad + 1, dtype=jnp.int32)


def crop(images: jax.Array, offsets: jax.Array, pad: int) -> jax.Array:
    """Edge-pads ``images`` and cuts an ``H x W`` window at each image's offset.

    ``out[b] = pad_edge(images)[b, dy_b : dy_b + H, dx_b : dx_b + W]``; offset ``(pad,
    pad)`` returns the image unchanged.

    Args:
        images: [B, H, W, C], any dtype.
        offsets: int[B, 2], ``(dy, dx)`` in ``[0, 2 pad]``.
        pad: static padding width.

    Returns:
        [B, H, W, C], same dtype as ``images``.
    """
    height, width, channels = images.shape[-3:]
    padded = pad_edge(images, pad)

    def one(image, offset):
        start = (offset[0], offset[1], jnp.zeros((), offset.dtype))
        return jax.lax.dynamic_slice(image, start, (height, width, channels))

    return jax.vmap(one)(padded, offsets)


def random_crop(key: PRNGKey, images: jax.Array, pad: int) -> jax.Array:
    """DrQ's random shift: :func:`crop` at :func:`crop_offsets` drawn from ``key``.

    Args:
        key: PRNG key (one ``crop_offsets`` draw).
        images: [B, H, W, C].
        pad: static padding (``image_pad``, 4 in the thesis); 0 returns ``images``.

    Returns:
        [B, H, W, C], same dtype.
    """
    if pad == 0:
        return images
    return crop(images, crop_offsets(key, images.shape[0], pad), pad)


def random_crop_views(key: PRNGKey, images: jax.Array, num_views: int, pad: int) -> jax.Array:
    """``num_views`` independently cropped copies of a batch (DrQ's K or M views).

    View ``v`` is ``random_crop(jax.random.split(key, num_views)[v], images, pad)``.

    Shapes: ``[B, H, W, C] -> [V, B, H, W, C]``.
    """
    keys = jax.random.split(key, num_views)
    return jax.vmap(lambda k: random_crop(k, images, pad))(keys)


__all__ = ["crop", "crop_offsets", "pad_edge", "random_crop", "random_crop_views"]
