"""Scripted policies solve the Fetch tasks: the tasks are solvable in their time limits,
and success is measured on the right positions (SPEC F: the final step)."""

from __future__ import annotations

import functools

import jax
import numpy as np
import pytest

import jaxsafe.envs as E
from jaxsafe.envs.scripted import scripted_policy

EPISODES = 32


@functools.cache
def rollout(name: str):
    env = E.make(name, auto_reset=False)
    policy = scripted_policy(env)

    @jax.jit
    def run(key):
        state = jax.vmap(env.reset)(jax.random.split(key, EPISODES))

        def body(state, _):
            state = jax.vmap(env.step)(state, jax.vmap(policy)(state.obs))
            return state, state.is_success

        state, successes = jax.lax.scan(body, state, None, length=env.episode_length)
        return state, successes

    return run


@pytest.mark.parametrize(
    "name, floor",
    # Measured on a 2-core CPU: 32/32, 32/32 and 29/32 (the barrier pusher has no
    # recovery when the object turns against the barrier end).
    [("FetchReach", 1.0), ("FetchPush", 0.9), ("FetchPushBarrier", 0.7)],
)
def test_scripted_policy_solves_the_task(name, floor):
    state, successes = rollout(name)(jax.random.PRNGKey(0))
    final = np.asarray(state.is_success)
    assert final.mean() >= floor, (name, final.mean())
    # Success is the final step's (SPEC F) and not a fluke of one step.
    assert np.all(np.asarray(successes)[-5:].astype(bool)[:, final.astype(bool)])


def test_a_random_policy_does_not_solve_push():
    """The floor above means something: random actions rarely push the object there."""
    env = E.make("FetchPush", auto_reset=False)

    @jax.jit
    def run(key):
        key_reset, key_act = jax.random.split(key)
        state = jax.vmap(env.reset)(jax.random.split(key_reset, EPISODES))

        def body(state, k):
            action = jax.random.uniform(k, (EPISODES, 4), minval=-1.0, maxval=1.0)
            return jax.vmap(env.step)(state, action), None

        state, _ = jax.lax.scan(body, state, jax.random.split(key_act, env.episode_length))
        return state.is_success

    assert float(np.mean(run(jax.random.PRNGKey(0)))) < 0.5


def test_unknown_env_has_no_scripted_policy():
    with pytest.raises(ValueError, match="no scripted policy for env 'PointReach'.*FetchPush"):
        scripted_policy("PointReach")
