"""Hindsight experience replay and n-step returns, sampled on device.

:func:`make_goal_replay` wraps the flat ring buffer of :mod:`jaxsafe.replay` and keeps
its :class:`~jaxsafe.replay.Replay` interface; only ``sample`` differs, and it runs
inside the compiled program.

Layout it relies on. ``loop.iterate`` adds the ``E = num_envs`` transitions of one
iteration with one ``add``, at consecutive slots, so the same env's next transition is
``E`` slots later: slot ``i`` at episode step ``t`` is followed by slot ``(i + k E) mod
C`` at step ``t + k`` as long as the episode goes on. Each stored transition carries
``episode_step`` (the env's step count at ``s_t``, 0 after a reset). A slot ``k``
iterations away is a transition of the same episode exactly when

* it has been written and not overwritten since: ``k E <= age(i)`` for ``k >= 0`` (the
  ``age(i) = (insert_position - 1 - i) mod C`` writes after slot ``i``), and ``age(i) +
  |k| E <= size - 1`` for ``k < 0``;
* its ``episode_step`` is ``t + k``: a reset in between restarts the count at 0, so the
  count can only match when no episode boundary lies between the two.

Both conditions hold for ``k = 0`` and, going forward, stay false once false, so the
newest stored step of the sample's episode is found by a binary search over
``k in [0, episode_length)`` (``ceil(log2(episode_length))`` gathers of int32), and the
oldest one is ``min(t, (size - 1 - age) // E)`` steps back (episodes start at step 0).

Hindsight relabelling (``strategy``; the agent input is ``flatten_obs``, so the
desired goal is the last ``G = 3`` entries of ``obs`` and ``next_obs`` and the achieved
goal the ``G`` before them). The first ``round(ratio * B)`` samples of every batch are
relabelled (an exact count; the batch indices are i.i.d., so which ones does not
matter) with the achieved goal of ``next_obs`` at step ``t' = t + k`` of the same
episode:

* ``future``: ``k`` uniform in ``[0, last]``, ``last`` the newest stored step of the
  episode (its final step once it has ended); as in the original HER, ``t' = t`` (the
  goal reached by this very step) is included;
* ``final``: ``k = last``;
* ``episode``: ``k`` uniform over every stored step of the episode, earlier ones
  included.

``k = 0`` is always a valid candidate, so every one of those samples gets a goal of
its own episode. The goal replaces the desired goal of ``obs`` and ``next_obs``, the
reward is recomputed with the env's ``compute_reward(achieved_goal, desired_goal)`` and
the cost, which does not depend on the goal, is kept. ``teacher_reward`` is not
recomputed, which is why the config refuses hindsight replay with a teacher.

n-step returns (``n_step = N > 1``): from a sampled slot the window takes the next
``N`` stored steps of the same env while they are of the same episode and stored
(``n_eff <= N`` steps, at least 1). ``reward``, ``cost`` and ``teacher_reward`` become
the sums ``sum_m gamma^m x_m`` (each reward recomputed for a relabelled goal),
``next_obs``, ``terminated`` and ``truncated`` those of the window's last step, and the
batch carries ``discount = gamma ** n_eff``, which the SAC critic targets use instead of
``gamma``. An episode end inside the window ends the window: a truncation bootstraps
from the true final observation (``terminated`` false), a termination does not. Every
training-reward composition of :func:`jaxsafe.algos.safety.compose_reward` is linear in
(reward, cost, teacher_reward) with per-episode weights, so summing before composing
gives the n-step return of the composed reward.

Shapes use ``C`` capacity, ``E`` envs per ``add``, ``B`` batch size, ``O`` obs size,
``G`` goal size and ``K`` the episode length.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from jaxsafe.config_checks import check_goal_replay_options
from jaxsafe.replay import Replay, ReplayState, gather, make_replay
from jaxsafe.types import PRNGKey, Transition

GOAL_DIM = 3
"""Size of the achieved and desired goals of the Fetch tasks (``flatten_obs``)."""


def goal_env_method(env, method: str, needed_by: str, off: str) -> Callable:
    """The goal env's ``method``, or a ValueError naming the env, who needs it
    (``needed_by``) and the flag that turns that off (``off``)."""
    found = getattr(env, method, None)
    if not callable(found):
        name = getattr(env, "name", type(env).__name__)
        raise ValueError(
            f"{needed_by} needs the env's {method}; env {name!r} has none. Use {off} or a "
            "goal env (FetchReach, FetchPush, FetchPushBarrier)"
        )
    return found


def env_reward_fn(env) -> Callable[[jax.Array, jax.Array], jax.Array]:
    """The env's ``compute_reward(achieved_goal, desired_goal)`` (hindsight replay).

    Raises:
        ValueError: the env has none (naming it).
    """
    return goal_env_method(
        env,
        "compute_reward",
        "hindsight replay (to recompute rewards for relabelled goals)",
        "--her none",
    )


def make_goal_replay(
    capacity: int,
    example: Transition,
    *,
    num_envs: int,
    episode_length: int,
    strategy: str = "none",
    ratio: float = 0.8,
    n_step: int = 1,
    compute_reward: Callable[[jax.Array, jax.Array], jax.Array] | None = None,
    goal_dim: int = GOAL_DIM,
    check_memory: bool = True,
    num_buffers: int = 1,
) -> Replay:
    """A ring buffer whose ``sample`` relabels goals and/or forms n-step returns.

    Args:
        capacity: ``C``.
        example: one unbatched transition with a flat ``obs`` float[O] (``O >= 2 G``)
            and an int32 ``episode_step``.
        num_envs: ``E``, the transitions of one ``add`` (one per env, in env order).
        episode_length: ``K``, the env's time limit (``episode_step < K``).
        strategy: ``none``, ``future``, ``final`` or ``episode`` (module docstring).
        ratio: share of each batch that is relabelled, in [0, 1].
        n_step: ``N >= 1``, steps per return.
        compute_reward: ``(achieved [..., G], desired [..., G]) -> [...]``, the env's
            reward (needed unless ``strategy`` is ``none``).
        goal_dim: ``G``.
        check_memory: see :func:`jaxsafe.replay.make_replay`.
        num_buffers: see :func:`jaxsafe.replay.make_replay`.

    Returns:
        A :class:`~jaxsafe.replay.Replay` whose ``sample(state, key, batch_size,
        gamma=None)`` needs the traced ``gamma`` float32[] when ``n_step > 1``.

    Raises:
        ValueError: bad options or an example without the fields this needs.
    """
    check_goal_replay_options(strategy, ratio, n_step)
    if isinstance(num_envs, bool) or not isinstance(num_envs, int) or num_envs < 1:
        raise ValueError(f"num_envs must be an int >= 1, got {num_envs!r}")
    if (
        isinstance(episode_length, bool)
        or not isinstance(episode_length, int)
        or episode_length < 1
    ):
        raise ValueError(f"episode_length must be an int >= 1, got {episode_length!r}")
    if example.episode_step is None:
        raise ValueError(
            "the goal replay needs transitions with episode_step (loop.example_transition("
            "..., episode_step=True))"
        )
    relabel = strategy != "none"
    if relabel:
        if compute_reward is None:
            raise ValueError(f"her strategy {strategy!r} needs the env's compute_reward")
        obs_shape = tuple(np.shape(example.obs)) if not isinstance(example.obs, dict) else None
        if obs_shape is None or len(obs_shape) != 1 or obs_shape[0] < 2 * goal_dim:
            raise ValueError(
                f"hindsight replay needs flat observations concat(observation, achieved_goal, "
                f"desired_goal) of at least {2 * goal_dim} entries, got obs of shape "
                f"{obs_shape if obs_shape is not None else 'dict'}"
            )
    base = make_replay(capacity, example, check_memory=check_memory, num_buffers=num_buffers)
    capacity = base.capacity
    search_steps = math.ceil(math.log2(episode_length)) if episode_length > 1 else 0
    achieved = slice(-2 * goal_dim, -goal_dim)

    def sample(
        state: ReplayState, key: PRNGKey, batch_size: int, gamma: jax.Array | None = None
    ) -> Transition:
        """Uniform sample, relabelled and/or n-step (module docstring).

        Args:
            state: the buffer.
            key: PRNG key.
            batch_size: ``B`` (static Python int >= 1).
            gamma: float32[], the discount (needed with ``n_step > 1``).

        Returns:
            Transitions with leaves ``[B, ...]`` (plus ``discount`` float32[B] with
            ``n_step > 1``).
        """
        if (
            isinstance(batch_size, bool)
            or not isinstance(batch_size, int | np.integer)
            or batch_size < 1
        ):
            raise ValueError(f"batch_size must be a static int >= 1, got {batch_size!r}")
        if n_step > 1 and gamma is None:
            raise ValueError(f"n_step={n_step} sampling needs gamma (sample(..., gamma=))")
        batch_size = int(batch_size)
        key_index, key_goal = jax.random.split(key)
        index = jax.random.randint(
            key_index, (batch_size,), 0, jnp.maximum(state.size, 1), dtype=jnp.int32
        )
        data = state.data
        batch = gather(data, index)
        step = batch.episode_step
        age = (state.insert_position - 1 - index) % capacity

        def slot(offset: jax.Array | int) -> jax.Array:
            return (index + offset * num_envs) % capacity

        def same_episode_ahead(offset: jax.Array | int) -> jax.Array:
            """bool[B]: step ``t + offset`` of the sample's episode is stored."""
            stored = offset * num_envs <= age
            return stored & (jnp.take(data.episode_step, slot(offset)) == step + offset)

        goal = batch.obs[:, -goal_dim:]
        relabelled = jnp.zeros((batch_size,), bool)
        if relabel:
            offset = relabel_offsets(
                strategy, key_goal, same_episode_ahead, step, age, state.size, batch_size
            )
            relabelled = jnp.arange(batch_size) < round_half_up(ratio * batch_size)
            new_goal = jnp.take(data.next_obs, slot(offset), axis=0)[:, achieved]
            goal = jnp.where(relabelled[:, None], new_goal, goal)

        def reward_for_goal(next_obs_achieved: jax.Array, stored: jax.Array) -> jax.Array:
            if not relabel:
                return stored
            recomputed = compute_reward(next_obs_achieved, goal).astype(stored.dtype)
            return jnp.where(relabelled, recomputed, stored)

        if n_step == 1:
            reward = reward_for_goal(batch.next_obs[:, achieved], batch.reward)
            out, next_obs = batch._replace(reward=reward), batch.next_obs
        else:
            # The window: steps m = 0..N-1 while they are stored steps of the episode.
            gamma = jnp.asarray(gamma, jnp.float32)
            inside = jnp.ones((batch_size,), bool)
            last = jnp.zeros((batch_size,), jnp.int32)
            sums = {name: jnp.zeros((batch_size,), jnp.float32) for name in _SUMMED}
            for m in range(n_step):
                if m > 0:
                    inside = inside & same_episode_ahead(m)
                    last = jnp.where(inside, m, last)
                slots = slot(m)
                weight = jnp.where(inside, gamma**m, 0.0)
                for name in _SUMMED:
                    value = jnp.take(getattr(data, name), slots).astype(jnp.float32)
                    if name == "reward" and relabel:
                        achieved_m = jnp.take(data.next_obs, slots, axis=0)[:, achieved]
                        value = reward_for_goal(achieved_m, value)
                    sums[name] = sums[name] + weight * value
            end = gather(data, slot(last))
            out = batch._replace(
                reward=sums["reward"],
                cost=sums["cost"],
                teacher_reward=sums["teacher_reward"],
                terminated=end.terminated,
                truncated=end.truncated,
                next_obs=end.next_obs,
                discount=gamma ** (last + 1).astype(jnp.float32),
            )
            next_obs = end.next_obs
        if relabel:
            out = out._replace(
                obs=out.obs.at[:, -goal_dim:].set(goal),
                next_obs=next_obs.at[:, -goal_dim:].set(goal),
            )
        return out

    def relabel_offsets(strategy, key, same_episode_ahead, step, age, size, batch_size):
        """int32[B]: the offset ``k`` (in iterations) of each sample's goal step."""
        lo = jnp.zeros((batch_size,), jnp.int32)  # valid: the sample itself
        hi = jnp.full((batch_size,), episode_length, jnp.int32)  # invalid: step >= K
        for _ in range(search_steps):
            mid = (lo + hi) // 2
            valid = same_episode_ahead(mid)
            lo = jnp.where(valid, mid, lo)
            hi = jnp.where(valid, hi, mid)
        last = lo
        if strategy == "final":
            return last
        first = jnp.zeros_like(last)
        if strategy == "episode":
            back = jnp.minimum(step, (size - 1 - age) // num_envs)
            first = -jnp.maximum(back, 0)
        u = jax.random.uniform(key, (batch_size,))
        span = (last - first + 1).astype(jnp.float32)
        return first + jnp.minimum(jnp.floor(u * span).astype(jnp.int32), last - first)

    return Replay(
        init=base.init,
        add=base.add,
        sample=sample,
        can_sample=base.can_sample,
        capacity=capacity,
        nbytes=base.nbytes,
    )


_SUMMED = ("reward", "cost", "teacher_reward")
"""The per-step terms an n-step return sums (discounted)."""


def round_half_up(x: float) -> int:
    """``floor(x + 0.5)``: the relabelled count of a batch (Python's round is banker's)."""
    return int(math.floor(x + 0.5))
