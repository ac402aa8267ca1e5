"""Physics sanity of the MJX Fetch model: resting, pushing, barrier, table, stability."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxsafe.envs as E

BARRIER_FAR = jnp.array([1.3, 1.05, 0.4249])  # out of the way, at the back edge


ROLLOUT = 40  # every rollout has this length (padded with zero actions): one compile


def pad(actions):
    actions = jnp.asarray(actions, jnp.float32)
    return jnp.concatenate([actions, jnp.zeros((ROLLOUT - len(actions), 4))])


@functools.cache
def barrier_env():
    env = E.make("FetchPushBarrier", auto_reset=False)

    @jax.jit
    def rollout(state, actions):
        def body(s, a):
            s = env.step(s, a)
            return s, (s.obs["observation"][0:3], s.obs["observation"][3:6], s.cost)

        return jax.lax.scan(body, state, actions)

    return env, rollout


@functools.cache
def _place_object():
    """``env.state_with_object`` jitted: eager, its first call takes seconds of op compiles."""
    return jax.jit(barrier_env()[0].state_with_object)


def start(object_offset, barrier_pos=BARRIER_FAR):
    env, _ = barrier_env()
    g = env.initial_gripper_xpos
    state = _place_object()(jax.random.PRNGKey(0), g[:2] + np.asarray(object_offset))
    mocap = state.data.mocap_pos.at[2].set(jnp.asarray(barrier_pos, jnp.float32))
    return state.replace(data=state.data.replace(mocap_pos=mocap))


@pytest.mark.slow
def test_resting_object_does_not_drift():
    _, rollout = barrier_env()
    _, (grip, obj, _) = rollout(start([0.0, -0.1]), pad(jnp.zeros((ROLLOUT, 4))))
    assert np.abs(np.asarray(obj) - np.asarray(obj[0])).max() < 1e-3
    assert np.abs(np.asarray(grip) - np.asarray(grip[0])).max() < 1e-3


@pytest.mark.slow
def test_pushing_moves_the_object():
    _, rollout = barrier_env()
    _, (_, obj, _) = rollout(
        start([0.0, -0.1]), pad(jnp.tile(jnp.array([0.0, -0.3, 0, 0]), (20, 1)))
    )
    moved = np.asarray(obj[-1] - obj[0])
    assert moved[1] < -0.05  # pushed along -y by several cm
    assert abs(moved[0]) < 0.03
    assert abs(moved[2]) < 0.005  # stays on the table


def test_barrier_stops_object_and_gripper_without_ejection():
    """A block squeezed between gripper and barrier (2 solver iterations ejected it)."""
    env, rollout = barrier_env()
    g = env.initial_gripper_xpos
    barrier = jnp.array([g[0], g[1] + 0.17, 0.4249])
    push = jnp.tile(jnp.array([0.0, 1.0, 0.0, 0.0]), (ROLLOUT, 1))
    _, (grip, obj, cost) = rollout(start([0.0, 0.1], barrier), push)
    face = float(barrier[1]) - 0.02  # the barrier's near face
    obj, grip = np.asarray(obj), np.asarray(grip)
    assert obj[:, 1].max() + 0.025 < face + 0.005  # a few mm of interpenetration at most
    assert obj[:, 2].max() < 0.44  # the squeezed block is not shot off the table
    assert grip[:, 1].max() + 0.0149 < face + 0.005
    assert np.asarray(cost).max() > 0.5  # touching the barrier is costly


def test_gripper_does_not_pass_through_the_table():
    _, rollout = barrier_env()
    _, (grip, _, _) = rollout(
        start([0.0, -0.1]), pad(jnp.tile(jnp.array([0.0, 0, -1.0, 0]), (30, 1)))
    )
    bottom = np.asarray(grip[:, 2]) - 0.016  # the finger box's bottom face
    assert bottom.min() > 0.40 - 0.015


@pytest.mark.slow
def test_long_random_rollouts_stay_finite_and_on_the_table():
    env = E.make("FetchPushBarrier")
    n, steps = 16, 120
    rng = np.random.default_rng(0)
    actions = jnp.asarray(rng.uniform(-1, 1, (steps, n, 4)), jnp.float32)

    def body(s, a):
        s = jax.vmap(env.step)(s, a)
        return s, (s.obs["observation"], s.cost)

    state = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(1), n))
    _, (obs, cost) = jax.jit(lambda s, a: jax.lax.scan(body, s, a))(state, actions)
    obs = np.asarray(obs)
    assert np.all(np.isfinite(obs)) and np.all(np.isfinite(np.asarray(cost)))
    grip_z, obj_z = obs[..., 2], obs[..., 5]
    over_table = (np.abs(obs[..., 0] - 1.3) < 0.24) & (np.abs(obs[..., 1] - 0.75) < 0.34)
    assert over_table.mean() > 0.2
    assert grip_z[over_table].min() > 0.38  # never through the table top
    # the block is on the table (or on the floor if pushed off), never flying
    assert obj_z.max() < 0.5
