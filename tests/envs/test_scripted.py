"""Scripted policies solve the Fetch tasks: the tasks are solvable in their time limits,
and success is measured on the right positions (SPEC F: the final step)."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxsafe.envs as E
from jaxsafe.envs.scripted import scripted_policy

EPISODES = 32


@functools.cache
def rollout(name: str):
    """``run(key, random)``: EPISODES episodes of the scripted policy, or of uniform random
    actions when ``random`` is true (a traced flag: one compile serves both)."""
    env = E.make(name, auto_reset=False)
    policy = scripted_policy(env)

    @jax.jit
    def run(key, random):
        key_reset, key_act = jax.random.split(key)
        state = jax.vmap(env.reset)(jax.random.split(key_reset, EPISODES))

        def body(state, k):
            noise = jax.random.uniform(k, (EPISODES, 4), minval=-1.0, maxval=1.0)
            action = jnp.where(random, noise, jax.vmap(policy)(state.obs))
            state = jax.vmap(env.step)(state, action)
            return state, state.is_success

        keys = jax.random.split(key_act, env.episode_length)
        state, successes = jax.lax.scan(body, state, keys)
        return state, successes

    return run


@pytest.mark.slow
@pytest.mark.parametrize(
    "name, floor",
    # Measured on a 2-core CPU: 32/32, 32/32 and 29/32 (the barrier pusher has no
    # recovery when the object turns against the barrier end).
    [("FetchReach", 1.0), ("FetchPush", 0.9), ("FetchPushBarrier", 0.7)],
)
def test_scripted_policy_solves_the_task(name, floor):
    state, successes = rollout(name)(jax.random.PRNGKey(0), False)
    final = np.asarray(state.is_success)
    assert final.mean() >= floor, (name, final.mean())
    # Success is the final step's (SPEC F) and not a fluke of one step.
    assert np.all(np.asarray(successes)[-5:].astype(bool)[:, final.astype(bool)])


def test_a_random_policy_does_not_solve_push():
    """The floor above means something: random actions rarely push the object there."""
    state, _ = rollout("FetchPush")(jax.random.PRNGKey(0), True)
    assert float(np.mean(np.asarray(state.is_success))) < 0.5


def test_unknown_env_has_no_scripted_policy():
    with pytest.raises(ValueError, match="no scripted policy for env 'PointReach'.*FetchPush"):
        scripted_policy("PointReach")
