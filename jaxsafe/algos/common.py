"""What every agent shares: the agent protocol, learners, optimiser and update steps.

* :class:`Agent`: the pure functions of an agent (``init``, ``update``, ``act``,
  ``eval_act``); :class:`AlgoSpec`: how the loop builds one from a run config (the
  registry, :mod:`jaxsafe.algos.registry`, holds one per ``--algo``).
* :class:`Learner`, :func:`make_adam`, :func:`init_learner`, :func:`apply_gradients`: one
  trained parameter set with an Adam whose learning rate is traced (sweepable).
* :func:`polyak_update`, :func:`soft_update`: the soft target updates.
* :func:`apply_critic_step`, :func:`apply_actor_step`, :func:`apply_target_step`,
  :func:`actor_objective`, :func:`make_alpha_loss`, :func:`training_reward`,
  :func:`cost_scale_at`: the steps of one SAC update (SPEC C.2) that state and pixel SAC
  share; :func:`eval_action`, the choice of the evaluation action, and
  :func:`check_cost_mode`, the static cost-mode checks, are shared too (with them every
  agent supports every cost mode, ``per_run`` included).
* :func:`pixel_observation`, :func:`obs_pixels`, :func:`obs_robot`: the pixel agents'
  observation dicts.

Shapes use ``B`` batch, ``O`` observation dims and ``A`` action dims.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import optax
from flax import struct

from jaxsafe import networks as nets
from jaxsafe import teacher as teacher_lib
from jaxsafe.algos import safety
from jaxsafe.algos.hyperparams import COST_MODES, LAGRANGE_MODES, PER_RUN, SELECTOR_MODES
from jaxsafe.envs.base import flatten_obs
from jaxsafe.types import Metrics, Params, PRNGKey, Transition

PIXELS_KEY = "pixels"
ROBOT_KEY = "robot"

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



class ActorAux(NamedTuple):
    """Side outputs of the actor loss (all without gradient).

    Attributes:
        log_prob: float32[B], ``log pi(a|s)`` of the reparameterised sample.
        q_pi: float32[B], ``min(Q1, Q2)(s, a)``.
        cost_q_pi: float32[B], ``max(QC1, QC2)(s, a)`` (zeros without cost critic).
        imitation_error: float32[B], :func:`imitation_loss`'s per-sample error, or None
            without a teacher-imitation target.
    """

    log_prob: jax.Array
    q_pi: jax.Array
    cost_q_pi: jax.Array
    imitation_error: Any = None



class Agent(NamedTuple):
    """The agent protocol: the pure functions of an agent (state or pixel SAC).

    Attributes:
        init: ``(key, hparams) -> AgentState``.
        update: ``(agent_state, batch [B, ...], hparams, key) -> (agent_state,
            metrics)``; one gradient step (module docstring).
        act: ``(agent_state, obs [..., O], key, deterministic) -> action [..., A]``;
            ``deterministic`` is a static Python bool (``tanh(mu)`` if True, else a
            tanh-Gaussian sample).
        eval_act: ``(agent_state, obs [..., O], key, hparams) -> action [..., A]``;
            ``tanh(mu)``, or the safety-evaluation selector for
            ``cost_mode == "safety_evaluation"`` and the ``per_run`` runs with
            ``safety_selector = 1`` (:func:`eval_action`).
        networks: the underlying networks (``jaxsafe.networks.SACNetworks`` or
            ``PixelSACNetworks``).
        losses: the pure loss functions used by ``update`` (for tests); they take
            observations as the networks see them (normalised with ``obs_norm``).
        config: the static config the agent was built from.
        observe: ``(agent_state, obs [..., O]) -> agent_state`` with the observations
            merged into the running statistics (``obs_norm``); None when the agent keeps
            none (the loop then skips it).
        policy_apply: ``(policy_params, obs [..., O]) -> (mu, log_std)``, the policy as
            a function of :func:`policy_params` and a raw observation (the teacher's
            member actor); None for agents without one (the pixel agents).
    """

    init: Callable[[PRNGKey, Any], Any]
    update: Callable[[Any, Transition, Any, PRNGKey], tuple[Any, Metrics]]
    act: Callable[..., jax.Array]
    eval_act: Callable[[Any, Any, PRNGKey, Any], jax.Array]
    networks: Any
    losses: Any
    config: Any
    observe: Callable[[Any, jax.Array], Any] | None = None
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



def make_adam(b1: float, flat: bool = False) -> optax.GradientTransformation:
    """Adam with a learning rate injected into its state (traced, sweepable).

    The constructed learning rate is a placeholder: :func:`init_learner` and
    :func:`apply_gradients` write the hyperparameter value into the state.

    ``flat`` (``--flat-optimizer``): Adam on one vector of all the parameters
    (``optax.flatten``) instead of leaf by leaf, the same arithmetic per element in fewer,
    larger operations; its moments are then one vector each, so a checkpoint of one
    layout does not restore into the other.
    """
    adam = optax.inject_hyperparams(
        optax.adam, static_args=("b1", "b2"), hyperparam_dtype=jnp.float32
    )(learning_rate=0.0, b1=b1, b2=0.999)
    return optax.flatten(adam) if flat else adam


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


def select(pred: jax.Array, new: Any, old: Any) -> Any:
    """``new`` where ``pred``, else ``old``, leaf by leaf (a skipped step's result)."""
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
    if actor_aux.imitation_error is not None:
        metrics["train/imitation_error"] = jnp.mean(actor_aux.imitation_error)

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
            kp=hparams.lagrange_kp,
            kd=hparams.lagrange_kd,
            ema=hparams.lagrange_ema,
        )
        # The controller starts after lagrange_start updates (lambda held at its initial
        # value while, for instance, a cost critic still learning overestimates).
        started = state.update_step >= hparams.lagrange_start
        lagrange = select(started, lagrange, state.lagrange)
    if use_cost_critic:
        metrics["train/cost_q_pi_mean"] = jnp.mean(actor_aux.cost_q_pi)

    if config.actor_update_freq > 1:
        do_actor = state.update_step % config.actor_update_freq == 0
        actor, log_alpha, lagrange = select(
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


def training_reward(config, batch: Transition, hparams, cost_scale=1.0) -> jax.Array:
    """The reward of the critic target for ``config.cost_mode`` (:func:`safety.compose_reward`),
    with ``cost_weight`` times ``cost_scale`` (:func:`cost_scale_at`)."""
    return safety.compose_reward(
        batch.reward.astype(jnp.float32),
        batch.cost.astype(jnp.float32),
        batch.teacher_reward.astype(jnp.float32),
        reward_weight=hparams.reward_weight,
        cost_weight=hparams.cost_weight * cost_scale,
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
        critic_target, cost_critic_target = select(
            do_target,
            (critic_target, cost_critic_target),
            (state.critic_target, state.cost_critic_target),
        )
    return critic_target, cost_critic_target


def actor_objective(
    config, alpha, log_prob, q_pi, cost_q_pi, multiplier, cost_scale=1.0
) -> jax.Array:
    """``mean(a log pi - min Q (+ k max QC | + k lambda max QC))`` (SPEC C.2/C.3).

    ``+ k max QC`` for ``safety_training``; ``+ k lambda max QC`` for ``lagrangian`` (over
    ``1 + k lambda`` with ``config.lagrange_normalize``) and ``per_run`` (never
    normalised); ``k`` is :func:`cost_scale_at` (1 unless ``--hparams.cost-scale``);
    shapes ``[B] -> []``.
    """
    per_sample = alpha * log_prob - q_pi
    if config.cost_mode == "safety_training":
        per_sample = per_sample + cost_scale * cost_q_pi
    elif config.cost_mode in LAGRANGE_MODES:
        penalty = cost_scale * multiplier
        per_sample = per_sample + penalty * cost_q_pi
        if config.lagrange_normalize:
            per_sample = per_sample / (1.0 + penalty)
    return jnp.mean(per_sample)


def imitation_target(batch: Transition, hparams) -> tuple | None:
    """``(teacher_action [B, A], teacher_confidence [B], imitation_weight [])`` of a batch
    that carries the teacher's actions (:func:`imitation_loss`), else None."""
    if batch.teacher_action is None:
        return None
    return batch.teacher_action, batch.teacher_confidence, hparams.imitation_weight


def imitation_loss(mu: jax.Array, q_pi: jax.Array, target) -> tuple[jax.Array, jax.Array]:
    """The teacher-imitation term of the actor loss and its per-sample error.

    ``w * mean|Q(s, a)| * mean_b(e_b)`` with ``e = c * mean((tanh(mu)[:3] - a_T[:3])^2) /
    4`` (:func:`jaxsafe.teacher.teacher_reward` of the student's mean action, in [0, 1]),
    ``a_T`` the teacher members' mean action and ``c`` their confidence at s_t. The
    factor ``mean|Q|`` (without gradient) puts ``w`` on the scale of the Q term, so ``w =
    1`` weighs imitation about as much as the critic whatever the task's reward scale
    (the normalisation of TD3+BC); ``w = 0`` leaves the loss as it was.

    Args:
        mu: float32[B, A], the actor's pre-tanh mean.
        q_pi: float32[B], the Q term of the actor loss.
        target: :func:`imitation_target`'s tuple.

    Returns:
        ``(loss [], error [B])``.
    """
    teacher_action, confidence, weight = target
    error = teacher_lib.teacher_reward(jnp.tanh(mu), teacher_action, confidence)
    scale = jax.lax.stop_gradient(jnp.mean(jnp.abs(q_pi)))
    return weight * scale * jnp.mean(error), error


def cost_scale_at(hparams, update_step: jax.Array) -> jax.Array:
    """The factor on the cost's training weight at this update (float32[]):
    ``hparams.cost_scale_initial`` (1 unless set) before update ``hparams.cost_scale_start``,
    then linearly to ``hparams.cost_scale`` over ``hparams.cost_scale_ramp`` updates (at
    once when 0), then ``hparams.cost_scale``."""
    since = update_step.astype(jnp.float32) - hparams.cost_scale_start
    ramp = hparams.cost_scale_ramp
    done = jnp.where(ramp > 0, jnp.clip(since / jnp.maximum(ramp, 1.0), 0.0, 1.0), 1.0)
    done = jnp.where(since >= 0, done, 0.0)
    initial = hparams.cost_scale_initial
    return (initial + done * (hparams.cost_scale - initial)).astype(jnp.float32)


def eval_action(
    config, hparams, deterministic: Callable[[], jax.Array], select: Callable[[], jax.Array]
) -> jax.Array:
    """The evaluation action of ``config.cost_mode`` (SPEC C.3 / F), shared by state and
    pixel SAC.

    ``deterministic()`` (``tanh(mu)``), except for ``safety_evaluation``: ``select()``
    (the safety-evaluation selector), and for ``per_run``: both, ``select()``'s action
    where ``hparams.safety_selector > 0`` (per run). The callables build the agent's
    computation when called (only the ones this cost mode needs are traced).
    """
    if config.cost_mode not in SELECTOR_MODES:
        return deterministic()
    selected = select()
    if config.cost_mode != PER_RUN:
        return selected
    return jnp.where(hparams.safety_selector > 0, selected, deterministic())


def check_cost_mode(config) -> None:
    """Raises ValueError for a ``config.cost_mode`` not in ``COST_MODES``, or ``per_run``
    with ``config.lagrange_normalize`` (state and pixel agent configs)."""
    name = type(config).__name__
    if config.cost_mode not in COST_MODES:
        raise ValueError(
            f"unknown {name}.cost_mode {config.cost_mode!r}; expected one of {COST_MODES}"
        )
    if config.cost_mode == PER_RUN and config.lagrange_normalize:
        raise ValueError(
            f"{name}: lagrange_normalize is not supported with cost_mode 'per_run': it would "
            "divide the safety_training runs' loss by 1 + lambda = 2 (SPEC C.3 uses weight 1); "
            "train normalised lagrangian agents in a cost_mode='lagrangian' program"
        )


def make_alpha_loss(target_entropy: float) -> Callable[[jax.Array, jax.Array], jax.Array]:
    """``(log_alpha, log_prob [B]) -> mean(alpha (-log pi - target_entropy).detach())``.

    Uses alpha, not log alpha (as the original, SPEC C.2).
    """

    def alpha_loss(log_alpha, log_prob):
        entropy_gap = jax.lax.stop_gradient(-log_prob - target_entropy)
        return jnp.mean(jnp.exp(log_alpha) * entropy_gap)

    return alpha_loss


def pixel_observation(obs: Mapping[str, jax.Array]) -> dict[str, jax.Array]:
    """The pixel agents' input: ``obs["pixels"]`` and, if present, ``obs["robot"]``.

    Used as the loop's ``observation_fn`` (what the replay buffer stores). The robot
    vector is kept even for agents that ignore it (80 bytes per transition).
    """
    if PIXELS_KEY not in obs:
        raise ValueError(
            f"pixel agents need obs[{PIXELS_KEY!r}] (wrap the env with "
            f"jaxsafe.envs.pixels.PixelObsWrapper); got keys {sorted(obs)}"
        )
    return {k: obs[k] for k in (PIXELS_KEY, ROBOT_KEY) if k in obs}


def soft_update(tau: jax.Array, online: Params, target: Params) -> Params:
    """``tau online + (1 - tau) target`` for every leaf (one rate for the whole tree)."""
    return jax.tree.map(lambda n, o: (tau * n + (1.0 - tau) * o).astype(o.dtype), online, target)


def obs_robot(config, obs: Mapping[str, jax.Array]) -> jax.Array | None:
    """``obs["robot"]`` float32[..., R] of a pixel agent with ``config.robot_dim`` > 0, else None."""
    if not config.use_robot:
        return None
    if ROBOT_KEY not in obs:
        raise ValueError(
            f"PixelSACConfig.robot_dim={config.robot_dim} but the observation has no "
            f"{ROBOT_KEY!r} entry (keys {sorted(obs)})"
        )
    robot = obs[ROBOT_KEY].astype(jnp.float32)
    if robot.shape[-1] != config.robot_dim:
        raise ValueError(
            f"obs[{ROBOT_KEY!r}] has {robot.shape[-1]} dims, config {config.robot_dim}"
        )
    return robot


def obs_pixels(config, obs: Mapping[str, jax.Array]) -> jax.Array:
    """``obs["pixels"]`` uint8[..., H, W, C], checked against ``config.image_shape``."""
    if not isinstance(obs, Mapping) or PIXELS_KEY not in obs:
        raise ValueError(f"pixel agents take obs dicts with a {PIXELS_KEY!r} entry")
    pixels = obs[PIXELS_KEY]
    if tuple(pixels.shape[-3:]) != config.image_shape:
        raise ValueError(
            f"obs[{PIXELS_KEY!r}] has trailing shape {tuple(pixels.shape[-3:])}, "
            f"config image_shape {config.image_shape}"
        )
    return pixels


class AlgoSpec(NamedTuple):
    """How the loop builds an algorithm (an entry of :mod:`jaxsafe.algos.registry`).

    Attributes:
        make_agent: ``(config, obs_dim, action_dim) -> Agent``.
        make_hyperparams: ``(**overrides) -> hparams pytree`` (traced, scalar leaves).
        observation_fn: env obs dict ``[..., *]`` -> agent input stored in the buffer.
        cost_modes: the cost modes the algorithm supports.
        pixels: the agent reads pixel observations; ``make_agent`` then takes the
            agent-input spec (a tree of ShapeDtypeStructs) instead of ``obs_dim``, and the
            replay is a :func:`jaxsafe.pixel_replay.make_pixel_replay` buffer.
        cost_mode_hyperparams: ``cost_mode -> {name: value}``, the traced
            hyper-parameters that make a run of the agent's ``per_run`` cost mode act as
            ``cost_mode`` (``jaxsafe.algos.hyperparams.cost_mode_hyperparams``; every
            registered agent, state and pixel, has it); None: the agent cannot train
            several cost modes in one program (``--sweep.cost``).
    """

    make_agent: Callable[..., Any]
    make_hyperparams: Callable[..., Any]
    observation_fn: Callable[[Any], Any]
    cost_modes: tuple[str, ...]
    pixels: bool = False
    cost_mode_hyperparams: Callable[[str], dict[str, float]] | None = None


def check_positive_ints(config, *names: str) -> None:
    """Raises ValueError naming the first of ``config``'s fields ``names`` that is not an
    int >= 1 (bools refused)."""
    for name in names:
        value = getattr(config, name)
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ValueError(f"{type(config).__name__}.{name} must be an int >= 1, got {value!r}")
