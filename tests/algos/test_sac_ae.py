"""SAC-AE: the 5-bit reconstruction target and the loss against hand computations, and the
full pixel update (crops + autoencoder + Lagrangian cost critic) vmapped over a
hyperparameter grid that isolates who moves the shared encoder.

Compile budget (CPU, cheap XLA options): one small jit of the AE losses, one vmapped
``update``.
"""

from __future__ import annotations

import functools
import os

import jax
import jax.numpy as jnp
import numpy as np

from jaxsafe.algos import sac_ae
from jaxsafe.algos.hyperparams import pixel_default_hyperparams as default_hyperparams
from jaxsafe.algos.pixel_sac import PixelSACConfig, make_pixel_sac
from jaxsafe.types import Transition

jax.config.update("jax_compilation_cache_dir", os.path.join("/tmp", "jaxsafe_test_jax_cache"))

_ON_CPU = jax.default_backend() == "cpu"
jit = functools.partial(
    jax.jit,
    compiler_options={"xla_backend_optimization_level": 0,
                      "xla_llvm_disable_expensive_passes": True} if _ON_CPU else None,
)

B, A, R = 4, 2, 3
IMAGE = (12, 12, 6)
TINY = dict(robot_dim=R, feature_dim=4, hidden_dims=(8,), robot_hidden_dims=(4,), cnn_layers=2,
            cnn_filters=4)


def _pixels(shape, seed):
    return jnp.asarray(np.random.default_rng(seed).integers(0, 256, shape, dtype=np.uint8))


def test_reconstruction_target_matches_hand_computation():
    pixels = jnp.arange(256, dtype=jnp.uint8).reshape(4, 8, 8)
    key = jax.random.PRNGKey(11)
    target = np.asarray(sac_ae.reconstruction_target(pixels, key), np.float64)
    noise = np.asarray(jax.random.uniform(key, pixels.shape), np.float64)
    x = np.arange(256, dtype=np.float64).reshape(4, 8, 8)
    expected = np.floor(x / 8) / 32 + noise / 32 - 0.5
    np.testing.assert_allclose(target, expected, rtol=0, atol=1e-6)
    assert target.min() >= -0.5 and target.max() < 0.5
    # 5-bit quantisation: values 0..7 share a bin, 8 starts the next one.
    np.testing.assert_allclose((target - noise / 32 + 0.5).ravel()[[0, 7, 8, 255]],
                               [0, 0, 1 / 32, 31 / 32], atol=1e-6)


def test_autoencoder_loss_and_gradients():
    config = PixelSACConfig.sac_ae(IMAGE, A, **TINY)
    penalised = PixelSACConfig.sac_ae(IMAGE, A, latent_penalty=0.5, **TINY)
    agent, agent_penalised = make_pixel_sac(config), make_pixel_sac(penalised)
    net = agent.networks
    pixels = _pixels((B,) + IMAGE, 0)
    key = jax.random.PRNGKey(3)

    def run(state):
        critic = state.critic.params
        ae_params = {"cnn": critic["encoder"]["cnn"],
                     "projection": critic["head"]["params"]["projection"],
                     "decoder": state.autoencoder.decoder}
        (loss, aux), grads = jax.value_and_grad(agent.losses.autoencoder, has_aux=True)(
            ae_params, pixels, key)
        penalised_loss, _ = agent_penalised.losses.autoencoder(ae_params, pixels, key)
        latent = net.critic_latent(ae_params["projection"], net.cnn(ae_params["cnn"], pixels))
        decoded = net.decoder.apply(ae_params["decoder"], latent)
        return loss, aux, grads, penalised_loss, latent, decoded

    state = jit(agent.init)(jax.random.PRNGKey(0), default_hyperparams())
    loss, aux, grads, penalised_loss, latent, decoded = jit(run)(state)
    assert decoded.shape == (B,) + IMAGE and latent.shape == (B, 4)
    target = np.asarray(sac_ae.reconstruction_target(pixels, key), np.float64)
    expected = np.mean((np.asarray(decoded, np.float64) - target) ** 2)
    np.testing.assert_allclose(float(loss), expected, rtol=1e-5)
    np.testing.assert_allclose(float(aux["reconstruction"]), expected, rtol=1e-5)
    latent_term = np.mean(0.5 * np.sum(np.asarray(latent, np.float64) ** 2, axis=-1))
    np.testing.assert_allclose(float(penalised_loss), expected + 0.5 * latent_term, rtol=1e-5)
    for name in ("cnn", "projection", "decoder"):  # the autoencoder trains all three
        assert max(float(jnp.max(jnp.abs(g))) for g in jax.tree.leaves(grads[name])) > 0, name


def _changed(a, b, atol=0.0):
    return any(np.max(np.abs(np.asarray(x, np.float64) - np.asarray(y, np.float64)), initial=0) > atol
               for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True))


def test_update_vmapped_over_hparams_encoder_moves_only_with_critic_and_autoencoder():
    """Three runs of the full update (crops K = M = 2, autoencoder, Lagrangian cost critic,
    robot vector) in one vmap: (0) critic and AE lr 0: the actor learns, the shared CNN and
    robot encoder stay bit-identical; (1) AE lr only: the CNN, the critic projection and
    the decoder move, the robot encoder and the Q heads do not; (2) defaults."""
    config = PixelSACConfig.drq(IMAGE, A, autoencoder=True, cost_mode="lagrangian", **TINY)
    agent = make_pixel_sac(config)
    base = default_hyperparams(actor_lr=1e-2)
    grid = [base.replace(critic_lr=jnp.float32(0), autoencoder_lr=jnp.float32(0)),
            base.replace(critic_lr=jnp.float32(0), autoencoder_lr=jnp.float32(1e-3)),
            default_hyperparams()]
    hparams = jax.tree.map(lambda *xs: jnp.stack(xs), *grid)
    keys = jax.random.split(jax.random.PRNGKey(0), 3)
    state0 = jit(jax.vmap(agent.init))(keys, hparams)

    obs = {"pixels": _pixels((3, B) + IMAGE, 1), "robot": jnp.ones((3, B, R))}
    next_obs = {"pixels": _pixels((3, B) + IMAGE, 2), "robot": 2 * jnp.ones((3, B, R))}
    scalar = jnp.ones((3, B), jnp.float32)
    flags = jnp.zeros((3, B), bool)
    batch = Transition(obs, 0.5 * jnp.ones((3, B, A)), scalar, scalar, 0 * scalar, flags, flags,
                       next_obs)
    update = jit(jax.vmap(agent.update))
    state, _ = update(state0, batch, hparams, keys)
    state, metrics = update(state, batch, hparams, jax.vmap(jax.random.fold_in, (0, None))(keys, 1))
    assert all(np.all(np.isfinite(np.asarray(v))) for v in metrics.values())
    assert "loss/autoencoder" in metrics and "loss/cost_critic" in metrics

    def run(tree, i):
        return jax.tree.map(lambda x: x[i], tree)

    def part(s, i):
        critic = run(s.critic.params, i)
        return {"cnn": critic["encoder"]["cnn"], "robot": critic["encoder"]["robot_encoder"],
                "projection": critic["head"]["params"]["projection"],
                "q_heads": critic["head"]["params"]["q_heads"],
                "decoder": run(s.autoencoder.decoder, i), "actor": run(s.actor.params, i),
                "target_encoder": run(s.critic_target["encoder"], i)}

    before, after = [part(state0, i) for i in range(3)], [part(state, i) for i in range(3)]
    # Exact for the online parameters; the target's polyak average of two equal values may
    # round by an ulp.
    moved = [{k: _changed(before[i][k], after[i][k], 1e-6 if k.startswith("target") else 0.0)
              for k in before[i]} for i in range(3)]
    assert moved[0] == {"cnn": False, "robot": False, "projection": False, "q_heads": False,
                        "decoder": False, "actor": True, "target_encoder": False}
    # The target encoder follows the AE-trained CNN from the second update on (step 4
    # polyaks the online encoder before step 5 trains it).
    assert moved[1] == {"cnn": True, "robot": False, "projection": True, "q_heads": False,
                        "decoder": True, "actor": True, "target_encoder": True}
    assert all(moved[2].values()), moved[2]
