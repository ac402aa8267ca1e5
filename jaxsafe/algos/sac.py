"""State SAC with the thesis' safety variants, as pure functions (SPEC C.1-C.3).

``make_sac(config)`` closes over the static :class:`SACConfig`
(:mod:`jaxsafe.algos.sac_types`) and returns an
:class:`~jaxsafe.algos.common.Agent` of pure functions (the update steps it shares with
the pixel agents are in :mod:`jaxsafe.algos.common`). Everything that may be swept
(learning rates, discount, taus, temperatures, safety weights and limits) lives in the
traced :class:`~jaxsafe.algos.hyperparams.SACHyperparams` pytree, so
``jax.vmap(agent.init)(keys, hparams)`` and a vmapped ``agent.update`` run many seeds /
hyperparameter settings at once.

One ``update`` is one gradient step in the order of SPEC C.2:

1. cost critic (cost modes ``safety_training``, ``safety_evaluation``,
   ``lagrangian``), target eq. 4.4;
2. reward critic;
3. actor and temperature (+ Lagrange multiplier), if
   ``update_step % actor_update_freq == 0``; the actor loss reads the critics
   *after* steps 1-2, the temperature loss reuses the actor step's ``log pi``;
4. soft target updates, if ``update_step % target_update_freq == 0``: the Q
   heads with ``critic_tau``, the projection heads with ``encoder_tau``.

``update_step`` counts gradient updates (the original counts env steps; with
both frequencies 1, as in every thesis experiment, this makes no difference).
When a frequency is > 1 the skipped step is still computed and discarded with a
``jnp.where`` (so its loss is still reported in the metrics).

Cost modes (:data:`jaxsafe.algos.hyperparams.COST_MODES`):

* ``none``: plain SAC, no cost critic.
* ``reward``: train on ``reward_weight * r - cost_weight * c`` (eq. 4.1).
* ``safety_training``: actor loss ``alpha log pi + max QC - min Q`` (weight 1).
* ``safety_evaluation``: actor unchanged; ``eval_act`` picks among
  ``safety_eval_samples`` stochastic candidates with the cost critic.
* ``lagrangian`` (jaxsafe extension, not in the thesis): actor loss
  ``alpha log pi - min Q + lambda max QC``, *unnormalised* by default
  (``lagrange_normalize=True`` divides the loss by ``1 + lambda``); ``lambda``
  follows :func:`jaxsafe.algos.safety.lagrange_update`, so ``cost_limit`` is in
  discounted cost-value units. Since the original cost target contains the
  entropy term, consider ``entropy_in_cost_target=False`` with this mode.
* ``per_run`` (``PER_RUN``): one program that trains runs of *different* cost modes
  side by side (``jaxsafe.train --sweep.cost``). The cost critic and the Lagrange
  multiplier always exist, and traced hyperparameters decide what each run does:
  training reward ``(1 - s) r + s (reward_weight r - cost_weight c)`` with
  ``s = cost_shaping``; actor loss ``alpha log pi - min Q + lambda max QC`` (never
  normalised) with ``lambda`` the multiplier (fixed when ``lagrange_lr = 0``); the
  evaluation action is the safety-evaluation selector where ``safety_selector = 1``,
  else ``tanh(mu)``. ``hyperparams.COST_MODE_HYPERPARAMS`` gives the values that make a run
  behave like each of the other modes (``safety_training``: ``lambda`` fixed at 1;
  ``none``/``reward``/``safety_evaluation``: fixed at 0; ``lagrangian``: its own
  ``init_lagrange``/``lagrange_lr``); such a run matches the dedicated program of
  that mode up to float rounding, because every mode splits the init and update
  keys the same way (``tests/algos/test_sac_per_run.py``). The pixel agents
  (:mod:`jaxsafe.algos.pixel_sac`) have the same mode, from the same shared helpers.

Options of the parallel off-policy recipe (static ``SACConfig`` fields; their defaults
are the agent above): ``layer_norm=False`` drops the LayerNorms of the networks;
``obs_norm`` feeds every network the observation normalised with running statistics
(``AgentState.obs_norm``, :mod:`jaxsafe.normalization`), which the training loop updates
from the collected observations through ``Agent.observe`` and which ``update`` (obs and
next_obs alike), ``act`` and ``eval_act`` only read; ``num_atoms > 0`` makes the reward
critic categorical (C51, :mod:`jaxsafe.algos.distributional`) while the cost critic stays
scalar.

Shapes use ``B`` batch, ``O`` observation dims, ``A`` action dims, ``N``
safety-evaluation candidates and ``...`` any leading axes.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from jaxsafe import networks as nets
from jaxsafe import normalization
from jaxsafe.algos import distributional, safety
from jaxsafe.algos.common import (
    COST_CRITIC_METRICS,
    REWARD_CRITIC_METRICS,
    ActorAux,
    Agent,
    actor_objective,
    apply_actor_step,
    apply_critic_step,
    apply_target_step,
    as_flat_obs,
    cost_scale_at,
    eval_action,
    imitation_loss,
    imitation_target,
    init_learner,
    make_adam,
    make_alpha_loss,
    polyak_update,
    target_taus,
    training_reward,
)
from jaxsafe.algos.hyperparams import SACHyperparams
from jaxsafe.algos.sac_types import AgentState, SACConfig, SACLosses
from jaxsafe.types import Metrics, Params, PRNGKey, Transition


def make_sac(config: SACConfig) -> Agent:
    """Builds the pure SAC agent functions for a static config.

    Args:
        config: the :class:`SACConfig`.

    Returns:
        An :class:`Agent`.
    """
    networks = nets.make_sac_networks(
        config.obs_dim,
        config.action_dim,
        preset=config.network,
        feature_dim=config.feature_dim,
        hidden_dims=config.hidden_dims,
        layer_norm=config.layer_norm,
        num_atoms=config.num_atoms,
    )
    actor_apply = networks.actor.apply
    critic_apply = networks.critic.apply
    cost_critic_apply = networks.cost_critic.apply
    use_cost_critic = config.use_cost_critic
    target_entropy = config.target_entropy
    num_atoms, v_min, v_max = config.num_atoms, config.v_min, config.v_max

    def q_values(critic_params: Params, obs: jax.Array, action: jax.Array) -> jax.Array:
        """``[2, ...]`` Q values of the reward critic (expected values if categorical)."""
        out = critic_apply(critic_params, obs, action)
        return out if num_atoms == 0 else distributional.mean_value(out, v_min, v_max)

    def normalize_obs(obs_norm, obs: jax.Array) -> jax.Array:
        """The network input: ``obs`` itself, or normalised with the running statistics."""
        if not config.obs_norm:
            return obs
        return normalization.normalize(
            obs_norm, obs, clip=config.obs_norm_clip, eps=config.obs_norm_eps
        )

    actor_tx = make_adam(0.9, config.flat_optimizer)
    critic_tx = make_adam(0.9, config.flat_optimizer)
    cost_critic_tx = make_adam(0.9, config.flat_optimizer)
    alpha_tx = make_adam(0.5, config.flat_optimizer)

    def sample_action(
        actor_params: Params, obs: jax.Array, key: PRNGKey
    ) -> tuple[jax.Array, jax.Array]:
        mu, log_std = actor_apply(actor_params, obs)
        return nets.sample_tanh_gaussian(mu, log_std, key)

    # Loss functions (pure; exposed as Agent.losses).

    def critic_loss(
        critic_params, critic_target_params, actor_params, alpha, batch, reward, gamma, key
    ):
        """Twin reward-critic loss (SPEC C.2), ``y = r + g (1-d)(min Q' - a log pi')``.

        Categorical critic (``num_atoms > 0``): the cross-entropy to the projection of
        ``r + g (1-d)(z - a log pi')`` of the target head with the smaller mean
        (:func:`jaxsafe.algos.distributional.categorical_critic_loss`); ``aux`` has the
        expected values.
        """
        next_action, next_log_prob = sample_action(actor_params, batch.next_obs, key)
        if num_atoms > 0:
            return distributional.categorical_critic_loss(
                critic_apply,
                critic_params,
                critic_target_params,
                batch,
                reward,
                gamma,
                alpha,
                next_action,
                next_log_prob,
                v_min=config.v_min,
                v_max=config.v_max,
                num_atoms=num_atoms,
            )
        next_q = jnp.min(critic_apply(critic_target_params, batch.next_obs, next_action), axis=0)
        not_done = 1.0 - batch.terminated.astype(jnp.float32)
        target = reward + gamma * not_done * (next_q - alpha * next_log_prob)
        target = jax.lax.stop_gradient(target)
        q = critic_apply(critic_params, batch.obs, batch.action)
        return safety.twin_mse(q, target), {"q": q, "target": target}

    def cost_critic_loss(cost_params, cost_target_params, actor_params, alpha, batch, gamma, key):
        """Twin cost-critic loss, target eq. 4.4 (SPEC C.3)."""
        next_action, next_log_prob = sample_action(actor_params, batch.next_obs, key)
        next_cost_q = cost_critic_apply(cost_target_params, batch.next_obs, next_action)
        target = safety.cost_critic_target(
            batch.cost.astype(jnp.float32),
            batch.terminated,
            next_cost_q,
            next_log_prob,
            alpha=alpha,
            gamma=gamma,
            entropy_in_cost_target=config.entropy_in_cost_target,
        )
        cost_q = cost_critic_apply(cost_params, batch.obs, batch.action)
        return safety.twin_mse(cost_q, target), {"q": cost_q, "target": target}

    def actor_loss(
        actor_params,
        critic_params,
        cost_critic_params,
        alpha,
        multiplier,
        obs,
        key,
        cost_scale=1.0,
        imitation=None,
    ):
        """``mean(a log pi - min Q (+ max QC | + lambda max QC))`` (SPEC C.2/C.3).

        ``+ max QC`` for ``safety_training``, ``+ lambda max QC`` for ``lagrangian``
        (optionally over ``1 + lambda``) and ``per_run`` (never normalised), the cost
        term times ``cost_scale`` (:func:`cost_scale_at`); plus the teacher-imitation term
        with an ``imitation`` target (:func:`jaxsafe.algos.common.imitation_loss`).
        """
        mu, log_std = actor_apply(actor_params, obs)
        action, log_prob = nets.sample_tanh_gaussian(mu, log_std, key)
        q_pi = jnp.min(q_values(critic_params, obs, action), axis=0)
        if use_cost_critic:
            cost_q_pi = jnp.max(cost_critic_apply(cost_critic_params, obs, action), axis=0)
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

    losses = SACLosses(
        critic=critic_loss, cost_critic=cost_critic_loss, actor=actor_loss, alpha=alpha_loss
    )

    # Agent functions.

    def init(key: PRNGKey, hparams: SACHyperparams) -> AgentState:
        """Fresh agent state; targets start equal to their online networks.

        Args:
            key: PRNG key (split into actor, critic and cost-critic init keys; the
                cost-critic key is split in every mode so that the actor and
                critic init do not depend on the cost mode).
            hparams: the run's hyperparameters (learning rates, init temperature,
                init multiplier).

        Returns:
            The :class:`AgentState`.
        """
        key_actor, key_critic, key_cost_critic = jax.random.split(key, 3)
        actor_params = networks.actor.init(key_actor)
        critic_params = networks.critic.init(key_critic)
        if use_cost_critic:
            cost_params = networks.cost_critic.init(key_cost_critic)
            cost_critic = init_learner(cost_critic_tx, cost_params, hparams.critic_lr)
            cost_critic_target = jax.tree.map(jnp.copy, cost_params)
        else:
            cost_critic, cost_critic_target = None, None
        log_alpha = jnp.log(jnp.asarray(hparams.init_temperature, jnp.float32))
        lagrange = safety.init_lagrange(hparams.init_lagrange) if config.use_lagrange else None
        return AgentState(
            actor=init_learner(actor_tx, actor_params, hparams.actor_lr),
            critic=init_learner(critic_tx, critic_params, hparams.critic_lr),
            critic_target=jax.tree.map(jnp.copy, critic_params),
            cost_critic=cost_critic,
            cost_critic_target=cost_critic_target,
            log_alpha=init_learner(alpha_tx, log_alpha, hparams.alpha_lr),
            lagrange=lagrange,
            update_step=jnp.zeros((), jnp.int32),
            obs_norm=normalization.init_stats(config.obs_dim) if config.obs_norm else None,
        )

    def _check_batch(batch: Transition) -> None:
        if batch.obs.shape[-1] != config.obs_dim or batch.action.shape[-1] != config.action_dim:
            raise ValueError(
                f"batch obs/action have trailing dims {batch.obs.shape[-1]}/{batch.action.shape[-1]}, "
                f"but SACConfig has obs_dim={config.obs_dim}, action_dim={config.action_dim}"
            )

    def update(
        state: AgentState, batch: Transition, hparams: SACHyperparams, key: PRNGKey
    ) -> tuple[AgentState, Metrics]:
        """One SAC gradient step (cost critic, critic, actor + alpha, targets).

        Args:
            state: the agent state.
            batch: a :class:`Transition` with leaves ``[B, ...]``; ``obs`` and
                ``next_obs`` are float32[B, O] or env obs dicts (flattened with
                ``flatten_obs``). ``truncated`` is unused: bootstrapping stops
                only at ``terminated`` (SPEC H.19). An n-step batch
                (:mod:`jaxsafe.her`) carries ``discount`` float32[B], which replaces
                ``gamma`` in the reward and cost critic targets.
            hparams: the run's hyperparameters.
            key: PRNG key, split as ``key_cost_critic, key_critic, key_actor``.

        Returns:
            ``(new_state, metrics)``; metrics are float32 scalars keyed
            ``loss/*`` and ``train/*``.
        """
        batch = batch._replace(obs=as_flat_obs(batch.obs), next_obs=as_flat_obs(batch.next_obs))
        _check_batch(batch)
        if config.obs_norm:  # obs and next_obs (and so the targets) share the statistics
            batch = batch._replace(
                obs=normalize_obs(state.obs_norm, batch.obs),
                next_obs=normalize_obs(state.obs_norm, batch.next_obs),
            )
        key_cost_critic, key_critic, key_actor = jax.random.split(key, 3)
        alpha = jax.lax.stop_gradient(state.alpha)
        metrics: dict[str, jax.Array] = {}
        cost_scale = cost_scale_at(hparams, state.update_step)
        if config.cost_mode != "none":
            metrics["train/cost_scale"] = cost_scale
        # n-step batches (jaxsafe.her) carry each sample's bootstrap discount gamma^n.
        gamma = hparams.gamma if batch.discount is None else batch.discount.astype(jnp.float32)

        # 1. Cost critic.
        with jax.named_scope("cost_critic_update"):
            cost_critic = state.cost_critic
            if use_cost_critic:
                cost_critic = apply_critic_step(
                    cost_critic_tx,
                    cost_critic,
                    cost_critic_loss,
                    (
                        state.cost_critic_target,
                        state.actor.params,
                        alpha * hparams.cost_entropy,  # the entropy term's weight
                        batch,
                        gamma,
                        key_cost_critic,
                    ),
                    hparams.critic_lr,
                    metric_names=COST_CRITIC_METRICS,
                    metrics=metrics,
                )
                metrics["train/cost_mean"] = jnp.mean(batch.cost.astype(jnp.float32))

        # 2. Reward critic.
        with jax.named_scope("critic_update"):
            reward = training_reward(config, batch, hparams, cost_scale)
            critic = apply_critic_step(
                critic_tx,
                state.critic,
                critic_loss,
                (
                    state.critic_target,
                    state.actor.params,
                    alpha,
                    batch,
                    reward,
                    gamma,
                    key_critic,
                ),
                hparams.critic_lr,
                metric_names=REWARD_CRITIC_METRICS,
                metrics=metrics,
            )
            metrics["train/reward_mean"] = jnp.mean(reward)

        # 3. Actor, temperature (and Lagrange multiplier).
        with jax.named_scope("actor_update"):
            multiplier = (
                state.lagrange.multiplier if state.lagrange is not None else jnp.zeros((), jnp.float32)
            )
            (loss, actor_aux), grads = jax.value_and_grad(actor_loss, has_aux=True)(
                state.actor.params,
                critic.params,
                cost_critic.params if cost_critic is not None else None,
                alpha,
                jax.lax.stop_gradient(multiplier),
                batch.obs,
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

        # 4. Soft target updates.
        with jax.named_scope("target_update"):
            critic_target, cost_critic_target = apply_target_step(
                config,
                state,
                polyak_update(critic.params, state.critic_target, **target_taus(hparams)),
                cost_critic,
                hparams,
                use_cost_critic,
            )

        new_state = AgentState(
            actor=actor,
            critic=critic,
            critic_target=critic_target,
            cost_critic=cost_critic,
            cost_critic_target=cost_critic_target,
            log_alpha=log_alpha,
            lagrange=lagrange,
            update_step=state.update_step + 1,
            obs_norm=state.obs_norm,
        )
        metrics = {k: jnp.asarray(v, jnp.float32) for k, v in metrics.items()}
        return new_state, metrics

    def act(
        state: AgentState, obs: jax.Array, key: PRNGKey, deterministic: bool = False
    ) -> jax.Array:
        """Exploration / deterministic action.

        Args:
            state: the agent state.
            obs: float32[..., O] (or an env obs dict, see
                :func:`~jaxsafe.algos.common.as_flat_obs`), raw (normalised here with
                ``obs_norm``).
            key: PRNG key (unused when deterministic).
            deterministic: static; ``tanh(mu)`` if True, else a tanh-Gaussian sample.

        Returns:
            float32[..., A] in [-1, 1] (open interval up to float32 rounding).
        """
        mu, log_std = actor_apply(
            state.actor.params, normalize_obs(state.obs_norm, as_flat_obs(obs))
        )
        if deterministic:
            return jnp.tanh(mu)
        action, _ = nets.sample_tanh_gaussian(mu, log_std, key)
        return action

    def _select_one(
        state: AgentState, obs: jax.Array, key: PRNGKey, threshold: jax.Array
    ) -> jax.Array:
        n = config.safety_eval_samples
        obs_n = jnp.broadcast_to(obs, (n, obs.shape[-1]))  # obs: the network input
        actions, _ = sample_action(state.actor.params, obs_n, key)
        q = jnp.min(q_values(state.critic.params, obs_n, actions), axis=0)
        cost_q = jnp.max(cost_critic_apply(state.cost_critic.params, obs_n, actions), axis=0)
        return safety.select_low_cost_action(actions, q, cost_q, threshold)

    def eval_act(
        state: AgentState, obs: jax.Array, key: PRNGKey, hparams: SACHyperparams
    ) -> jax.Array:
        """Evaluation action (SPEC C.3 / F).

        ``tanh(mu)``, except for ``cost_mode == "safety_evaluation"``: per
        observation, draw ``N = safety_eval_samples`` stochastic candidates and
        apply :func:`jaxsafe.algos.safety.select_low_cost_action` with
        ``delta = hparams.safety_threshold``. ``per_run`` computes both and takes
        the selector's action where ``hparams.safety_selector > 0`` (per run).

        Args:
            state: the agent state.
            obs: float32[..., O].
            key: PRNG key (split per observation for the selector).
            hparams: the run's hyperparameters.

        Returns:
            float32[..., A].
        """
        obs = as_flat_obs(obs)

        def select() -> jax.Array:
            flat_obs = normalize_obs(state.obs_norm, obs.reshape((-1, obs.shape[-1])))
            keys = jax.random.split(key, flat_obs.shape[0])
            actions = jax.vmap(_select_one, in_axes=(None, 0, 0, None))(
                state, flat_obs, keys, hparams.safety_threshold
            )
            return actions.reshape(obs.shape[:-1] + (config.action_dim,))

        return eval_action(config, hparams, lambda: act(state, obs, key, True), select)

    def observe(state: AgentState, obs: jax.Array) -> AgentState:
        """Merges collected observations float32[..., O] (raw) into ``obs_norm``."""
        return state.replace(obs_norm=normalization.update(state.obs_norm, as_flat_obs(obs)))

    def policy_apply(params: Params, obs: jax.Array) -> tuple[jax.Array, jax.Array]:
        """``(mu, log_std)`` of the policy ``params`` (``policy_params``) at raw ``obs``."""
        if not config.obs_norm:
            return actor_apply(params, obs)
        return actor_apply(params["actor"], normalize_obs(params["obs_norm"], obs))

    return Agent(
        init=init,
        update=update,
        act=act,
        eval_act=eval_act,
        networks=networks,
        losses=losses,
        config=config,
        observe=observe if config.obs_norm else None,
        policy_apply=policy_apply,
    )


__all__ = ["AgentState", "SACConfig", "SACLosses", "make_sac"]
