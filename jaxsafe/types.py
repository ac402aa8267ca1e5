"""Shared aliases and leaf-level pytrees. No logic lives here."""

from __future__ import annotations

from typing import Any, NamedTuple

import jax

PRNGKey = jax.Array
Params = Any
Metrics = dict[str, jax.Array]


class Transition(NamedTuple):
    """One environment transition as stored in the replay buffer.

    Reward terms are kept apart so that shaping (cost weighting, the teacher's
    preference reward) is applied inside the agent update, never baked into
    the buffer.

    Attributes:
        obs: agent input at s_t (float32[O] for state agents; a dict for pixels).
        action: float32[A], the action taken (after clipping to [-1, 1]).
        reward: float32[], the environment reward r(s_t, a_t).
        cost: float32[], the safety cost c(s_t, a_t).
        teacher_reward: float32[], the teacher's ``r_teacher`` in [0, 1] for s_{t+1}
            (SPEC D; 0 without a teacher).
        terminated: bool[], s_{t+1} is terminal (bootstrapping stops).
        truncated: bool[], the time limit ended the episode (bootstrapping goes on).
        next_obs: agent input at s_{t+1} (the true next state, before auto-reset).
        teacher_alpha: float32[], the preference-reward alpha of the transition's
            episode, or None (not stored) without a teacher.
        episode_step: int32[], the env's step within its episode at s_t (0 at a reset),
            or None (not stored) unless hindsight replay or n-step returns are on
            (:mod:`jaxsafe.her`).
        discount: float32[], the discount of the bootstrap term of a sampled n-step
            transition, ``gamma ** n_eff``; None (the critic uses ``gamma``) otherwise.
            Never stored in the buffer.
        teacher_action: float32[A], the teacher members' mean action at s_t, or None
            (not stored) unless a run of the program imitates the teacher
            (``imitation_weight > 0``).
        teacher_confidence: float32[], the members' confidence at s_t (stored with
            ``teacher_action``).
    """

    obs: Any
    action: jax.Array
    reward: jax.Array
    cost: jax.Array
    teacher_reward: jax.Array
    terminated: jax.Array
    truncated: jax.Array
    next_obs: Any
    teacher_alpha: Any = None
    episode_step: Any = None
    discount: Any = None
    teacher_action: Any = None
    teacher_confidence: Any = None
