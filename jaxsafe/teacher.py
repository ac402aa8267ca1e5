"""The ensemble teacher and the Preference Reward as pure array functions (SPEC D, E).

The thesis guides a student with an ensemble of trained state agents (the *teacher*):

* :func:`member_actions`: every member's deterministic action ``tanh(mu)`` for one
  state observation, by ``vmap`` over the members' stacked actor parameters.
* :func:`confidence`: ``c = exp(-mean_d std_m(a_md))``, the population std (ddof 0)
  across the members, averaged over *all* action dims (the unused gripper dim too,
  SPEC H.2).
* :func:`pick_member`: the teacher's action is a member drawn uniformly at random at
  every step (SPEC D, ``teacher_per_episode`` off).
* :func:`teacher_reward`: ``r_teacher = c * mean((a[:3] - a_hat[:3])^2) / 4`` in [0, 1]
  (SPEC D, H.3: the 3-dim MSE, not the thesis' 4-dim one).
* :func:`preference_reward`: ``r_pr = (1 - alpha) r_env - alpha r_teacher``.
* :class:`AlphaState`, :func:`init_alpha`, :func:`alpha_at_episode_end`: the per-env
  alpha schedules ``constant``, ``steps_based`` and ``reward_based`` (the thesis' "auto"),
  recomputed once per episode with the original's order (alpha from the old return
  average, then the average is updated), so ``reward_based`` gives alpha = 0 for an
  env's first two episodes (SPEC D).
* ``jaxsafe.program.load_teacher`` (host side, reads a run directory): the teacher from a
  finished jaxsafe state-SAC run; its runs (seeds) are the members.
  ``python -m jaxsafe.train --preset teacher_push`` trains the thesis' three FetchPush
  teachers in one program.

The teacher is called on the observation that ``env.step(a)`` returned, i.e. on
``s_{t+1}`` (SPEC H.1), and of a finished episode on its final observation, not on the
first observation of the next one. Shapes: ``M`` members, ``A`` action dims, ``O`` the
teacher's observation size (``flatten_obs``: Reach 16, Push 31, Barrier 37).

:mod:`jaxsafe.loop` calls the teacher inside the compiled program (``--teacher RUN``).
Nothing here reads files.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Literal, NamedTuple, get_args

import jax
import jax.numpy as jnp
from flax import struct

from jaxsafe.types import Params, PRNGKey

MAX_MSE = 4.0
"""Largest squared action difference per dim (actions in [-1, 1]); scales r_teacher to [0, 1]."""

TEACHER_ACTION_DIMS = 3
"""Action dims compared by the teacher reward: x, y, z of the gripper, not the gripper opening."""

AlphaSchedule = Literal["constant", "steps_based", "reward_based"]
ALPHA_SCHEDULES: tuple[str, ...] = get_args(AlphaSchedule)


@struct.dataclass
class EnsembleTeacher:
    """The members' policy parameters, every leaf with a leading member axis ``[M, ...]``.

    The actor parameters, or for a run with ``--obs-norm`` the tree of
    ``jaxsafe.algos.common.policy_params`` (actor parameters and observation statistics).
    """

    actor_params: Params


class TeacherModel(NamedTuple):
    """The static side of a teacher.

    Attributes:
        actor_apply: ``apply(params, obs [..., O]) -> (mu [..., A], log_std [..., A])``
            for one member's parameters and a raw observation.
        num_members: ``M``.
        obs_dim: ``O``, the size of the flat state observation the members were trained on.
        action_dim: ``A``.
        env: the env the members were trained on.
        source: where the members came from (for messages).
    """

    actor_apply: Callable[..., tuple[jax.Array, jax.Array]]
    num_members: int
    obs_dim: int
    action_dim: int
    env: str
    source: str


def member_actions(model: TeacherModel, teacher: EnsembleTeacher, obs: jax.Array) -> jax.Array:
    """Every member's deterministic action: float32[O] -> float32[M, A]."""
    if obs.shape[-1] != model.obs_dim:
        raise ValueError(
            f"teacher from {model.source} takes observations of size {model.obs_dim} "
            f"(env {model.env}), got shape {obs.shape}"
        )
    mu, _ = jax.vmap(model.actor_apply, in_axes=(0, None))(teacher.actor_params, obs)
    return jnp.tanh(mu)


def confidence(actions: jax.Array) -> jax.Array:
    """``exp(-mean over dims of the std over members)``: float32[M, A] -> float32[].

    1 when all members agree; the std is the population std (ddof 0) as in the original.
    """
    return jnp.exp(-jnp.mean(jnp.std(actions, axis=0)))


def pick_member(actions: jax.Array, key: PRNGKey) -> jax.Array:
    """The action of a member drawn uniformly at random: float32[M, A] -> float32[A]."""
    return actions[jax.random.randint(key, (), 0, actions.shape[0])]


def imitation_target(
    model: TeacherModel, teacher: EnsembleTeacher, obs: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """The members' mean action and their :func:`confidence` at one state: float32[O] ->
    (float32[A], float32[]), the target of the actor's imitation term
    (``jaxsafe.algos.common.imitation_loss``)."""
    actions = member_actions(model, teacher, obs)
    return jnp.mean(actions, axis=0), confidence(actions)


def teacher_reward(
    action: jax.Array, teacher_action: jax.Array, teacher_confidence: jax.Array
) -> jax.Array:
    """``c * mean((a[:3] - a_hat[:3])^2) / MAX_MSE``, in [0, 1] for actions in [-1, 1].

    Args:
        action: float32[..., A], the student's executed action.
        teacher_action: float32[..., A], the teacher's action for the next state.
        teacher_confidence: float32[...], :func:`confidence`.
    """
    dims = slice(0, TEACHER_ACTION_DIMS)
    error = jnp.mean((action[..., dims] - teacher_action[..., dims]) ** 2, axis=-1)
    return teacher_confidence * error / MAX_MSE


def preference_reward(r_env: jax.Array, r_teacher: jax.Array, alpha: jax.Array) -> jax.Array:
    """``(1 - alpha) r_env - alpha r_teacher`` (SPEC D; ``r_env = r - c`` in reward mode)."""
    return (1.0 - alpha) * r_env - alpha * r_teacher


def teacher_step(
    model: TeacherModel,
    teacher: EnsembleTeacher,
    next_obs: jax.Array,
    action: jax.Array,
    key: PRNGKey,
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """The teacher's part of one env step of one env.

    Args:
        next_obs: float32[O], the flat state observation returned by the step (the
            finished episode's final one when the step ended it).
        action: float32[A], the student's executed action.
        key: draws the member.

    Returns:
        ``(r_teacher [], confidence [], teacher_action [A])``.
    """
    actions = member_actions(model, teacher, next_obs)
    c = confidence(actions)
    chosen = pick_member(actions, key)
    return teacher_reward(action, chosen, c), c, chosen


# The alpha schedule (SPEC D), per env.


@struct.dataclass
class AlphaState:
    """Per-env alpha of the current episode and the return average it is computed from.

    Attributes:
        alpha: float32[E], alpha of each env's current episode.
        return_average: float32[E], ``m``: an EMA of the env's episode sums of r_env
            (``reward_based``; 0 until the first episode ends).
    """

    alpha: jax.Array
    return_average: jax.Array


def _check_schedule(schedule: str) -> None:
    if schedule not in ALPHA_SCHEDULES:
        raise ValueError(f"unknown alpha schedule {schedule!r}; choose one of {ALPHA_SCHEDULES}")


def reward_based_alpha(
    return_average: jax.Array, reward_min: jax.Array | float, reward_max: jax.Array | float = 0.0
) -> jax.Array:
    """``clip(1 - (R_min - m) / (R_min - R_max), 0, 1)``; R_min -20, R_max 0 in the thesis."""
    return jnp.clip(1.0 - (reward_min - return_average) / (reward_min - reward_max), 0.0, 1.0)


def _alpha(
    schedule: str,
    return_average: jax.Array,
    *,
    pr_alpha: jax.Array | float,
    reward_min: jax.Array | float,
    reward_max: jax.Array | float,
    env_steps: jax.Array | int,
    total_env_steps: int,
) -> jax.Array:
    if schedule == "constant":
        return jnp.full_like(return_average, pr_alpha)
    if schedule == "steps_based":
        # Clipped to [0, 1]: the last chunk runs past total_env_steps (chunk counts round
        # up), and a negative alpha would reward disagreeing with the teacher.
        fraction = jnp.asarray(env_steps, jnp.float32) / total_env_steps
        return jnp.full_like(return_average, jnp.clip(1.0 - fraction, 0.0, 1.0))
    return reward_based_alpha(return_average, reward_min, reward_max)


def init_alpha(
    num_envs: int,
    schedule: AlphaSchedule,
    *,
    pr_alpha: jax.Array | float = 1.0,
    reward_min: jax.Array | float = -20.0,
    reward_max: jax.Array | float = 0.0,
    total_env_steps: int = 1,
) -> AlphaState:
    """The alpha of every env's first episode (computed as at the original's first reset)."""
    _check_schedule(schedule)
    average = jnp.zeros((num_envs,), jnp.float32)
    alpha = _alpha(
        schedule,
        average,
        pr_alpha=pr_alpha,
        reward_min=reward_min,
        reward_max=reward_max,
        env_steps=0,
        total_env_steps=total_env_steps,
    )
    return AlphaState(alpha=alpha.astype(jnp.float32), return_average=average)


def alpha_at_episode_end(
    state: AlphaState,
    done: jax.Array,
    episode_return: jax.Array,
    schedule: AlphaSchedule,
    *,
    pr_alpha: jax.Array | float = 1.0,
    reward_min: jax.Array | float = -20.0,
    reward_max: jax.Array | float = 0.0,
    env_steps: jax.Array | int = 0,
    total_env_steps: int = 1,
) -> AlphaState:
    """New alpha for the envs whose episode ended (``done``), others unchanged.

    As the original's ``reset``: alpha is computed from the *old* return average, then
    the average takes the finished episode's sum of r_env (``m <- sum`` if m == 0, else
    ``m <- 0.01 sum + 0.99 m``).

    Args:
        state: the per-env state.
        done: bool[E], the episode ended at this step.
        episode_return: float32[E], the finished episode's sum of r_env (ignored where
            not done).
        schedule: static, one of :data:`ALPHA_SCHEDULES`.
        pr_alpha: alpha of ``constant``.
        reward_min, reward_max: R_min, R_max of ``reward_based``.
        env_steps: env steps so far (``steps_based``: alpha = 1 - env_steps /
            total_env_steps).
        total_env_steps: the run's length (``steps_based``).
    """
    _check_schedule(schedule)
    new_alpha = _alpha(
        schedule,
        state.return_average,
        pr_alpha=pr_alpha,
        reward_min=reward_min,
        reward_max=reward_max,
        env_steps=env_steps,
        total_env_steps=total_env_steps,
    )
    updated = jnp.where(
        state.return_average == 0.0,
        episode_return,
        0.01 * episode_return + 0.99 * state.return_average,
    )
    return AlphaState(
        alpha=jnp.where(done, new_alpha, state.alpha).astype(jnp.float32),
        return_average=jnp.where(done, updated, state.return_average).astype(jnp.float32),
    )
