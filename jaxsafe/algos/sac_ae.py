"""SAC-AE (SPEC C.2 "SAC-AE", H.7): pixel SAC plus a reconstruction loss on the critic encoder.

The autoencoder is the **critic's** encoder (the shared CNN + the critic head's
projection) followed by :class:`jaxsafe.pixel_networks.PixelDecoder`. After the SAC steps and
the target update of every ``autoencoder_update_freq``-th update it takes one step of a
*separate* Adam (``autoencoder_lr``, 1e-5 in the thesis, betas 0.9/0.999) over the CNN,
the critic projection and the decoder, on the *un-augmented* obs image (the robot
vector is not used):

    loss = mean((decoder(projection(cnn(obs))) - reconstruction_target(obs))^2)

with the 5-bit target of :func:`reconstruction_target`. As in the thesis code there is
no latent L2 penalty and no decoder weight decay (the original SAC-AE has lambda_z = 1e-6
and decay 1e-7); ``latent_penalty`` > 0 adds ``latent_penalty * mean(0.5 ||h||^2)``
(the SAC-AE paper's term); decoder weight decay is not implemented.

Here: the loss (:func:`make_autoencoder_loss`), its own state
(:class:`AutoencoderState`, :func:`init_autoencoder`) and its step
(:func:`autoencoder_step`), which :func:`jaxsafe.algos.pixel_sac.make_pixel_sac` runs as
step 5 of the update when ``PixelSACConfig.autoencoder`` is on
(:func:`jaxsafe.algos.pixel_sac.make_sac_ae` turns it on).

Shapes: ``B`` batch, ``H``/``W``/``C`` image axes, ``F`` latent size.
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
import optax
from flax import struct

from jaxsafe.algos.common import Learner, apply_gradients, init_learner, select
from jaxsafe.types import Metrics, Params, PRNGKey


@struct.dataclass
class AutoencoderState:
    """The SAC-AE decoder and the autoencoder's own Adam state.

    Attributes:
        decoder: decoder parameters.
        opt_state: Adam state over ``{"cnn", "projection", "decoder"}`` (the shared CNN,
            the critic head's projection and the decoder), separate from the critic's.
    """

    decoder: Params
    opt_state: optax.OptState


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


def autoencoder_params(critic_params: Params, decoder_params: Params) -> Params:
    """The autoencoder's trained parameters: ``{"cnn", "projection", "decoder"}``.

    ``cnn`` is the pixel critic's shared CNN (``critic_params["encoder"]["cnn"]``) and
    ``projection`` its head's projection layer.
    """
    return {
        "cnn": critic_params["encoder"]["cnn"],
        "projection": critic_params["head"]["params"]["projection"],
        "decoder": decoder_params,
    }


def make_autoencoder_loss(config, networks) -> Callable:
    """``(ae_params, pixels uint8[B, H, W, C], key) -> (loss, {"reconstruction"})``.

    ``MSE(decoder(projection(cnn(obs))), reconstruction_target(obs))``, plus
    ``config.latent_penalty * latent_l2`` when that is > 0; ``key`` draws the target
    noise. ``networks``: the agent's ``jaxsafe.pixel_networks.PixelSACNetworks``.
    """

    def autoencoder_loss(ae_params, pixels, key):
        latent = networks.critic_latent(
            ae_params["projection"], networks.cnn(ae_params["cnn"], pixels)
        )
        decoded = networks.decoder.apply(ae_params["decoder"], latent)
        target = reconstruction_target(pixels, key)
        reconstruction = reconstruction_loss(decoded, target)
        loss = reconstruction
        if config.latent_penalty > 0:
            loss = loss + config.latent_penalty * latent_l2(latent)
        return loss, {"reconstruction": reconstruction}

    return autoencoder_loss


def init_autoencoder(
    tx: optax.GradientTransformation,
    networks,
    critic_params: Params,
    key: PRNGKey,
    learning_rate: jax.Array,
) -> AutoencoderState:
    """A fresh decoder and the Adam state over :func:`autoencoder_params`."""
    decoder = networks.decoder.init(key)
    learner = init_learner(tx, autoencoder_params(critic_params, decoder), learning_rate)
    return AutoencoderState(decoder=decoder, opt_state=learner.opt_state)


def autoencoder_step(
    config,
    tx: optax.GradientTransformation,
    loss_fn: Callable,
    update_step: jax.Array,
    critic: Learner,
    autoencoder: AutoencoderState,
    pixels: jax.Array,
    key: PRNGKey,
    learning_rate: jax.Array,
    metrics: Metrics,
) -> tuple[Learner, AutoencoderState]:
    """Step 5 of a pixel update: one Adam step on the critic's CNN, projection and decoder.

    Skipped (the old values kept) on the steps that ``config.autoencoder_update_freq``
    leaves out. Writes ``loss/autoencoder`` and ``train/reconstruction_mse`` into
    ``metrics``.

    Args:
        pixels: uint8[B, H, W, C], the batch's un-augmented obs image.

    Returns:
        ``(critic, autoencoder)`` with the new CNN and projection inside the critic.
    """
    learner = Learner(
        params=autoencoder_params(critic.params, autoencoder.decoder),
        opt_state=autoencoder.opt_state,
    )
    (loss, ae_aux), grads = jax.value_and_grad(loss_fn, has_aux=True)(learner.params, pixels, key)
    learner = apply_gradients(tx, learner, grads, learning_rate)
    new_params = learner.params
    head = critic.params["head"]
    head = {**head, "params": {**head["params"], "projection": new_params["projection"]}}
    encoder = {**critic.params["encoder"], "cnn": new_params["cnn"]}
    ae_critic = critic.replace(params={"encoder": encoder, "head": head})
    ae_state = AutoencoderState(decoder=new_params["decoder"], opt_state=learner.opt_state)
    if config.autoencoder_update_freq > 1:
        do_ae = update_step % config.autoencoder_update_freq == 0
        ae_critic, ae_state = select(do_ae, (ae_critic, ae_state), (critic, autoencoder))
    metrics["loss/autoencoder"] = loss
    metrics["train/reconstruction_mse"] = ae_aux["reconstruction"]
    return ae_critic, ae_state


__all__ = [
    "AutoencoderState",
    "autoencoder_params",
    "autoencoder_step",
    "init_autoencoder",
    "latent_l2",
    "make_autoencoder_loss",
    "reconstruction_loss",
    "reconstruction_target",
]
