"""State SAC with the thesis' safety variants, as pure functions (SPEC C.1-C.3).

``make_sac(config)`` closes over the static :class:`SACConfig` and returns an
:class:`Agent` of pure functions. Everything that may be swept (learning rates,
discount, taus, temperatures, safety weights and limits) lives in the traced
:class:`SACHyperparams` pytree, so ``jax.vmap(agent.init)(keys, hparams)`` and a
vmapped ``agent.update`` run many seeds / hyperparameter settings at once.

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

Cost modes (``COST_MODES``):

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
  else ``tanh(mu)``. :data:`COST_MODE_HYPERPARAMS` gives the values that make a run
  behave like each of the other modes (``safety_training``: ``lambda`` fixed at 1;
  ``none``/``reward``/``safety_evaluation``: fixed at 0; ``lagrangian``: its own
  ``init_lagrange``/``lagrange_lr``); such a run matches the dedicated program of
  that mode up to float rounding, because every mode splits the init and update
  keys the same way (``tests/algos/test_sac_per_run.py``).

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

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import optax
from flax import struct

from jaxsafe import networks as nets
from jaxsafe import normalization
from jaxsafe.algos import distributional, safety
from jaxsafe.envs.base import flatten_obs
from jaxsafe.types import Metrics, Params, PRNGKey, Transition

RUN_COST_MODES = ("none", "reward", "safety_training", "safety_evaluation", "lagrangian")
"""The cost modes a single run can have (``TrainConfig.cost``, ``--sweep.cost``)."""
PER_RUN = "per_run"
"""The static cost mode whose runs each take their cost mode from traced hyperparameters."""
COST_MODES = RUN_COST_MODES + (PER_RUN,)
COST_CRITIC_MODES = ("safety_training", "safety_evaluation", "lagrangian", PER_RUN)
LAGRANGE_MODES = ("lagrangian", PER_RUN)
"""Cost modes whose agent state carries a Lagrange multiplier."""

# What a run of the ``per_run`` program needs to behave like each cost mode: the shaping
# weight s, the Lagrange multiplier (fixed when lagrange_lr = 0) and the eval selector.
# Values not listed (``lagrangian``'s ``init_lagrange``, ``lagrange_lr``) are the run's own.
COST_MODE_HYPERPARAMS: dict[str, dict[str, float]] = {
    mode: {"cost_shaping": shaping, **multiplier, "safety_selector": selector}
    for mode, shaping, multiplier, selector in (
        ("none", 0.0, {"init_lagrange": 0.0, "lagrange_lr": 0.0}, 0.0),
        ("reward", 1.0, {"init_lagrange": 0.0, "lagrange_lr": 0.0}, 0.0),
        ("safety_training", 0.0, {"init_lagrange": 1.0, "lagrange_lr": 0.0}, 0.0),
        ("safety_evaluation", 0.0, {"init_lagrange": 0.0, "lagrange_lr": 0.0}, 1.0),
        ("lagrangian", 0.0, {}, 0.0),
    )
}
"""Run cost mode -> the traced hyperparameters it fixes in a ``per_run`` program."""


def cost_mode_hyperparams(cost_mode: str) -> dict[str, float]:
    """The hyperparameter overrides that make a ``per_run`` run act as ``cost_mode``.

    Args:
        cost_mode: one of :data:`RUN_COST_MODES`.

    Returns:
        ``{name: value}`` for :func:`default_hyperparams` (a copy of
        :data:`COST_MODE_HYPERPARAMS` ``[cost_mode]``).

    Raises:
        ValueError: for an unknown cost mode.
    """
    if cost_mode not in COST_MODE_HYPERPARAMS:
        raise ValueError(
            f"unknown cost mode {cost_mode!r} for a per_run program; "
            f"expected one of {RUN_COST_MODES}"
        )
    return dict(COST_MODE_HYPERPARAMS[cost_mode])


@dataclass(frozen=True)
class SACConfig:
    """Static (hashable) SAC configuration: shapes and graph structure.

    Attributes:
        obs_dim: ``O``, flat state-observation size (``flatten_obs``: 16/31/37).
        action_dim: ``A`` (4 for Fetch).
        network: network preset, ``"thesis"`` (SPEC C.1) or ``"modern"``.
        feature_dim: projection width ``F`` (``encoder_feature_dim``; thesis state
            runs: 1024).
        hidden_dims: trunk widths (thesis state runs: (1024, 512, 256)).
        cost_mode: one of ``COST_MODES`` (``per_run``: see the module docstring).
        entropy_in_cost_target: the cost target includes ``-alpha log pi`` (the
            original does, SPEC C.3).
        safety_eval_samples: ``n`` candidates of the safety-evaluation selector
            (``cost_samples``, default 10).
        actor_update_freq: actor/alpha step every this many updates.
        target_update_freq: soft target update every this many updates.
        use_teacher_reward: train on the Preference Reward of the transitions'
            ``teacher_reward`` and ``teacher_alpha`` (see
            :func:`jaxsafe.algos.safety.compose_reward`).
        lagrange_normalize: divide the ``lagrangian`` actor loss by ``1 + lambda``
            (not with ``per_run``, whose ``safety_training`` runs need the
            unnormalised weight-1 loss of SPEC C.3).
        layer_norm: LayerNorm between each hidden Linear and its ReLU in actor and
            critics, projection included (SPEC C.1; False: plain MLPs).
        obs_norm: normalise the flat observation with running statistics
            (:mod:`jaxsafe.normalization`) kept in ``AgentState.obs_norm``; the loop
            updates them from the collected observations (``Agent.observe``), and
            ``update``, ``act`` and ``eval_act`` read them.
        obs_norm_clip: bound of a normalised value, in standard deviations.
        obs_norm_eps: smallest standard deviation the normaliser divides by.
        num_atoms: 0 for the scalar reward critic, else ``N >= 2``: a categorical (C51)
            reward critic on ``N`` atoms in ``[v_min, v_max]``
            (:mod:`jaxsafe.algos.distributional`). The cost critic stays scalar.
        v_min: lowest atom of the support (``num_atoms > 0``).
        v_max: highest atom of the support (``num_atoms > 0``).
    """

    obs_dim: int
    action_dim: int
    network: str = "thesis"
    feature_dim: int = 1024
    hidden_dims: tuple[int, ...] = (1024, 512, 256)
    cost_mode: str = "none"
    entropy_in_cost_target: bool = True
    safety_eval_samples: int = 10
    actor_update_freq: int = 1
    target_update_freq: int = 1
    use_teacher_reward: bool = False
    lagrange_normalize: bool = False
    layer_norm: bool = True
    obs_norm: bool = False
    obs_norm_clip: float = normalization.DEFAULT_CLIP
    obs_norm_eps: float = normalization.DEFAULT_EPS
    num_atoms: int = 0
    v_min: float = -50.0
    v_max: float = 50.0

    def __post_init__(self):
        object.__setattr__(self, "hidden_dims", tuple(int(h) for h in self.hidden_dims))
        if self.cost_mode not in COST_MODES:
            raise ValueError(f"unknown cost_mode {self.cost_mode!r}; expected one of {COST_MODES}")
        if self.cost_mode == PER_RUN and self.lagrange_normalize:
            raise ValueError(
                "lagrange_normalize is not supported with cost_mode 'per_run': it would divide "
                "the safety_training runs' loss by 1 + lambda = 2 (SPEC C.3 uses weight 1); "
                "train normalised lagrangian agents in a cost_mode='lagrangian' program"
            )
        if self.network not in nets.PRESETS:
            raise ValueError(f"unknown network {self.network!r}; expected one of {nets.PRESETS}")
        for name in (
            "obs_dim",
            "action_dim",
            "feature_dim",
            "safety_eval_samples",
            "actor_update_freq",
            "target_update_freq",
        ):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"SACConfig.{name} must be an int >= 1, got {value!r}")
        if not self.hidden_dims or any(h < 1 for h in self.hidden_dims):
            raise ValueError(
                f"SACConfig.hidden_dims must be non-empty positive ints, got {self.hidden_dims}"
            )
        for name in ("layer_norm", "obs_norm"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(
                    f"SACConfig.{name} must be True or False, got {getattr(self, name)!r}"
                )
        normalization.check_options(self.obs_norm_clip, self.obs_norm_eps)
        distributional.check_support(self.num_atoms, self.v_min, self.v_max)

    @property
    def use_cost_critic(self) -> bool:
        """Whether this cost mode trains a cost critic."""
        return self.cost_mode in COST_CRITIC_MODES

    @property
    def use_lagrange(self) -> bool:
        """Whether the agent state carries a Lagrange multiplier."""
        return self.cost_mode in LAGRANGE_MODES

    @property
    def target_entropy(self) -> float:
        """``-|A|`` (SPEC C.2)."""
        return -float(self.action_dim)


@struct.dataclass
class SACHyperparams:
    """Traced SAC hyperparameters; every field a float32 array (scalar per run).

    Add a leading axis to any subset of runs and ``jax.vmap`` over it.

    Attributes:
        actor_lr: actor Adam learning rate.
        critic_lr: critic and cost-critic Adam learning rate.
        alpha_lr: temperature Adam learning rate (betas 0.5, 0.999).
        gamma: discount (reward and cost critic).
        critic_tau: soft-update rate of the Q heads (0.01).
        encoder_tau: soft-update rate of the projection heads (0.05).
        init_temperature: initial alpha; ``log_alpha = log(init_temperature)``.
        reward_weight: lambda_r of eq. 4.1 (``reward`` cost mode).
        cost_weight: lambda_c of eq. 4.1 (``reward`` cost mode).
        safety_threshold: delta of the safety-evaluation selector (0.05).
        cost_limit: Lagrangian constraint threshold, in discounted cost-value units.
        lagrange_lr: Lagrange multiplier ascent step size.
        init_lagrange: initial Lagrange multiplier (>= 0).
        cost_shaping: ``per_run`` only: weight ``s`` of the eq. 4.1 shaping in the
            training reward ``(1 - s) r + s (reward_weight r - cost_weight c)``
            (1 for ``reward`` runs, 0 otherwise). Set from the run's cost mode
            (:func:`cost_mode_hyperparams`), not a user hyperparameter.
        safety_selector: ``per_run`` only: 1 evaluates with the safety-evaluation
            selector, 0 with ``tanh(mu)`` (1 for ``safety_evaluation`` runs). Set from
            the run's cost mode, not a user hyperparameter.
    """

    actor_lr: jax.Array
    critic_lr: jax.Array
    alpha_lr: jax.Array
    gamma: jax.Array
    critic_tau: jax.Array
    encoder_tau: jax.Array
    init_temperature: jax.Array
    reward_weight: jax.Array
    cost_weight: jax.Array
    safety_threshold: jax.Array
    cost_limit: jax.Array
    lagrange_lr: jax.Array
    init_lagrange: jax.Array
    cost_shaping: jax.Array
    safety_selector: jax.Array

    @classmethod
    def default(cls, **overrides: Any) -> SACHyperparams:
        """Same as :func:`default_hyperparams`."""
        return default_hyperparams(**overrides)


# Thesis state-agent values (FetchPushBarrier state runs and all teachers, SPEC
# C.5): lr 1e-4, gamma 0.99, init_temperature 0.5, taus 0.01 / 0.05,
# lambda_r = lambda_c = 1, delta 0.05. The Lagrangian values are jaxsafe's own.
_DEFAULT_HYPERPARAMS = {
    "actor_lr": 1e-4,
    "critic_lr": 1e-4,
    "alpha_lr": 1e-4,
    "gamma": 0.99,
    "critic_tau": 0.01,
    "encoder_tau": 0.05,
    "init_temperature": 0.5,
    "reward_weight": 1.0,
    "cost_weight": 1.0,
    "safety_threshold": 0.05,
    "cost_limit": 1.0,
    "lagrange_lr": 1e-3,
    "init_lagrange": 0.0,
    # Read only by cost_mode "per_run"; its runs set them from their cost mode.
    "cost_shaping": 0.0,
    "safety_selector": 0.0,
}
PER_RUN_HYPERPARAMS = ("cost_shaping", "safety_selector")
"""Traced fields that only the ``per_run`` cost mode reads; derived from each run's cost
mode, so they are not in ``jaxsafe.config.HyperparamsConfig``."""


def default_hyperparams(**overrides: Any) -> SACHyperparams:
    """Thesis state-agent hyperparameters as float32 arrays, with overrides.

    Args:
        **overrides: field name -> value (a scalar, or an array with a leading
            sweep axis).

    Returns:
        A :class:`SACHyperparams`.

    Raises:
        TypeError: for an unknown field name.
    """
    unknown = set(overrides) - set(_DEFAULT_HYPERPARAMS)
    if unknown:
        raise TypeError(
            f"unknown SAC hyperparameter(s) {sorted(unknown)}; valid: {sorted(_DEFAULT_HYPERPARAMS)}"
        )
    values = {**_DEFAULT_HYPERPARAMS, **overrides}
    return SACHyperparams(**{k: jnp.asarray(v, jnp.float32) for k, v in values.items()})


@struct.dataclass
class Learner:
    """One trained parameter set and its optimiser state.

    Attributes:
        params: the parameters (a tree, or float32[] for ``log_alpha``).
        opt_state: the ``optax.inject_hyperparams(adam)`` state; its
            ``hyperparams["learning_rate"]`` is overwritten from the
            hyperparameters at every step.
    """

    params: Params
    opt_state: optax.OptState


@struct.dataclass
class AgentState:
    """All SAC state of one run.

    Attributes:
        actor: actor parameters + Adam state.
        critic: twin reward critic + Adam state.
        critic_target: target parameters of the reward critic.
        cost_critic: twin cost critic + Adam state (None without a cost critic).
        cost_critic_target: its target parameters (None without a cost critic).
        log_alpha: ``log alpha`` (float32[]) + Adam state.
        lagrange: the Lagrange multiplier (None unless the cost mode is ``lagrangian``
            or ``per_run``).
        update_step: int32[], number of updates done.
        obs_norm: the running observation statistics (``SACConfig.obs_norm``), else
            None.
    """

    actor: Learner
    critic: Learner
    critic_target: Params
    cost_critic: Learner | None
    cost_critic_target: Params | None
    log_alpha: Learner
    lagrange: safety.LagrangeState | None
    update_step: jax.Array
    obs_norm: normalization.RunningStats | None = None

    @property
    def alpha(self) -> jax.Array:
        """float32[], the temperature ``exp(log_alpha)``."""
        return jnp.exp(self.log_alpha.params)


class ActorAux(NamedTuple):
    """Side outputs of the actor loss (all without gradient).

    Attributes:
        log_prob: float32[B], ``log pi(a|s)`` of the reparameterised sample.
        q_pi: float32[B], ``min(Q1, Q2)(s, a)``.
        cost_q_pi: float32[B], ``max(QC1, QC2)(s, a)`` (zeros without cost critic).
    """

    log_prob: jax.Array
    q_pi: jax.Array
    cost_q_pi: jax.Array


class SACLosses(NamedTuple):
    """The pure loss functions of :func:`make_sac` (exposed for tests/diagnostics).

    Attributes:
        critic: ``(critic_params, critic_target_params, actor_params, alpha,
            batch, reward [B], gamma, key) -> (loss, aux)``; ``key`` draws the
            next-action noise ``normal(key, [B, A])``.
        cost_critic: ``(cost_params, cost_target_params, actor_params, alpha,
            batch, gamma, key) -> (loss, aux)``; same key use.
        actor: ``(actor_params, critic_params, cost_critic_params, alpha,
            multiplier, obs [B, O], key) -> (loss, ActorAux)``; ``key`` draws
            ``normal(key, [B, A])``.
        alpha: ``(log_alpha, log_prob [B]) -> loss``.
    """

    critic: Callable[..., tuple[jax.Array, dict[str, jax.Array]]]
    cost_critic: Callable[..., tuple[jax.Array, dict[str, jax.Array]]]
    actor: Callable[..., tuple[jax.Array, ActorAux]]
    alpha: Callable[..., jax.Array]


class Agent(NamedTuple):
    """The pure functions of a SAC agent.

    Attributes:
        init: ``(key, hparams) -> AgentState``.
        update: ``(agent_state, batch [B, ...], hparams, key) -> (agent_state,
            metrics)``; one gradient step (module docstring).
        act: ``(agent_state, obs [..., O], key, deterministic) -> action [..., A]``;
            ``deterministic`` is a static Python bool (``tanh(mu)`` if True, else a
            tanh-Gaussian sample).
        eval_act: ``(agent_state, obs [..., O], key, hparams) -> action [..., A]``;
            ``tanh(mu)``, or the safety-evaluation selector for
            ``cost_mode == "safety_evaluation"``.
        networks: the underlying :class:`jaxsafe.networks.SACNetworks`.
        losses: the :class:`SACLosses` used by ``update``; they take observations as
            the networks see them (normalised with ``obs_norm``).
        config: the static config the agent was built from.
        observe: ``(agent_state, obs [..., O]) -> agent_state`` with the observations
            merged into the running statistics (``obs_norm``); None when the agent keeps
            none (the loop then skips it).
        policy_apply: ``(policy_params, obs [..., O]) -> (mu, log_std)``, the policy as
            a function of :func:`policy_params` and a raw observation (the teacher's
            member actor); None for agents without one (the pixel agents).
    """

    init: Callable[[PRNGKey, SACHyperparams], AgentState]
    update: Callable[[AgentState, Transition, SACHyperparams, PRNGKey], tuple[AgentState, Metrics]]
    act: Callable[..., jax.Array]
    eval_act: Callable[[AgentState, jax.Array, PRNGKey, SACHyperparams], jax.Array]
    networks: nets.SACNetworks
    losses: SACLosses
    config: SACConfig
    observe: Callable[[AgentState, jax.Array], AgentState] | None = None
    policy_apply: Callable[..., tuple[jax.Array, jax.Array]] | None = None


def policy_params(agent_state: Any) -> Params:
    """What the policy is a function of: the actor parameters, and with ``obs_norm`` the
    observation statistics (``{"actor": params, "obs_norm": RunningStats}``).

    The best-actor store and the teacher keep this tree, so a normalising agent's
    policy is saved with the statistics it acted with. Works on any agent state with an
    ``actor`` (the pixel agents': their actor parameters).
    """
    obs_norm = getattr(agent_state, "obs_norm", None)
    if obs_norm is None:
        return agent_state.actor.params
    return {"actor": agent_state.actor.params, "obs_norm": obs_norm}


def with_policy_params(agent_state: Any, params: Params) -> Any:
    """``agent_state`` whose policy is ``params`` (a :func:`policy_params` tree)."""
    if getattr(agent_state, "obs_norm", None) is None:
        return agent_state.replace(actor=agent_state.actor.replace(params=params))
    return agent_state.replace(
        actor=agent_state.actor.replace(params=params["actor"]), obs_norm=params["obs_norm"]
    )


def make_adam(b1: float) -> optax.GradientTransformation:
    """Adam with a learning rate injected into its state (traced, sweepable).

    The constructed learning rate is a placeholder: :func:`init_learner` and
    :func:`apply_gradients` write the hyperparameter value into the state.
    """
    return optax.inject_hyperparams(
        optax.adam, static_args=("b1", "b2"), hyperparam_dtype=jnp.float32
    )(learning_rate=0.0, b1=b1, b2=0.999)


def _with_learning_rate(opt_state: Any, learning_rate: jax.Array) -> Any:
    hyperparams = {
        **opt_state.hyperparams,
        "learning_rate": jnp.asarray(learning_rate, jnp.float32),
    }
    return opt_state._replace(hyperparams=hyperparams)


def init_learner(
    tx: optax.GradientTransformation, params: Params, learning_rate: jax.Array
) -> Learner:
    """A :class:`Learner` with a fresh optimiser state using ``learning_rate``."""
    return Learner(params=params, opt_state=_with_learning_rate(tx.init(params), learning_rate))


def apply_gradients(
    tx: optax.GradientTransformation, learner: Learner, grads: Params, learning_rate: jax.Array
) -> Learner:
    """One optimiser step with the given (traced) learning rate."""
    opt_state = _with_learning_rate(learner.opt_state, learning_rate)
    updates, opt_state = tx.update(grads, opt_state, learner.params)
    return Learner(params=optax.apply_updates(learner.params, updates), opt_state=opt_state)


def polyak_update(
    online: Params, target: Params, *, head_tau: jax.Array, encoder_tau: jax.Array
) -> Params:
    """Soft target update ``theta' <- tau theta + (1 - tau) theta'`` (SPEC C.2 step 4).

    Leaves in the projection (encoder) group use ``encoder_tau``, all others (the
    Q heads) ``head_tau``; the split is :func:`jaxsafe.networks.encoder_mask`.

    Args:
        online: the online critic parameters.
        target: the target parameters (same structure).
        head_tau: float32[], ``critic_tau``.
        encoder_tau: float32[], ``encoder_tau``.

    Returns:
        The new target parameters.
    """
    mask = nets.encoder_mask(online)

    def soft(is_encoder: bool, new: jax.Array, old: jax.Array) -> jax.Array:
        tau = encoder_tau if is_encoder else head_tau
        return (tau * new + (1.0 - tau) * old).astype(old.dtype)

    return jax.tree.map(soft, mask, online, target)


def as_flat_obs(obs: Any) -> jax.Array:
    """The state-agent input: ``obs`` itself, or ``flatten_obs`` of an env obs dict.

    Shapes: ``[..., O]`` or ``{"observation": [..., O - 6], "achieved_goal": [..., 3],
    "desired_goal": [..., 3], ...} -> [..., O]``.
    """
    if isinstance(obs, Mapping):
        return flatten_obs(obs)
    return obs


def _select(pred: jax.Array, new: Any, old: Any) -> Any:
    return jax.tree.map(lambda n, o: jnp.where(pred, n, o), new, old)


def apply_actor_step(
    config,
    state,
    *,
    actor_tx,
    alpha_tx,
    alpha_loss: Callable,
    grads: Params,
    loss: jax.Array,
    actor_aux: ActorAux,
    alpha: jax.Array,
    hparams,
    use_cost_critic: bool,
    metrics: Metrics,
):
    """Step 3 of the update (SPEC C.2), shared by state and pixel SAC.

    Applies the actor gradients, the temperature update and, for ``lagrangian`` and
    ``per_run``, the multiplier update; skips all three on steps that
    ``actor_update_freq`` leaves out. Writes its metrics into ``metrics``.

    Returns:
        (actor, log_alpha, lagrange).
    """
    actor = apply_gradients(actor_tx, state.actor, grads, hparams.actor_lr)
    metrics["loss/actor"] = loss
    metrics["train/entropy"] = -jnp.mean(actor_aux.log_prob)
    metrics["train/q_pi_mean"] = jnp.mean(actor_aux.q_pi)
    metrics["train/alpha"] = alpha

    loss, grad = jax.value_and_grad(alpha_loss)(state.log_alpha.params, actor_aux.log_prob)
    log_alpha = apply_gradients(alpha_tx, state.log_alpha, grad, hparams.alpha_lr)
    metrics["loss/alpha"] = loss

    lagrange = state.lagrange
    if config.cost_mode in LAGRANGE_MODES:
        lagrange = safety.lagrange_update(
            state.lagrange,
            jnp.mean(actor_aux.cost_q_pi),
            cost_limit=hparams.cost_limit,
            learning_rate=hparams.lagrange_lr,
        )
    if use_cost_critic:
        metrics["train/cost_q_pi_mean"] = jnp.mean(actor_aux.cost_q_pi)

    if config.actor_update_freq > 1:
        do_actor = state.update_step % config.actor_update_freq == 0
        actor, log_alpha, lagrange = _select(
            do_actor,
            (actor, log_alpha, lagrange),
            (state.actor, state.log_alpha, state.lagrange),
        )
    if lagrange is not None:
        metrics["train/lagrange_multiplier"] = lagrange.multiplier
    return actor, log_alpha, lagrange


REWARD_CRITIC_METRICS = ("loss/critic", "train/q_mean", "train/target_q_mean")
COST_CRITIC_METRICS = ("loss/cost_critic", "train/cost_q_mean", "train/cost_target_mean")


def apply_critic_step(
    tx: optax.GradientTransformation,
    learner: Learner,
    loss_fn: Callable,
    loss_args: tuple,
    learning_rate: jax.Array,
    *,
    metric_names: tuple[str, str, str],
    metrics: Metrics,
) -> Learner:
    """Steps 1 and 2 of the update (SPEC C.2), shared by state and pixel SAC.

    One gradient step of a (reward or cost) critic whose loss is
    ``loss_fn(learner.params, *loss_args) -> (loss, {"q": ..., "target": ...})``. Writes
    the loss and the mean Q and target into ``metrics`` under ``metric_names`` (loss,
    Q, target; :data:`REWARD_CRITIC_METRICS` or :data:`COST_CRITIC_METRICS`).

    Returns:
        The updated :class:`Learner`.
    """
    (loss, aux), grads = jax.value_and_grad(loss_fn, has_aux=True)(learner.params, *loss_args)
    loss_name, q_name, target_name = metric_names
    metrics[loss_name] = loss
    metrics[q_name] = jnp.mean(aux["q"])
    metrics[target_name] = jnp.mean(aux["target"])
    return apply_gradients(tx, learner, grads, learning_rate)


def training_reward(config, batch: Transition, hparams) -> jax.Array:
    """The reward of the critic target for ``config.cost_mode`` (:func:`safety.compose_reward`)."""
    return safety.compose_reward(
        batch.reward.astype(jnp.float32),
        batch.cost.astype(jnp.float32),
        batch.teacher_reward.astype(jnp.float32),
        reward_weight=hparams.reward_weight,
        cost_weight=hparams.cost_weight,
        cost_mode=config.cost_mode,
        use_teacher_reward=config.use_teacher_reward,
        cost_shaping=hparams.cost_shaping,
        teacher_alpha=batch.teacher_alpha,
    )


def target_taus(hparams) -> dict[str, jax.Array]:
    """The :func:`polyak_update` rates: heads ``critic_tau``, encoders ``encoder_tau``."""
    return {"head_tau": hparams.critic_tau, "encoder_tau": hparams.encoder_tau}


def apply_target_step(config, state, critic_target: Params, cost_critic, hparams, use_cost_critic):
    """Step 4 of the update (SPEC C.2), shared by state and pixel SAC.

    Takes the reward critic's new soft target (computed by the agent, whose parameter
    layout it knows), adds the cost critic's and keeps both old targets on the steps that
    ``target_update_freq`` leaves out.

    Returns:
        (critic_target, cost_critic_target).
    """
    cost_critic_target = state.cost_critic_target
    if use_cost_critic:
        cost_critic_target = polyak_update(
            cost_critic.params, state.cost_critic_target, **target_taus(hparams)
        )
    if config.target_update_freq > 1:
        do_target = state.update_step % config.target_update_freq == 0
        critic_target, cost_critic_target = _select(
            do_target,
            (critic_target, cost_critic_target),
            (state.critic_target, state.cost_critic_target),
        )
    return critic_target, cost_critic_target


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

    actor_tx = make_adam(0.9)
    critic_tx = make_adam(0.9)
    cost_critic_tx = make_adam(0.9)
    alpha_tx = make_adam(0.5)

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
        (:mod:`jaxsafe.algos.distributional`); ``aux`` has the expected values.
        """
        next_action, next_log_prob = sample_action(actor_params, batch.next_obs, key)
        if num_atoms > 0:
            next_logits = critic_apply(critic_target_params, batch.next_obs, next_action)
            discount = gamma * (1.0 - batch.terminated.astype(jnp.float32))  # [B]
            target_probs = distributional.twin_target_distribution(
                next_logits, reward, discount, v_min, v_max, -alpha * next_log_prob
            )
            logits = critic_apply(critic_params, batch.obs, batch.action)
            atoms = distributional.support(v_min, v_max, num_atoms)
            aux = {
                "q": distributional.mean_value(logits, v_min, v_max),
                "target": distributional.expected_value(target_probs, atoms),
            }
            return distributional.twin_cross_entropy(logits, target_probs), aux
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

    def actor_loss(actor_params, critic_params, cost_critic_params, alpha, multiplier, obs, key):
        """``mean(a log pi - min Q (+ max QC | + lambda max QC))`` (SPEC C.2/C.3).

        ``+ max QC`` for ``safety_training``, ``+ lambda max QC`` for ``lagrangian``
        (optionally over ``1 + lambda``) and ``per_run`` (never normalised).
        """
        action, log_prob = sample_action(actor_params, obs, key)
        q_pi = jnp.min(q_values(critic_params, obs, action), axis=0)
        per_sample = alpha * log_prob - q_pi
        if use_cost_critic:
            cost_q_pi = jnp.max(cost_critic_apply(cost_critic_params, obs, action), axis=0)
        else:
            cost_q_pi = jnp.zeros_like(q_pi)
        if config.cost_mode == "safety_training":
            per_sample = per_sample + cost_q_pi
        elif config.cost_mode in LAGRANGE_MODES:
            per_sample = per_sample + multiplier * cost_q_pi
            if config.lagrange_normalize:
                per_sample = per_sample / (1.0 + multiplier)
        aux = ActorAux(log_prob=log_prob, q_pi=q_pi, cost_q_pi=cost_q_pi)
        return jnp.mean(per_sample), jax.tree.map(jax.lax.stop_gradient, aux)

    def alpha_loss(log_alpha, log_prob):
        """``mean(alpha (-log pi - target_entropy).detach())``; uses alpha, not log alpha."""
        entropy_gap = jax.lax.stop_gradient(-log_prob - target_entropy)
        return jnp.mean(jnp.exp(log_alpha) * entropy_gap)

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
        # n-step batches (jaxsafe.her) carry each sample's bootstrap discount gamma^n.
        gamma = hparams.gamma if batch.discount is None else batch.discount.astype(jnp.float32)

        # 1. Cost critic.
        cost_critic = state.cost_critic
        if use_cost_critic:
            cost_critic = apply_critic_step(
                cost_critic_tx,
                cost_critic,
                cost_critic_loss,
                (
                    state.cost_critic_target,
                    state.actor.params,
                    alpha,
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
        reward = training_reward(config, batch, hparams)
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
            obs: float32[..., O] (or an env obs dict, see :func:`as_flat_obs`), raw
                (normalised here with ``obs_norm``).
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
        if config.cost_mode not in ("safety_evaluation", PER_RUN):
            return act(state, obs, key, True)
        lead = obs.shape[:-1]
        flat_obs = normalize_obs(state.obs_norm, obs.reshape((-1, obs.shape[-1])))
        keys = jax.random.split(key, flat_obs.shape[0])
        actions = jax.vmap(_select_one, in_axes=(None, 0, 0, None))(
            state, flat_obs, keys, hparams.safety_threshold
        )
        selected = actions.reshape(lead + (config.action_dim,))
        if config.cost_mode == "safety_evaluation":
            return selected
        return jnp.where(hparams.safety_selector > 0, selected, act(state, obs, key, True))

    def observe(state: AgentState, obs: jax.Array) -> AgentState:
        """Merges collected observations float32[..., O] (raw) into ``obs_norm``."""
        return state.replace(obs_norm=normalization.update(state.obs_norm, as_flat_obs(obs)))

    def policy_apply(params: Params, obs: jax.Array) -> tuple[jax.Array, jax.Array]:
        """``(mu, log_std)`` of the policy ``params`` (:func:`policy_params`) at raw ``obs``."""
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


def stack_hyperparams(hparams: list[SACHyperparams]) -> SACHyperparams:
    """Stacks per-run hyperparameters along a new leading sweep axis ``[S]``."""
    return jax.tree.map(lambda *xs: jnp.stack(xs), *hparams)


__all__ = [
    "COST_MODES",
    "COST_MODE_HYPERPARAMS",
    "PER_RUN",
    "PER_RUN_HYPERPARAMS",
    "RUN_COST_MODES",
    "Agent",
    "AgentState",
    "Learner",
    "SACConfig",
    "SACHyperparams",
    "SACLosses",
    "apply_gradients",
    "cost_mode_hyperparams",
    "default_hyperparams",
    "init_learner",
    "make_adam",
    "make_sac",
    "policy_params",
    "polyak_update",
    "stack_hyperparams",
    "with_policy_params",
]
