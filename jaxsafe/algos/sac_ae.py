"""SAC-AE (SPEC C.2 "SAC-AE", H.7): pixel SAC plus a reconstruction loss on the critic encoder.

The autoencoder is the **critic's** encoder (the shared CNN + the critic head's
projection) followed by :class:`jaxsafe.networks.PixelDecoder`. After the SAC steps and
the target update of every ``autoencoder_update_freq``-th update it takes one step of a
*separate* Adam (``autoencoder_lr``, 1e-5 in the thesis, betas 0.9/0.999) over the CNN,
the critic projection and the decoder, on the *un-augmented* obs image (the robot
vector is not used):

    loss = mean((decoder(projection(cnn(obs))) - reconstruction_target(obs))^2)

with the 5-bit target of :func:`reconstruction_target`. As in the thesis code there is
no latent L2 penalty and no decoder weight decay (the original SAC-AE has lambda_z = 1e-6
and decay 1e-7); ``latent_penalty`` > 0 adds ``latent_penalty * mean(0.5 ||h||^2)``
(the SAC-AE paper's term); decoder weight decay is not implemented.

Shapes: ``B`` batch, ``H``/``W``/``C`` image axes, ``F`` latent size.
"""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp

from jaxsafe.types import PRNGKey

if TYPE_CHECKING:
    from jaxsafe.algos.pixel_sac import PixelSACConfig
    from jaxsafe.algos.sac import Agent


def reconstruction_target(pixels: jax.Array, key: PRNGKey, bits: int = 5) -> jax.Array:
    """``preprocess_obs`` of SAC-AE: ``floor(x / 2^(8 - bits)) / 2^bits + U[0, 2^-bits) - 0.5``.

    With 5 bits: ``floor(x / 8) / 32 + U[0, 1/32) - 0.5``, in ``[-0.5, 0.5)``. The noise
    is one ``jax.random.uniform(key, pixels.shape)`` draw (tests rely on this).

    Args:
        pixels: uint8[..., H, W, C] (values 0..255).
        key: PRNG key of the dequantisation noise.
        bits: quantisation bits (static).

    Returns:
        float32[..., H, W, C].
    """
    bins = 2.0**bits
    x = jnp.floor(pixels.astype(jnp.float32) / 2.0 ** (8 - bits)) / bins
    noise = jax.random.uniform(key, pixels.shape, jnp.float32)
    return x + noise / bins - 0.5


def reconstruction_loss(decoded: jax.Array, target: jax.Array) -> jax.Array:
    """Plain MSE over every element (PyTorch ``F.mse_loss``). Shapes: ``[...], [...] -> []``."""
    return jnp.mean(jnp.square(decoded - jax.lax.stop_gradient(target)))


def latent_l2(latent: jax.Array) -> jax.Array:
    """SAC-AE's latent penalty ``mean_b(0.5 ||h_b||^2)``. Shapes: ``[B, F] -> []``."""
    return jnp.mean(0.5 * jnp.sum(jnp.square(latent), axis=-1))


def make_sac_ae(config: PixelSACConfig) -> Agent:
    """The SAC-AE agent: :func:`jaxsafe.algos.pixel_sac.make_pixel_sac` with the autoencoder.

    ``config.autoencoder`` is forced on; no augmentation (``augmentation="none"``).
    """
    from jaxsafe.algos.pixel_sac import make_pixel_sac

    return make_pixel_sac(
        dataclasses.replace(
            config,
            autoencoder=True,
            augmentation="none",
            target_augmentations=1,
            q_augmentations=1,
        )
    )


__all__ = ["latent_l2", "make_sac_ae", "reconstruction_loss", "reconstruction_target"]
