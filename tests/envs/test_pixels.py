"""The pixel-observation wrapper: stack layout and order, resets, auto-reset, frames-once.

Runs FetchReach with 2-step episodes (the cheapest env to compile) so an episode boundary
comes after two steps. One physics program is compiled (the wrapper's vmapped step, ~20 s
on 2 CPU cores); the auto-reset is checked against the env's reset semantics directly
rather than against a second compiled ``env.step``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from mujoco import mjx

import jaxsafe.envs as E
from jaxsafe.envs.fetch import GRIP_TO_LINK
from jaxsafe.envs.pixels import (
    PixelObsWrapper,
    newest_frame,
    push_frame,
    stack_frames,
    stack_indices,
    transition_bytes,
)

EPISODE = 2
ACTION = jnp.array([1.0, -1.0, 0.5, 0.0])  # moves the gripper visibly every step


def _frames(pixels):
    p = np.asarray(pixels)
    return [p[..., 3 * i : 3 * i + 3] for i in range(p.shape[-1] // 3)]


def _one(state, i=0):
    return jax.tree.map(lambda x: x[i], state)


@pytest.fixture(scope="module")
def wrapped():
    base = E.make("FetchReach", episode_length=EPISODE)
    env = PixelObsWrapper(base)
    render = jax.jit(env.renderer.render_one)
    kinematics = jax.jit(lambda d: mjx.kinematics(base.mjx_model, d))

    def render_grip(state, grip_pos):
        """The frame of ``state``'s scene with the gripper moved to ``grip_pos``."""
        body = base.mj_model.body("robot0:gripper_link")
        qpos = grip_pos + jnp.array([0.0, 0.0, GRIP_TO_LINK]) - jnp.asarray(body.pos)
        return render(kinematics(state.data.replace(qpos=state.data.qpos.at[:3].set(qpos))))

    return {
        "env": env,
        "base_reset": jax.jit(base.reset),
        "render": render,
        "render_grip": render_grip,
    }


@pytest.fixture(scope="module")
def rollout(wrapped):
    """Reset + 5 steps of 2 vmapped auto-reset pixel envs (episodes end at steps 2, 4)."""
    env = wrapped["env"]
    reset = jax.jit(jax.vmap(env.reset))
    step = jax.jit(jax.vmap(env.step))
    actions = jnp.stack([ACTION, -ACTION])
    states = [reset(jax.random.split(jax.random.PRNGKey(3), 2))]
    for _ in range(5):
        states.append(step(states[-1], actions))
    return states


def test_reset_stack(wrapped, rollout):
    s0 = _one(rollout[0])
    pixels = s0.obs["pixels"]
    assert pixels.shape == (84, 84, 9) and pixels.dtype == jnp.uint8
    assert wrapped["env"].observation_shapes["pixels"] == (84, 84, 9)
    first = np.asarray(wrapped["render"](s0))
    for f in _frames(pixels):
        np.testing.assert_array_equal(f, first)
    np.testing.assert_array_equal(np.asarray(s0.final_obs["pixels"]), np.asarray(pixels))
    assert set(s0.obs) >= {"observation", "robot", "pixels"}


def test_vmap_batch(rollout):
    s = rollout[1]
    assert s.obs["pixels"].shape == (2, 84, 84, 9) and s.obs["pixels"].dtype == jnp.uint8
    assert s.final_obs["pixels"].shape == (2, 84, 84, 9)
    # Different keys and actions: different frames.
    assert not np.array_equal(np.asarray(s.obs["pixels"][0]), np.asarray(s.obs["pixels"][1]))


def test_stack_order_oldest_to_newest(wrapped, rollout):
    s0, s1, s2 = (_one(s) for s in rollout[:3])
    f0 = np.asarray(wrapped["render"](s0))
    f1 = np.asarray(wrapped["render"](s1))
    assert not np.array_equal(f0, f1), "the gripper moved; the frame must change"
    a, b, c = _frames(s1.obs["pixels"])
    np.testing.assert_array_equal(a, f0)
    np.testing.assert_array_equal(b, f0)
    np.testing.assert_array_equal(c, f1)  # newest last
    np.testing.assert_array_equal(np.asarray(newest_frame(s1.obs["pixels"])), f1)
    # Step 2 ends the episode; its final stack is (f0, f1, frame of the last state).
    a, b, c = _frames(s2.final_obs["pixels"])
    np.testing.assert_array_equal(a, f0)
    np.testing.assert_array_equal(b, f1)
    last = np.asarray(wrapped["render_grip"](s2, s2.final_obs["observation"][:3]))
    assert (c == last).all(-1).mean() > 0.995  # rebuilt from the final grip position
    assert not np.array_equal(c, f1)


def test_auto_reset_restarts_the_stack(wrapped, rollout):
    s1, s2, s3 = (_one(s) for s in rollout[1:4])
    assert bool(s2.truncated) and int(s2.step_count) == 0
    assert not bool(s1.done)
    # The new episode is the env's reset with the key held before the step (base.py).
    fresh = wrapped["base_reset"](s1.key)
    for k, v in fresh.obs.items():
        np.testing.assert_array_equal(np.asarray(s2.obs[k]), np.asarray(v), err_msg=k)
    np.testing.assert_array_equal(np.asarray(s2.data.qpos), np.asarray(fresh.data.qpos))
    np.testing.assert_array_equal(np.asarray(s2.data.mocap_pos), np.asarray(fresh.data.mocap_pos))
    np.testing.assert_array_equal(np.asarray(s2.goal), np.asarray(fresh.goal))
    np.testing.assert_array_equal(np.asarray(s2.key), np.asarray(fresh.key))
    assert int(s2.episode.length) == EPISODE  # the finished episode's statistics
    # The finished episode's last observation is kept in final_obs.
    assert not np.allclose(
        np.asarray(s2.final_obs["observation"]), np.asarray(s2.obs["observation"])
    )
    fresh_frame = np.asarray(wrapped["render"](s2))  # s2.data: new episode's first state
    for f in _frames(s2.obs["pixels"]):
        np.testing.assert_array_equal(f, fresh_frame)
    # The next step continues the new episode's stack and starts new statistics.
    a, b, c = _frames(s3.obs["pixels"])
    np.testing.assert_array_equal(a, fresh_frame)
    np.testing.assert_array_equal(b, fresh_frame)
    np.testing.assert_array_equal(c, np.asarray(wrapped["render"](s3)))
    assert int(s3.episode.length) == 1 and int(s3.step_count) == 1
    for k in s3.obs:
        np.testing.assert_array_equal(np.asarray(s3.final_obs[k]), np.asarray(s3.obs[k]))


def test_without_auto_reset():
    env = PixelObsWrapper(E.make("FetchReach", episode_length=EPISODE, auto_reset=False))
    assert env._inner is env.env  # no second env is built
    s = jax.eval_shape(env.step, jax.eval_shape(env.reset, jax.random.PRNGKey(0)), ACTION)
    assert s.obs["pixels"].shape == (84, 84, 9) and s.final_obs["pixels"].dtype == jnp.uint8


def test_frames_once_reconstructs_every_stack(rollout):
    """A buffer storing one frame per step (+ final frames) rebuilds all the stacks."""
    rollout = [_one(s, 1) for s in rollout]
    frames = jnp.stack([newest_frame(s.obs["pixels"]) for s in rollout])  # [T, H, W, 3]
    start, starts = 0, []
    for t in range(len(rollout)):
        if t and bool(rollout[t].done):
            start = t  # obs at t is a new episode's first observation
        starts.append(start)
    for t, s in enumerate(rollout):
        idx = stack_indices(jnp.asarray(t), jnp.asarray(starts[t]))
        np.testing.assert_array_equal(
            np.asarray(stack_frames(frames, idx)), np.asarray(s.obs["pixels"]), err_msg=str(t)
        )
        if t and bool(s.done):
            prev = stack_frames(
                frames, stack_indices(jnp.asarray(t - 1), jnp.asarray(starts[t - 1]))
            )
            final = push_frame(prev, newest_frame(s.final_obs["pixels"]))
            np.testing.assert_array_equal(np.asarray(final), np.asarray(s.final_obs["pixels"]))


def test_transition_bytes():
    b = transition_bytes()
    assert b["naive"] == 2 * 3 * 84 * 84 * 3 + 106
    assert b["frames_once"] == pytest.approx(84 * 84 * 3 * (1 + 1 / 150) + 106)
    assert b["naive_capacity"] == pytest.approx(80e9 / b["naive"])
    assert 5.5 < b["frames_once_capacity"] / b["naive_capacity"] < 6.0


def test_bad_frame_stack():
    with pytest.raises(ValueError, match="frame_stack"):
        PixelObsWrapper(E.make("FetchReach"), frame_stack=0)
