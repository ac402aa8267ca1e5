"""Pixel replay: stacks and next stacks rebuilt from frames stored once, across episode
boundaries, ring wrap-around and a resume mid-episode; overflow flag; sizes; memory check.

Frames carry their identity: pixel [..., 0] = id % 256, [..., 1] = id // 256, [..., 2] =
env, so a wrong frame anywhere in a stack shows up as a mismatch.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxsafe.pixel_replay import make_pixel_replay, pixel_replay_bytes
from jaxsafe.types import Transition

K = 3  # frames per stack
HW = 2  # tiny images


def _frame(frame_id: int, env: int) -> np.ndarray:
    frame = np.zeros((HW, HW, 3), np.uint8)
    frame[..., 0], frame[..., 1], frame[..., 2] = frame_id % 256, frame_id // 256, env
    return frame


class StackSim:
    """Numpy model of the pixel wrapper: reset repeats the first frame, auto-reset keeps the
    finished episode's stack in final_obs. ``lengths[e]`` lists env e's episode lengths."""

    def __init__(self, lengths, start_stacks=None):
        self.lengths = [list(ls) for ls in lengths]
        self.num_envs = len(lengths)
        self.next_id = 1
        self.step_in_episode = [0] * self.num_envs
        self.episode = [0] * self.num_envs
        self.stacks = []
        for e in range(self.num_envs):
            if start_stacks is None:
                self.stacks.append([self._render(e)] * K)
            else:  # mid-episode start (a resume without the buffer): distinct frames
                self.stacks.append([self._render(e) for _ in range(K)])

    def _render(self, env):
        frame = _frame(self.next_id, env)
        self.next_id += 1
        return frame

    def step(self):
        """One step of every env -> (obs stacks, next stacks, done, robot, next robot)."""
        obs, nxt, done = [], [], []
        for e in range(self.num_envs):
            stack = self.stacks[e]
            final = stack[1:] + [self._render(e)]
            self.step_in_episode[e] += 1
            length = self.lengths[e][self.episode[e] % len(self.lengths[e])]
            ended = self.step_in_episode[e] >= length
            obs.append(np.concatenate(stack, -1))
            nxt.append(np.concatenate(final, -1))
            done.append(ended)
            if ended:
                self.episode[e] += 1
                self.step_in_episode[e] = 0
                self.stacks[e] = [self._render(e)] * K
            else:
                self.stacks[e] = final
        return np.stack(obs), np.stack(nxt), np.array(done)


def _transition(obs, nxt, done, step):
    num = obs.shape[0]
    ids = np.arange(num, dtype=np.float32) + 100 * step
    return Transition(
        obs={"pixels": jnp.asarray(obs), "robot": jnp.asarray(np.tile(ids[:, None], (1, 2)))},
        action=jnp.asarray(np.tile(ids[:, None], (1, 4))),
        reward=jnp.asarray(ids),
        cost=jnp.asarray(-ids),
        teacher_reward=jnp.zeros((num,), jnp.float32),
        terminated=jnp.asarray(done & (np.arange(num) == 1)),  # env 1 "terminates"
        truncated=jnp.asarray(done & (np.arange(num) != 1)),
        next_obs={"pixels": jnp.asarray(nxt), "robot": jnp.asarray(np.tile(ids[:, None] + 0.5, (1, 2)))},
    )


def _example(num_envs=2):
    return jax.tree.map(lambda x: x[0], _transition(*StackSim([[2]] * num_envs).step(), 0))


@pytest.fixture(scope="module")
def jitted():
    cache = {}

    def get(capacity, num_envs=2, min_episode_length=1):
        key = (capacity, num_envs, min_episode_length)
        if key not in cache:
            replay = make_pixel_replay(capacity, _example(num_envs), num_envs=num_envs,
                                       min_episode_length=min_episode_length)
            cache[key] = (replay, jax.jit(replay.add), jax.jit(replay.gather))
        return cache[key]

    return get


def _run(jitted, sim, steps, capacity, min_episode_length=1):
    replay, add, gather = jitted(capacity, sim.num_envs, min_episode_length)
    state = replay.init()
    truth = []
    for step in range(steps):
        transition = _transition(*sim.step(), step)
        truth.append(transition)
        state = add(state, transition)
    return replay, gather, state, truth


def _check_stored(replay, gather, state, truth):
    """Every stored transition equals the ground truth of its time step."""
    rows, num_envs = replay.capacity // replay.num_envs, replay.num_envs
    stored_rows = int(state.size) // num_envs
    assert stored_rows == min(len(truth), rows)
    position = int(state.insert_position)
    steps = range(len(truth) - stored_rows, len(truth))
    for step in steps:
        row = step % rows
        batch = gather(state, jnp.arange(num_envs) + row * num_envs)
        expected = truth[step]
        for name, got, want in [
            ("obs", batch.obs["pixels"], expected.obs["pixels"]),
            ("next_obs", batch.next_obs["pixels"], expected.next_obs["pixels"]),
            ("robot", batch.obs["robot"], expected.obs["robot"]),
            ("next_robot", batch.next_obs["robot"], expected.next_obs["robot"]),
            ("action", batch.action, expected.action),
            ("reward", batch.reward, expected.reward),
            ("terminated", batch.terminated, expected.terminated),
            ("truncated", batch.truncated, expected.truncated),
        ]:
            np.testing.assert_array_equal(np.asarray(got), np.asarray(want),
                                          err_msg=f"{name} of step {step} (row {row})")
    assert position == len(truth) % rows


def test_stacks_and_next_stacks_across_episode_boundaries(jitted):
    # env 0: episodes of 3, 1, 4 steps; env 1: 2, 2, 1 (a 1-step episode: its stack is
    # the reset frame repeated and its next stack ends with the final frame).
    sim = StackSim([[3, 1, 4], [2, 2, 1]])
    replay, gather, state, truth = _run(jitted, sim, steps=9, capacity=20)
    _check_stored(replay, gather, state, truth)
    assert not bool(state.frame_overflow)
    # Spot check by hand: env 0, step 3 is the 1-step episode [g, g, g] -> [g, g, f].
    step3 = gather(state, jnp.array([3 * 2]))
    frames = np.asarray(step3.obs["pixels"][0]).reshape(HW, HW, K, 3)[0, 0, :, 0]
    next_frames = np.asarray(step3.next_obs["pixels"][0]).reshape(HW, HW, K, 3)[0, 0, :, 0]
    assert frames[0] == frames[1] == frames[2] and next_frames[:2].tolist() == [frames[0]] * 2
    assert next_frames[2] != frames[2]


def test_ring_wrap_around_keeps_the_newest_transitions_exact(jitted):
    sim = StackSim([[3, 1, 4], [2, 2, 1]])
    replay, gather, state, truth = _run(jitted, sim, steps=23, capacity=10)  # 5 rows
    assert replay.capacity == 10 and int(state.size) == 10
    _check_stored(replay, gather, state, truth)
    assert not bool(state.frame_overflow)


def test_fresh_buffer_mid_episode_stores_the_whole_first_stack(jitted):
    """A resume without the buffer starts in the middle of episodes: stacks stay exact."""
    sim = StackSim([[5], [4]], start_stacks="distinct")
    replay, gather, state, truth = _run(jitted, sim, steps=6, capacity=20)
    first = np.asarray(truth[0].obs["pixels"][0]).reshape(HW, HW, K, 3)[0, 0, :, 0]
    assert len(set(first.tolist())) == K  # three different frames
    _check_stored(replay, gather, state, truth)


def test_short_episodes_set_the_overflow_flag(jitted):
    """Rings sized for 4-step episodes overflow with 1-step episodes; 4-step ones fit."""
    _, _, ok, _ = _run(jitted, StackSim([[4], [4]]), steps=14, capacity=8, min_episode_length=4)
    assert not bool(ok.frame_overflow)
    _, _, bad, _ = _run(jitted, StackSim([[1], [4]]), steps=14, capacity=8, min_episode_length=4)
    assert bool(bad.frame_overflow)


def test_sample_dtypes_shapes_and_raw_frames(jitted):
    sim = StackSim([[3], [2]])
    replay, gather, state, truth = _run(jitted, sim, steps=4, capacity=20)
    batch = jax.jit(replay.sample, static_argnums=2)(state, jax.random.PRNGKey(0), 16)
    assert batch.obs["pixels"].dtype == jnp.uint8 and batch.obs["pixels"].shape == (16, HW, HW, 9)
    assert batch.next_obs["pixels"].shape == (16, HW, HW, 9)
    assert batch.terminated.dtype == jnp.bool_ and batch.reward.shape == (16,)
    # Every sampled obs stack is one of the stored ground-truth stacks (raw, un-augmented).
    stored = {np.asarray(t.obs["pixels"][e]).tobytes() for t in truth for e in range(2)}
    assert all(np.asarray(p).tobytes() in stored for p in batch.obs["pixels"])
    assert bool(replay.can_sample(state, 8)) and not bool(replay.can_sample(state, 9))


def test_bytes_per_transition_and_80gb_capacity():
    """Thesis sizes: 84 x 84 x 9 stacks, robot 10, actions 4, 150-step episodes."""
    pixels = jax.ShapeDtypeStruct((84, 84, 9), jnp.uint8)
    obs = {"pixels": pixels, "robot": jax.ShapeDtypeStruct((10,), jnp.float32)}
    f32 = jax.ShapeDtypeStruct((), jnp.float32)
    flag = jax.ShapeDtypeStruct((), jnp.bool_)
    example = Transition(obs, jax.ShapeDtypeStruct((4,), jnp.float32), f32, f32, f32, flag, flag, obs)
    sizes = pixel_replay_bytes(300_000, example, num_envs=1, min_episode_length=150)
    frame = 84 * 84 * 3
    assert sizes["other_per_transition"] == 115
    assert abs(sizes["per_transition"] - (frame * (1 + 1 / 150) + 115)) < 1.0
    naive = 2 * 9 * 84 * 84 + 115 - 5
    assert naive / sizes["per_transition"] > 5.9
    assert 3.7e6 < 80e9 / sizes["per_transition"] < 3.75e6


def test_memory_check_and_argument_errors():
    example = _example()
    big = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), example)
    big = big._replace(obs={**big.obs, "pixels": jax.ShapeDtypeStruct((84, 84, 9), jnp.uint8)},
                       next_obs={**big.next_obs, "pixels": jax.ShapeDtypeStruct((84, 84, 9), jnp.uint8)})
    with pytest.raises(ValueError, match="does not fit.*frames stored once"):
        make_pixel_replay(10**8, big, num_envs=2, min_episode_length=150)  # ~2 TB
    with pytest.raises(ValueError, match="num_envs"):
        make_pixel_replay(10, example, num_envs=0)
    with pytest.raises(ValueError, match=">= num_envs"):
        make_pixel_replay(1, example, num_envs=2)
    replay = make_pixel_replay(10, example, num_envs=2)
    one_env = jax.tree.map(lambda x: x[:1], _transition(*StackSim([[2]] * 2).step(), 0))
    with pytest.raises(ValueError, match="one step of all E envs|expected uint8"):
        replay.add(replay.init(), one_env)
