"""Pixel SAC agents as pure functions: plain pixel SAC, DrQ and SAC-AE (SPEC B, C.1-C.3).

``make_pixel_sac(config)`` closes over the static :class:`PixelSACConfig`
(:mod:`jaxsafe.algos.pixel_types`) and returns a :class:`jaxsafe.algos.common.Agent` (the same ``init``/``update``/``act``/``eval_act``
interface as state SAC, so the loop, evaluation, sweeps and checkpoints are unchanged).
The three thesis agents are configurations of it:

- ``sac`` on pixels: no augmentation, no autoencoder;
- ``drq`` (:func:`make_drq`): random crops, K = 2 target views, M = 2 Q views (the views,
  targets and multi-view losses: :mod:`jaxsafe.algos.drq`);
- ``sac_ae`` (:func:`make_sac_ae`): a reconstruction step on the critic encoder after
  every update (its loss, state and step: :mod:`jaxsafe.algos.sac_ae`).

Observations are dicts ``{"pixels": uint8[..., H, W, C], "robot": float32[..., R]}``
(``C = 3k``, the channels-last frame stack of :mod:`jaxsafe.envs.pixels`; ``robot``
only read when ``robot_dim > 0``; other keys are ignored).

Parameters and who trains them (SPEC C.1, C.3, H.4):

- ``critic.params = {"encoder": {"cnn", "robot_encoder"}, "head": ...}``: the *shared*
  encoder (SharedCNN and RobotEncoder) lives with the reward critic and is trained
  **only** by the reward-critic loss (and the SAC-AE loss). The actor and the cost
  critic read it through ``stop_gradient`` (the thesis' claim in §4.3; jaxrl2's
  ``PixelMultiplexer(stop_gradient=True)``).
- Every network owns its projection head (``projection`` inside ``actor.params``,
  ``critic.params["head"]``, ``cost_critic.params``), trained by its own loss.
- ``critic_target = {"encoder": ..., "head": ...}``: the target encoder (the targets'
  own CNN and robot-encoder copy, polyak with ``encoder_tau``) and the target critic head
  (projection with ``encoder_tau``, Q heads with ``critic_tau``).
  ``cost_critic_target`` holds only the target cost head; it reads the *same* target
  encoder. In the original the two targets own one CNN copy each, but both copies start
  from the shared CNN and follow it with the same ``encoder_tau``, so they are identical
  at every step: one copy is exact and saves a target-CNN forward pass.

Deviations from the original code (SPEC H.4, H.5), deliberate:

- DrQ's cost critic: the original's augmented branch (``obs_aug``) calls the shared CNN
  with ``detach=False``, so the cost loss trains the CNN; here it never does.
- The original's RobotEncoder is trained by the actor, critic *and* cost-critic losses
  (three Adam optimisers); here it is part of the shared encoder (reward critic only).
  No switch reproduces this.
- DrQ + robot: the original's second target (y_aug) uses an augmented copy of the
  *current* obs (image and robot vector) instead of ``next_obs``. Off by default;
  ``reproduce_drq_robot_bug=True`` reproduces it (no effect without a robot vector or
  with K = 1).

One ``update`` is one gradient step in the order of SPEC C.2: (0) augment, (1) cost
critic, (2) reward critic, (3) actor + temperature (+ Lagrange multiplier) on the first
obs view and the *updated* encoder, (4) soft target updates, (5) SAC-AE step. The
frequencies work as in :mod:`jaxsafe.algos.sac` (a skipped step is computed and
discarded with ``jnp.where``). Computations shared between steps (the online and target
CNN on the next-state views, the CNN on the obs views before the critic step) appear
once per step in the jaxpr; XLA's common-subexpression elimination merges them.

Cost modes are those of state SAC (:mod:`jaxsafe.algos.sac`), ``per_run`` included
(``jaxsafe.train --pixels --sweep.cost``): the training reward, actor loss, multiplier
and evaluation action come from the helpers both agents share
(:mod:`jaxsafe.algos.common`). Every mode splits the init and update keys the same way,
so a ``per_run`` run configured as mode M matches the dedicated mode-M agent up to float
rounding (``tests/algos/test_pixel_per_run.py``).

Shapes use ``B`` batch, ``H``/``W``/``C`` image axes, ``R`` robot dims, ``D`` CNN
features, ``A`` action dims, ``K``/``M`` target/Q views, ``N`` safety candidates.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping

import jax
import jax.numpy as jnp

from jaxsafe import networks as nets
from jaxsafe import pixel_networks
from jaxsafe.algos import drq, sac_ae, safety
from jaxsafe.algos.common import (
    COST_CRITIC_METRICS,
    REWARD_CRITIC_METRICS,
    ActorAux,
    Agent,
    actor_objective,
    apply_actor_step,
    apply_critic_step,
    apply_target_step,
    cost_scale_at,
    eval_action,
    imitation_loss,
    imitation_target,
    init_learner,
    make_adam,
    make_alpha_loss,
    obs_pixels,
    obs_robot,
    polyak_update,
    soft_update,
    target_taus,
    training_reward,
)
from jaxsafe.algos.drq import PixelViews, make_views
from jaxsafe.algos.hyperparams import PixelSACHyperparams
from jaxsafe.algos.pixel_types import AUGMENTATIONS, PixelAgentState, PixelLosses, PixelSACConfig
from jaxsafe.types import Metrics, Params, PRNGKey, Transition


def make_pixel_sac(config: PixelSACConfig) -> Agent:
    """Builds the pure pixel-agent functions for a static config.

    Args:
        config: the :class:`PixelSACConfig`.

    Returns:
        A :class:`jaxsafe.algos.common.Agent` whose ``networks`` are
        :class:`jaxsafe.pixel_networks.PixelSACNetworks` and ``losses`` :class:`PixelLosses`.
    """
    networks = pixel_networks.make_pixel_sac_networks(
        config.image_shape,
        config.robot_dim,
        config.action_dim,
        preset=config.network,
        feature_dim=config.feature_dim,
        hidden_dims=config.hidden_dims,
        robot_hidden_dims=config.robot_hidden_dims,
        cnn_layers=config.cnn_layers,
        cnn_filters=config.cnn_filters,
        cnn_dtype=config.cnn_dtype,
        cnn_conv=config.cnn_conv,
    )
    encode = networks.encoder.apply
    actor_apply = networks.actor.apply
    critic_apply = networks.critic.apply
    use_cost_critic = config.use_cost_critic
    target_entropy = config.target_entropy

    actor_tx = make_adam(0.9, config.flat_optimizer)
    critic_tx = make_adam(0.9, config.flat_optimizer)
    cost_critic_tx = make_adam(0.9, config.flat_optimizer)
    alpha_tx = make_adam(0.5, config.flat_optimizer)
    autoencoder_tx = make_adam(0.9, config.flat_optimizer)

    def encode_views(encoder_params: Params, views: PixelViews):
        return encode(encoder_params, views.pixels, views.robot)

    def next_actions(encoder_params, actor_params, next_views: PixelViews, key):
        """a'_k ~ pi(.|s'_k) for every view, with the online encoder detached."""
        features, robot_features = jax.lax.stop_gradient(encode_views(encoder_params, next_views))
        mu, log_std = actor_apply(actor_params, features, robot_features)
        return nets.sample_tanh_gaussian(mu, log_std, key)

    def views_action(action: jax.Array, views: PixelViews) -> jax.Array:
        return jnp.broadcast_to(action, views.pixels.shape[:1] + action.shape)

    # Loss functions (pure; exposed as Agent.losses).

    def critic_loss(
        critic_params,
        critic_target_params,
        actor_params,
        alpha,
        obs_views,
        next_views,
        action,
        reward,
        not_done,
        gamma,
        key,
    ):
        """DrQ / SAC critic loss: ``sum_m twin_MSE(Q(o_m, a), mean_k y_k)`` (SPEC C.2)."""
        next_action, next_log_prob = next_actions(
            critic_params["encoder"], actor_params, next_views, key
        )
        target_features = encode_views(critic_target_params["encoder"], next_views)
        next_q = critic_apply(critic_target_params["head"], *target_features, next_action)
        target = drq.drq_target(reward, not_done, next_q, next_log_prob, alpha=alpha, gamma=gamma)
        features = encode_views(critic_params["encoder"], obs_views)
        q = critic_apply(critic_params["head"], *features, views_action(action, obs_views))
        return drq.multi_view_twin_mse(q, target), {"q": q, "target": target}

    def cost_critic_loss(
        cost_params,
        cost_target_params,
        critic_params,
        critic_target_params,
        actor_params,
        alpha,
        obs_views,
        next_views,
        action,
        cost,
        terminated,
        gamma,
        key,
    ):
        """Cost-critic loss, target eq. 4.4 averaged over K views (SPEC C.3)."""
        next_action, next_log_prob = next_actions(
            critic_params["encoder"], actor_params, next_views, key
        )
        target_features = encode_views(critic_target_params["encoder"], next_views)
        next_cost_q = critic_apply(cost_target_params, *target_features, next_action)
        target = drq.drq_cost_target(
            cost,
            terminated,
            next_cost_q,
            next_log_prob,
            alpha=alpha,
            gamma=gamma,
            entropy_in_cost_target=config.entropy_in_cost_target,
        )
        # The shared encoder is the reward critic's: read, never trained here (SPEC H.4).
        features = jax.lax.stop_gradient(encode_views(critic_params["encoder"], obs_views))
        cost_q = critic_apply(cost_params, *features, views_action(action, obs_views))
        return drq.multi_view_twin_mse(cost_q, target), {"q": cost_q, "target": target}

    def actor_loss(
        actor_params,
        critic_params,
        cost_critic_params,
        alpha,
        multiplier,
        pixels,
        robot,
        key,
        cost_scale=1.0,
        imitation=None,
    ):
        """``mean(a log pi - min Q (+ max QC | + lambda max QC))`` on detached features,
        plus the teacher-imitation term with an ``imitation`` target
        (:func:`jaxsafe.algos.common.imitation_loss`)."""
        features, robot_features = jax.lax.stop_gradient(
            encode(critic_params["encoder"], pixels, robot)
        )
        mu, log_std = actor_apply(actor_params, features, robot_features)
        action, log_prob = nets.sample_tanh_gaussian(mu, log_std, key)
        q_pi = jnp.min(critic_apply(critic_params["head"], features, robot_features, action), 0)
        if use_cost_critic:
            cost_q_pi = jnp.max(
                critic_apply(cost_critic_params, features, robot_features, action), axis=0
            )
        else:
            cost_q_pi = jnp.zeros_like(q_pi)
        loss = actor_objective(config, alpha, log_prob, q_pi, cost_q_pi, multiplier, cost_scale)
        error = None
        if imitation is not None:
            term, error = imitation_loss(mu, q_pi, imitation)
            loss = loss + term
        aux = ActorAux(log_prob=log_prob, q_pi=q_pi, cost_q_pi=cost_q_pi, imitation_error=error)
        return loss, jax.tree.map(jax.lax.stop_gradient, aux)

    alpha_loss = make_alpha_loss(target_entropy)
    autoencoder_loss = sac_ae.make_autoencoder_loss(config, networks)

    losses = PixelLosses(
        critic=critic_loss,
        cost_critic=cost_critic_loss,
        actor=actor_loss,
        alpha=alpha_loss,
        autoencoder=autoencoder_loss,
    )

    # Agent functions.

    def init(key: PRNGKey, hparams: PixelSACHyperparams) -> PixelAgentState:
        """Fresh agent state; the targets start equal to their online networks.

        Args:
            key: PRNG key, split into encoder, actor, critic, cost-critic and decoder init
                keys (all five in every configuration).
            hparams: learning rates, init temperature, init multiplier.
        """
        key_encoder, key_actor, key_critic, key_cost, key_decoder = jax.random.split(key, 5)
        critic_params = {
            "encoder": networks.encoder.init(key_encoder),
            "head": networks.critic.init(key_critic),
        }
        if use_cost_critic:
            cost_params = networks.critic.init(key_cost)
            cost_critic = init_learner(cost_critic_tx, cost_params, hparams.critic_lr)
            cost_critic_target = jax.tree.map(jnp.copy, cost_params)
        else:
            cost_critic, cost_critic_target = None, None
        autoencoder = None
        if config.autoencoder:
            autoencoder = sac_ae.init_autoencoder(
                autoencoder_tx, networks, critic_params, key_decoder, hparams.autoencoder_lr
            )
        log_alpha = jnp.log(jnp.asarray(hparams.init_temperature, jnp.float32))
        return PixelAgentState(
            actor=init_learner(actor_tx, networks.actor.init(key_actor), hparams.actor_lr),
            critic=init_learner(critic_tx, critic_params, hparams.critic_lr),
            critic_target=jax.tree.map(jnp.copy, critic_params),
            cost_critic=cost_critic,
            cost_critic_target=cost_critic_target,
            log_alpha=init_learner(alpha_tx, log_alpha, hparams.alpha_lr),
            lagrange=safety.init_lagrange(hparams.init_lagrange) if config.use_lagrange else None,
            autoencoder=autoencoder,
            update_step=jnp.zeros((), jnp.int32),
        )

    def soft_targets(state: PixelAgentState, critic, cost_critic, hparams):
        """Step 4: ``(critic_target, cost_critic_target)`` after the soft updates."""
        critic_target = {
            "encoder": soft_update(
                hparams.encoder_tau, critic.params["encoder"], state.critic_target["encoder"]
            ),
            "head": polyak_update(
                critic.params["head"], state.critic_target["head"], **target_taus(hparams)
            ),
        }
        return apply_target_step(config, state, critic_target, cost_critic, hparams, use_cost_critic)

    def update(
        state: PixelAgentState, batch: Transition, hparams: PixelSACHyperparams, key: PRNGKey
    ) -> tuple[PixelAgentState, Metrics]:
        """One gradient step (augment, cost critic, critic, actor + alpha, targets, AE).

        Args:
            state: the agent state.
            batch: a :class:`Transition` with leaves ``[B, ...]``; ``obs`` / ``next_obs``
                are dicts with ``pixels`` uint8[B, H, W, C] (and ``robot`` float32[B, R]),
                as stored (un-augmented).
            hparams: the run's :class:`PixelSACHyperparams`.
            key: PRNG key, split as ``key_augment, key_cost_critic, key_critic,
                key_actor, key_autoencoder``.

        Returns:
            ``(new_state, metrics)``: float32 scalars ``loss/*`` and ``train/*``.
        """
        key_augment, key_cost_critic, key_critic, key_actor, key_ae = jax.random.split(key, 5)
        obs_views, next_views = make_views(config, batch, key_augment)
        alpha = jax.lax.stop_gradient(state.alpha)
        not_done = 1.0 - batch.terminated.astype(jnp.float32)
        action = batch.action.astype(jnp.float32)
        metrics: dict[str, jax.Array] = {}
        cost_scale = cost_scale_at(hparams, state.update_step)
        if config.cost_mode != "none":
            metrics["train/cost_scale"] = cost_scale

        # 1. Cost critic (reads the pre-update encoder, like the reward critic).
        cost_critic = state.cost_critic
        if use_cost_critic:
            cost_critic = apply_critic_step(
                cost_critic_tx,
                cost_critic,
                cost_critic_loss,
                (
                    state.cost_critic_target,
                    state.critic.params,
                    state.critic_target,
                    state.actor.params,
                    alpha * hparams.cost_entropy,  # the entropy term's weight
                    obs_views,
                    next_views,
                    action,
                    batch.cost.astype(jnp.float32),
                    batch.terminated,
                    hparams.gamma,
                    key_cost_critic,
                ),
                hparams.critic_lr,
                metric_names=COST_CRITIC_METRICS,
                metrics=metrics,
            )
            metrics["train/cost_mean"] = jnp.mean(batch.cost.astype(jnp.float32))

        # 2. Reward critic (trains the shared encoder).
        reward = training_reward(config, batch, hparams, cost_scale)
        critic = apply_critic_step(
            critic_tx,
            state.critic,
            critic_loss,
            (
                state.critic_target,
                state.actor.params,
                alpha,
                obs_views,
                next_views,
                action,
                reward,
                not_done,
                hparams.gamma,
                key_critic,
            ),
            hparams.critic_lr,
            metric_names=REWARD_CRITIC_METRICS,
            metrics=metrics,
        )
        metrics["train/reward_mean"] = jnp.mean(reward)

        # 3. Actor, temperature (and Lagrange multiplier) on the first obs view.
        multiplier = (
            state.lagrange.multiplier if state.lagrange is not None else jnp.zeros((), jnp.float32)
        )
        (loss, actor_aux), grads = jax.value_and_grad(actor_loss, has_aux=True)(
            state.actor.params,
            critic.params,
            cost_critic.params if cost_critic is not None else None,
            alpha,
            jax.lax.stop_gradient(multiplier),
            obs_views.pixels[0],
            None if obs_views.robot is None else obs_views.robot[0],
            key_actor,
            cost_scale,
            imitation_target(batch, hparams),
        )
        actor, log_alpha, lagrange = apply_actor_step(
            config,
            state,
            actor_tx=actor_tx,
            alpha_tx=alpha_tx,
            alpha_loss=alpha_loss,
            grads=grads,
            loss=loss,
            actor_aux=actor_aux,
            alpha=alpha,
            hparams=hparams,
            use_cost_critic=use_cost_critic,
            metrics=metrics,
        )
        # 4. Soft target updates: encoder and projections encoder_tau, Q heads critic_tau.
        critic_target, cost_critic_target = soft_targets(state, critic, cost_critic, hparams)

        # 5. SAC-AE: the critic encoder + decoder, own Adam, un-augmented obs.
        autoencoder = state.autoencoder
        if config.autoencoder:
            critic, autoencoder = sac_ae.autoencoder_step(
                config,
                autoencoder_tx,
                autoencoder_loss,
                state.update_step,
                critic,
                autoencoder,
                obs_pixels(config, batch.obs),
                key_ae,
                hparams.autoencoder_lr,
                metrics,
            )

        new_state = PixelAgentState(
            actor=actor,
            critic=critic,
            critic_target=critic_target,
            cost_critic=cost_critic,
            cost_critic_target=cost_critic_target,
            log_alpha=log_alpha,
            lagrange=lagrange,
            autoencoder=autoencoder,
            update_step=state.update_step + 1,
        )
        return new_state, {k: jnp.asarray(v, jnp.float32) for k, v in metrics.items()}

    def features(state: PixelAgentState, obs: Mapping[str, jax.Array]):
        return encode(
            state.critic.params["encoder"], obs_pixels(config, obs), obs_robot(config, obs)
        )

    def act(
        state: PixelAgentState,
        obs: Mapping[str, jax.Array],
        key: PRNGKey,
        deterministic: bool = False,
    ) -> jax.Array:
        """Exploration / deterministic action from un-augmented pixels.

        Args:
            state: the agent state.
            obs: ``{"pixels": uint8[..., H, W, C], "robot": float32[..., R]}``.
            key: PRNG key (unused when deterministic).
            deterministic: static; ``tanh(mu)`` if True, else a tanh-Gaussian sample.

        Returns:
            float32[..., A].
        """
        mu, log_std = actor_apply(state.actor.params, *features(state, obs))
        if deterministic:
            return jnp.tanh(mu)
        action, _ = nets.sample_tanh_gaussian(mu, log_std, key)
        return action

    def _select_one(state, image_features, robot_features, key, threshold):
        n = config.safety_eval_samples
        image_features = jnp.broadcast_to(image_features, (n,) + image_features.shape)
        if robot_features is not None:
            robot_features = jnp.broadcast_to(robot_features, (n,) + robot_features.shape)
        mu, log_std = actor_apply(state.actor.params, image_features, robot_features)
        actions, _ = nets.sample_tanh_gaussian(mu, log_std, key)
        q = jnp.min(
            critic_apply(state.critic.params["head"], image_features, robot_features, actions), 0
        )
        cost_q = jnp.max(
            critic_apply(state.cost_critic.params, image_features, robot_features, actions), 0
        )
        return safety.select_low_cost_action(actions, q, cost_q, threshold)

    def eval_act(
        state: PixelAgentState,
        obs: Mapping[str, jax.Array],
        key: PRNGKey,
        hparams: PixelSACHyperparams,
    ) -> jax.Array:
        """Evaluation action: ``tanh(mu)``, or the safety-evaluation selector (SPEC C.3)
        for ``safety_evaluation`` and the ``per_run`` runs with ``safety_selector = 1``
        (:func:`jaxsafe.algos.common.eval_action`).

        The encoder runs once per observation; its features are shared by the N
        candidates. Shapes: ``obs [...] -> float32[..., A]``.
        """

        def select() -> jax.Array:
            image_features, robot_features = features(state, obs)
            lead = image_features.shape[:-1]
            flat_image = image_features.reshape((-1, image_features.shape[-1]))
            flat_robot = (
                None
                if robot_features is None
                else robot_features.reshape((-1, robot_features.shape[-1]))
            )
            keys = jax.random.split(key, flat_image.shape[0])
            actions = jax.vmap(_select_one, in_axes=(None, 0, 0, 0, None))(
                state, flat_image, flat_robot, keys, hparams.safety_threshold
            )
            return actions.reshape(lead + (config.action_dim,))

        return eval_action(config, hparams, lambda: act(state, obs, key, True), select)

    return Agent(
        init=init,
        update=update,
        act=act,
        eval_act=eval_act,
        networks=networks,
        losses=losses,
        config=config,
    )


def make_drq(config: PixelSACConfig) -> Agent:
    """The DrQ agent (:mod:`jaxsafe.algos.drq`): :func:`make_pixel_sac` with crops.

    ``config.augmentation`` is forced to ``"crop"``; K and M are taken from the config
    (``PixelSACConfig.drq()`` gives the thesis' K = M = 2, pad 4).
    """
    return make_pixel_sac(dataclasses.replace(config, augmentation="crop"))


def make_sac_ae(config: PixelSACConfig) -> Agent:
    """The SAC-AE agent (:mod:`jaxsafe.algos.sac_ae`): :func:`make_pixel_sac` with the
    autoencoder step.

    ``config.autoencoder`` is forced on; no augmentation (``augmentation="none"``).
    """
    return make_pixel_sac(
        dataclasses.replace(
            config,
            autoencoder=True,
            augmentation="none",
            target_augmentations=1,
            q_augmentations=1,
        )
    )


__all__ = [
    "AUGMENTATIONS",
    "PixelAgentState",
    "PixelLosses",
    "PixelSACConfig",
    "make_drq",
    "make_pixel_sac",
    "make_sac_ae",
]
