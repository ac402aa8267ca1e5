"""Exploratory behaviour goals: episodes that aim at the sparse edge of what was achieved.

With hindsight replay the critic learns to reach any goal the replay has achieved, but
the behaviour still aims at the task's goals. On FetchPushBarrier those lie behind a
barrier that random actions never get the block round, so every achieved goal lies on
the near side and the agents learn to leave the block be (results.md, Table 5.4 from
random actions). ``--explore-goals frontier`` gives a share ``--explore-goal-ratio`` of
the episodes that start in an iteration a behaviour goal of their own: an achieved goal
from the replay where the achieved goals so far are sparsest. Reaching such goals moves
the set of achieved goals outwards (along the barrier face, round its corner, ...), and
hindsight relabelling turns each new reach into training data for every goal near it.
This is the idea of MEGA (Pitis, Chan, Zhao, Stadie and Ba, 2020: "Maximum Entropy Gain
Exploration for Long Horizon Multi-goal Reinforcement Learning"), without its
achievability filter (MEGA drops candidates whose Q-value says the agent cannot reach
them; here the tournament below only prefers sparse ones).

Selection, for each env whose episode has just started (all inside the program, after
the iteration's transitions are stored):

* ``K`` candidates drawn uniformly from the achieved goals of the stored ``next_obs``
  (the entries ``[-2 G, -G)`` of the flat observation, :mod:`jaxsafe.her`'s layout);
* the log-density of each under a Gaussian kernel density estimate over ``R`` reference
  achieved goals, also drawn uniformly from the buffer, with distances in units of the
  reference goals' spread (:func:`log_density`) and bandwidth ``h``;
* the candidate of the lowest density is the goal (a tournament of ``K``).

A behaviour goal changes the episode's desired goal (observation, goal marker and the
goal the env computes rewards and success for) and nothing else: the object, the
barrier and the cost are the task's. Evaluation always uses the task's goals; the
training episode statistics (``train/success_rate``, returns) include the behaviour-goal
episodes. The random stream is folded from the loop key, so the actions and updates of
a run draw the same numbers as without exploration.
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp

from jaxsafe.her import GOAL_DIM, goal_env_method

CANDIDATES = 16
"""``K``: candidates per new episode (the tournament size)."""
REFERENCES = 1024
"""``R``: reference achieved goals of the density estimate."""
_KEY_SALT = 0x60A1


def log_density(points: jax.Array, references: jax.Array, bandwidth) -> jax.Array:
    """Gaussian-KDE log-density (up to a constant) of ``points`` among ``references``.

    Distances are in units of the references' spread: the root mean square of their
    per-axis standard deviations (at least 1e-6), one scale for every axis, so that an
    axis that hardly moves (the height of a block on the table) counts no more than the
    others.

    Args:
        points: float32[..., G].
        references: float32[R, G].
        bandwidth: the kernel's width in those scaled units.

    Returns:
        float32[...]: ``logsumexp_r(-|x - y_r|^2 / (2 h^2)) - log R``.
    """
    scale = jnp.maximum(jnp.sqrt(jnp.mean(jnp.var(references, axis=0))), 1e-6)
    # One [..., R] term per axis rather than a [..., R, G] difference summed over its
    # size-3 last axis. At 12 agents x 1024 envs that tensor held 604 M floats; the
    # program using it compiled for 1031 s on an H100 (16 min in one XLA reduce fusion,
    # most likely this one) and the density ran several times slower on the CPU
    # (benchmarks/explore_density.py). The same sums; float rounding may differ.
    sq = sum(
        jnp.square((points[..., axis, None] - references[:, axis]) / scale)
        for axis in range(points.shape[-1])
    )
    sq = sq / (2.0 * jnp.square(bandwidth))
    return jax.nn.logsumexp(-sq, axis=-1) - jnp.log(references.shape[0])


def frontier_goals(
    key: jax.Array, next_obs: jax.Array, size: jax.Array, num_goals: int, bandwidth
) -> jax.Array:
    """``num_goals`` behaviour goals, each the sparsest of ``CANDIDATES`` stored ones.

    Gathers ``num_goals * CANDIDATES + REFERENCES`` rows of the buffer and slices the
    achieved goals from them. The density costs
    ``num_goals * CANDIDATES * REFERENCES`` distances (16 M at 1024 envs), so it runs
    every iteration rather than behind a conditional, whose operands XLA may copy.

    Args:
        key: PRNG key.
        next_obs: float32[C, O], the buffer's stored next observations (flat; the
            achieved goal is ``[-2 G, -G)``).
        size: int32[], the filled slots ``[0, size)``; at least 1.
        num_goals: ``E``.
        bandwidth: see :func:`log_density`.

    Returns:
        float32[E, G].
    """
    key_candidates, key_references = jax.random.split(key)
    high = jnp.maximum(size, 1)
    candidates = jax.random.randint(key_candidates, (num_goals, CANDIDATES), 0, high)
    references = jax.random.randint(key_references, (REFERENCES,), 0, high)
    achieved = slice(next_obs.shape[-1] - 2 * GOAL_DIM, next_obs.shape[-1] - GOAL_DIM)
    points = next_obs[candidates][..., achieved]  # [E, K, G]
    density = log_density(points, next_obs[references][:, achieved], bandwidth)  # [E, K]
    pick = jnp.argmin(density, axis=-1)
    return jnp.take_along_axis(points, pick[:, None, None], axis=1)[:, 0]


def make_goal_explorer(config, env) -> Callable | None:
    """``(env_state [E], replay_state, loop_key) -> (env_state, explored bool[E])``, where
    ``explored`` marks the envs whose new episode got a behaviour goal.

    The loop calls it with the buffer that already holds the iteration's transitions: a
    read of the buffer before that in-place write made XLA copy the whole buffer every
    iteration (on the CPU, 1 M FetchPushBarrier slots made an iteration about 50 %
    slower), and the just-ended episodes' last steps are candidates too.

    Returns None for ``explore_goals = "none"``.

    Raises:
        ValueError: the env cannot change an episode's goal (``with_goal``).
    """
    replay_config = config.replay
    if replay_config.explore_goals == "none":
        return None
    with_goal = goal_env_method(
        env, "with_goal", f"--explore-goals {replay_config.explore_goals}", "--explore-goals none"
    )
    set_goal = jax.vmap(with_goal)
    num_envs = config.env.num_envs
    ratio = replay_config.explore_goal_ratio
    bandwidth = replay_config.explore_bandwidth

    def explore(env_state, replay_state, loop_key):
        key_share, key_goals = jax.random.split(jax.random.fold_in(loop_key, _KEY_SALT))
        # The buffer already holds this iteration's transitions, so it is never empty.
        explored = env_state.done.astype(bool) & (
            jax.random.uniform(key_share, (num_envs,)) < ratio
        )

        goals = frontier_goals(
            key_goals, replay_state.data.next_obs, replay_state.size, num_envs, bandwidth
        )
        goals = jnp.where(explored[:, None], goals.astype(jnp.float32), env_state.goal)
        return set_goal(env_state, goals), explored

    return explore
