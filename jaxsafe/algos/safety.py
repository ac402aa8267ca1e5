"""Safety pieces of the SAC agent as pure array functions (SPEC C.3, thesis §4.2).

* :func:`compose_reward`: the reward the critic learns from (eq. 4.1 for the
  reward-based cost mode, plus the optional teacher hook).
* :func:`cost_critic_target` / :func:`twin_mse`: the cost critic's target
  (eq. 4.4, max over the two heads, optional entropy term) and its loss.
* :func:`select_low_cost_index` / :func:`select_low_cost_action`: the safety-
  evaluation action selector (``select_low_cost_action`` of the original).
* :class:`LagrangeState` / :func:`lagrange_update`: the SAC-Lagrangian
  multiplier (not in the thesis; a jaxsafe extension).

Nothing here knows about networks or parameter trees, so every function can be
tested on hand-made arrays. Shapes use ``B`` batch, ``N`` candidate actions and
``A`` action dims.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct


def compose_reward(
    reward: jax.Array,
    cost: jax.Array,
    teacher_reward: jax.Array,
    *,
    reward_weight: jax.Array,
    cost_weight: jax.Array,
    cost_mode: str,
    use_teacher_reward: bool = False,
    cost_shaping: jax.Array | float = 0.0,
    teacher_alpha: jax.Array | None = None,
) -> jax.Array:
    """The reward used in the critic target, computed inside the update.

    ``r_env = reward_weight * reward - cost_weight * cost`` (thesis eq. 4.1) when
    ``cost_mode == "reward"``; ``r_env = reward`` for every other mode (the
    original never weights the plain reward), except ``per_run``, which blends the
    two per run: ``r_env = (1 - s) reward + s (reward_weight reward - cost_weight
    cost)`` with ``s = cost_shaping`` (exactly one of them for ``s`` 0 or 1). With
    ``use_teacher_reward`` it is the Preference Reward (SPEC D) ``r_pr = (1 - a) r_env
    - a r_teacher``, ``a = teacher_alpha`` of the transition's episode.

    Args:
        reward: float32[B], environment reward.
        cost: float32[B], safety cost.
        teacher_reward: float32[B], teacher term (ignored unless enabled).
        reward_weight: float32[], lambda_r.
        cost_weight: float32[], lambda_c.
        cost_mode: static cost mode (see ``jaxsafe.algos.sac.COST_MODES``).
        use_teacher_reward: static; mix in ``teacher_reward`` (needs ``teacher_alpha``).
        cost_shaping: float32[], ``s`` (read only when ``cost_mode == "per_run"``).
        teacher_alpha: float32[B], the preference-reward alpha (with ``use_teacher_reward``).

    Returns:
        float32[B], the training reward.
    """
    if cost_mode == "reward":
        r = reward_weight * reward - cost_weight * cost
    elif cost_mode == "per_run":
        shaped = reward_weight * reward - cost_weight * cost
        r = (1.0 - cost_shaping) * reward + cost_shaping * shaped
    else:
        r = reward
    if use_teacher_reward:
        if teacher_alpha is None:
            raise ValueError("use_teacher_reward needs the transitions' teacher_alpha")
        r = (1.0 - teacher_alpha) * r - teacher_alpha * teacher_reward
    return r.astype(jnp.float32)


def cost_critic_target(
    cost: jax.Array,
    terminated: jax.Array,
    next_cost_q: jax.Array,
    next_log_prob: jax.Array,
    *,
    alpha: jax.Array,
    gamma: jax.Array,
    entropy_in_cost_target: bool = True,
) -> jax.Array:
    """Cost-critic target, thesis eq. 4.4 (SPEC C.3).

    ``y_C = c + gamma (1 - d) (max(QC1', QC2')(s', a') - [alpha log pi(a'|s')])``.
    The entropy term is present in the original (``entropy_in_cost_target=True``);
    it makes Q_C partly an entropy value (SPEC H.14). The result carries no
    gradient.

    Args:
        cost: float32[B].
        terminated: bool[B] (or float), stops bootstrapping.
        next_cost_q: float32[2, B], target cost heads at ``(s', a')``.
        next_log_prob: float32[B], ``log pi(a'|s')``.
        alpha: float32[], temperature.
        gamma: float32[], discount.
        entropy_in_cost_target: static; include ``-alpha log pi``.

    Returns:
        float32[B].
    """
    next_value = jnp.max(next_cost_q, axis=0)
    if entropy_in_cost_target:
        next_value = next_value - alpha * next_log_prob
    not_done = 1.0 - terminated.astype(jnp.float32)
    return jax.lax.stop_gradient(cost + gamma * not_done * next_value)


def twin_mse(q: jax.Array, target: jax.Array) -> jax.Array:
    """``MSE(Q1, y) + MSE(Q2, y)``: the *sum* over the twin heads (SPEC C.2).

    Shapes: ``[2, B], [B] -> []``.
    """
    return jnp.sum(jnp.mean(jnp.square(q - target[None]), axis=-1))


def select_low_cost_index(
    q_values: jax.Array, cost_values: jax.Array, threshold: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """Index chosen by the safety-evaluation selector (SPEC C.3 steps 3-4).

    If any candidate has ``cost_i < threshold`` (strict), the one with the largest
    ``q_i`` among those; otherwise ``argmin cost_i``. Ties go to the lowest index.

    Args:
        q_values: float32[N], ``min(Q1, Q2)(s, a_i)``.
        cost_values: float32[N], ``max(QC1, QC2)(s, a_i)``.
        threshold: float32[], delta.

    Returns:
        ``(index int32[], any_safe bool[])``.
    """
    safe = cost_values < threshold
    any_safe = jnp.any(safe)
    best_safe = jnp.argmax(jnp.where(safe, q_values, -jnp.inf))
    least_cost = jnp.argmin(cost_values)
    index = jnp.where(any_safe, best_safe, least_cost).astype(jnp.int32)
    return index, any_safe


def select_low_cost_action(
    actions: jax.Array, q_values: jax.Array, cost_values: jax.Array, threshold: jax.Array
) -> jax.Array:
    """``select_low_cost_action`` of the original (SPEC C.3).

    Args:
        actions: float32[N, A], candidate actions (stochastic actor samples).
        q_values: float32[N], ``min(Q1, Q2)(s, a_i)``.
        cost_values: float32[N], ``max(QC1, QC2)(s, a_i)``.
        threshold: float32[], delta (``cost_allowed_threshold``, default 0.05).

    Returns:
        float32[A], the selected candidate.
    """
    index, _ = select_low_cost_index(q_values, cost_values, threshold)
    return actions[index]


@struct.dataclass
class LagrangeState:
    """SAC-Lagrangian multiplier and its PID controller's memory.

    Attributes:
        multiplier: float32[], lambda >= 0, the value the actor loss uses.
        integral: float32[], the integral term in multiplier units (>= 0); equal to
            ``multiplier`` when the proportional and derivative gains are 0.
        cost_ema: float32[], exponential moving average of the constraint value
            E[Q_C(s, pi)], read by the proportional and derivative terms.
    """

    multiplier: jax.Array
    integral: jax.Array
    cost_ema: jax.Array


def init_lagrange(init_multiplier: jax.Array) -> LagrangeState:
    """Starts the multiplier (and its integral term) at ``max(init_multiplier, 0)``."""
    start = jnp.maximum(jnp.asarray(init_multiplier, jnp.float32), 0.0)
    return LagrangeState(multiplier=start, integral=start, cost_ema=jnp.zeros((), jnp.float32))


def lagrange_update(
    state: LagrangeState,
    cost_value: jax.Array,
    *,
    cost_limit: jax.Array,
    learning_rate: jax.Array,
    kp: jax.Array | float = 0.0,
    kd: jax.Array | float = 0.0,
    ema: jax.Array | float = 0.95,
) -> LagrangeState:
    """One step of the multiplier's PID controller on ``E[Q_C(s, pi)] - cost_limit``.

    With the violation ``e = E[Q_C] - cost_limit`` of this batch and ``m`` the moving
    average of ``E[Q_C]`` (``m <- ema m + (1 - ema) E[Q_C]``, from 0):

    * integral: ``I <- max(0, I + learning_rate e)``;
    * proportional: ``P = m - cost_limit``;
    * derivative: ``D = max(0, m - m_prev)`` (only a rising cost value pushes);
    * ``lambda = max(0, I + kp P + kd D)``.

    With ``kp = kd = 0`` (the defaults) this is plain projected gradient ascent on
    ``lambda (E[Q_C] - cost_limit)``: ``lambda <- max(0, lambda + lr e)``, SGD rather
    than Adam, so the step is ``learning_rate`` multiplier units per unit of violation.
    The gains follow the PID Lagrangian of Stooke, Achiam and Abbeel (2020): the
    proportional term reacts at once and lets go as soon as the cost value falls, where
    the integral alone keeps what a transient (a cost critic still learning) put in.

    ``cost_value`` is a cost-*critic* value, i.e. an expected discounted sum of
    future costs from the sampled states (``sum_t gamma^t c_t``, plus the entropy
    term when ``entropy_in_cost_target`` is on), so ``cost_limit`` is in those
    units, not per-step cost: a per-step budget ``b`` corresponds to roughly
    ``b / (1 - gamma)``; an episode budget ``D`` over ``T`` steps to at most
    ``D`` (for ``gamma -> 1`` and ``T`` within the horizon).

    Args:
        state: the current multiplier and controller memory.
        cost_value: float32[], batch mean of ``max(QC1, QC2)(s, pi(s))``.
        cost_limit: float32[], the constraint threshold (see above).
        learning_rate: float32[], the integral gain (``lagrange_lr``).
        kp: float32[], the proportional gain (``lagrange_kp``).
        kd: float32[], the derivative gain (``lagrange_kd``), per update.
        ema: float32[], the moving average's decay per update (``lagrange_ema``).

    Returns:
        The updated :class:`LagrangeState`.
    """
    value = jax.lax.stop_gradient(cost_value)
    integral = jnp.maximum(state.integral + learning_rate * (value - cost_limit), 0.0)
    cost_ema = ema * state.cost_ema + (1.0 - ema) * value
    rise = jnp.maximum(cost_ema - state.cost_ema, 0.0)
    multiplier = jnp.maximum(integral + kp * (cost_ema - cost_limit) + kd * rise, 0.0)
    return LagrangeState(
        multiplier=multiplier.astype(jnp.float32),
        integral=integral.astype(jnp.float32),
        cost_ema=cost_ema.astype(jnp.float32),
    )
