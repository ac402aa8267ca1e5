"""Replay buffer: dtypes, ring order, sampling support, memory check."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxsafe import replay as replay_lib
from jaxsafe.replay import make_replay, replay_bytes
from jaxsafe.types import Transition


def example_transition(obs_dim=4, pixels=False):
    obs = jnp.zeros((obs_dim,), jnp.float32)
    if pixels:
        obs = {"state": obs, "pixels": jnp.zeros((8, 8, 9), jnp.uint8)}
    return Transition(
        obs=obs,
        action=jnp.zeros((2,), jnp.float32),
        reward=jnp.zeros((), jnp.float32),
        cost=jnp.zeros((), jnp.float32),
        teacher_reward=jnp.zeros((), jnp.float32),
        terminated=jnp.zeros((), bool),
        truncated=jnp.zeros((), bool),
        next_obs=obs,
    )


def numbered(start, num, pixels=False):
    """``num`` transitions whose every field encodes its id ``start + i``."""
    ids = jnp.arange(start, start + num, dtype=jnp.float32)
    obs = jnp.broadcast_to(ids[:, None], (num, 4))
    if pixels:
        frames = jnp.broadcast_to(
            (ids % 256).astype(jnp.uint8)[:, None, None, None], (num, 8, 8, 9)
        )
        obs = {"state": obs, "pixels": frames}
    return Transition(
        obs=obs,
        action=jnp.broadcast_to(ids[:, None], (num, 2)),
        reward=ids,
        cost=-ids,
        teacher_reward=2 * ids,
        terminated=(ids % 2 == 0),
        truncated=(ids % 3 == 0),
        next_obs=jax.tree.map(lambda x: x + 1, obs),
    )


def test_dtypes_and_shapes_are_preserved_through_add_and_sample():
    replay = make_replay(16, example_transition(pixels=True))
    state = replay.init()
    assert state.data.obs["pixels"].dtype == jnp.uint8
    assert state.data.obs["pixels"].shape == (16, 8, 8, 9)
    assert state.data.terminated.dtype == jnp.bool_
    state = jax.jit(replay.add)(state, numbered(1, 5, pixels=True))
    batch = jax.jit(replay.sample, static_argnums=2)(state, jax.random.PRNGKey(0), 7)
    assert batch.obs["pixels"].dtype == jnp.uint8 and batch.obs["pixels"].shape == (7, 8, 8, 9)
    assert batch.obs["state"].dtype == jnp.float32 and batch.obs["state"].shape == (7, 4)
    assert batch.terminated.dtype == jnp.bool_ and batch.truncated.dtype == jnp.bool_
    assert batch.reward.shape == (7,)
    # Fields of one sample stay aligned (same id everywhere).
    ids = np.asarray(batch.reward)
    np.testing.assert_array_equal(np.asarray(batch.obs["pixels"])[:, 0, 0, 0], ids.astype(np.uint8))
    np.testing.assert_array_equal(np.asarray(batch.obs["state"])[:, 0], ids)
    np.testing.assert_array_equal(np.asarray(batch.next_obs["state"])[:, 0], ids + 1)
    np.testing.assert_array_equal(np.asarray(batch.terminated), ids % 2 == 0)


def test_ring_overwrite_order_and_wrap_boundary():
    replay = make_replay(5, example_transition())
    state = replay.init()
    state = replay.add(state, numbered(1, 3))  # slots 0..2 <- 1, 2, 3
    assert int(state.insert_position) == 3 and int(state.size) == 3
    state = replay.add(state, numbered(4, 3))  # slots 3, 4, 0 <- 4, 5, 6 (crosses the end)
    np.testing.assert_array_equal(np.asarray(state.data.reward), [6, 2, 3, 4, 5])
    assert int(state.insert_position) == 1 and int(state.size) == 5
    state = replay.add(state, numbered(7, 5))  # E == C: a full lap from slot 1
    np.testing.assert_array_equal(np.asarray(state.data.reward), [11, 7, 8, 9, 10])
    np.testing.assert_array_equal(np.asarray(state.data.cost), -np.asarray(state.data.reward))
    assert int(state.insert_position) == 1 and int(state.size) == 5


def test_sample_is_uniform_over_the_filled_part_only():
    replay = make_replay(100, example_transition())
    state = replay.add(replay.init(), numbered(1, 7))
    assert bool(replay.can_sample(state, 7)) and not bool(replay.can_sample(state, 8))
    batch = replay.sample(state, jax.random.PRNGKey(1), 7000)
    ids = np.asarray(batch.reward)
    assert set(np.unique(ids)) == set(range(1, 8))  # never an empty (zero) slot
    counts = np.bincount(ids.astype(int), minlength=8)[1:]
    assert counts.min() > 800 and counts.max() < 1200  # 1000 expected each


def test_add_validates_the_batch():
    replay = make_replay(4, example_transition())
    state = replay.init()
    with pytest.raises(ValueError, match="E <= capacity"):
        replay.add(state, numbered(0, 5))
    bad_dtype = numbered(0, 2)._replace(terminated=jnp.zeros((2,), jnp.float32))
    with pytest.raises(ValueError, match="dtype"):
        replay.add(state, bad_dtype)
    bad_shape = numbered(0, 2)._replace(action=jnp.zeros((2, 3), jnp.float32))
    with pytest.raises(ValueError, match="shape"):
        replay.add(state, bad_shape)
    with pytest.raises(ValueError, match="batch_size"):
        replay.sample(state, jax.random.PRNGKey(0), 0)


@pytest.mark.parametrize("capacity", [0, -3, 2.5, True])
def test_bad_capacity_is_rejected(capacity):
    with pytest.raises(ValueError, match="capacity"):
        make_replay(capacity, example_transition())


def test_replay_bytes_counts_each_leaf_with_its_own_dtype():
    example = jax.tree.map(
        lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), example_transition(pixels=True)
    )
    per_obs = 4 * 4 + 8 * 8 * 9  # float32 state + uint8 pixels
    per_transition = 2 * per_obs + 2 * 4 + 3 * 4 + 2 * 1
    assert replay_bytes(10, example) == 10 * per_transition
    assert make_replay(10, example).nbytes == 10 * per_transition


def test_memory_check_raises_for_an_impossible_capacity():
    example = example_transition(obs_dim=100_000)  # 800 kB per transition
    with pytest.raises(ValueError) as info:
        make_replay(2_000_000_000, example)  # ~1.6 PB
    message = str(info.value)
    assert "needs" in message and "free" in message and "--replay-capacity" in message


def test_memory_check_uses_free_device_memory(monkeypatch):
    monkeypatch.setattr(replay_lib, "free_device_memory", lambda device=None: (1000, "fake device"))
    example = example_transition()  # 4*4*2 + 8 + 12 + 2 = 54 bytes
    make_replay(18, example)  # 972 bytes fit
    with pytest.raises(ValueError, match="fake device"):
        make_replay(19, example)
    with pytest.raises(ValueError, match="at most ~9"):
        make_replay(10, example, num_buffers=2)
    make_replay(19, example, check_memory=False)


def test_free_device_memory_reads_accelerator_stats():
    class FakeDevice:
        platform, id, device_kind = "gpu", 0, "Fake H100"

        def memory_stats(self):
            return {"bytes_limit": 100, "bytes_in_use": 30}

    free, where = replay_lib.free_device_memory(FakeDevice())
    assert free == 70 and "Fake H100" in where
