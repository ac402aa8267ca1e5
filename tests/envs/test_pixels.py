"""The pixel-observation wrapper: stack layout and order, resets, auto-reset, frames-once.

Runs FetchReach with 2-step episodes (the cheapest env to compile) so an episode boundary
comes after two steps. Compiles three programs (single step with and without auto-reset,
a vmapped reset+step), ~20-30 s on 2 CPU cores.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxsafe.envs as E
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


@pytest.fixture(scope="module")
def wrapped():
    env = PixelObsWrapper(E.make("FetchReach", episode_length=EPISODE))
    return {
        "env": env,
        "reset": jax.jit(env.reset),
        "step": jax.jit(env.step),
        "render": jax.jit(env.renderer.render_one),
    }


@pytest.fixture(scope="module")
def rollout(wrapped):
    """Reset + 5 steps of the auto-reset pixel env (episode ends after steps 2 and 4)."""
    states = [wrapped["reset"](jax.random.PRNGKey(3))]
    for _ in range(5):
        states.append(wrapped["step"](states[-1], ACTION))
    return states


def test_reset_stack(wrapped, rollout):
    s0 = rollout[0]
    pixels = s0.obs["pixels"]
    assert pixels.shape == (84, 84, 9) and pixels.dtype == jnp.uint8
    assert wrapped["env"].observation_shapes["pixels"] == (84, 84, 9)
    first = np.asarray(wrapped["render"](s0))
    for f in _frames(pixels):
        np.testing.assert_array_equal(f, first)
    np.testing.assert_array_equal(np.asarray(s0.final_obs["pixels"]), np.asarray(pixels))
    assert set(s0.obs) >= {"observation", "robot", "pixels"}


def test_stack_order_oldest_to_newest(wrapped, rollout):
    s0, s1, s2 = rollout[:3]
    f0 = np.asarray(wrapped["render"](s0))
    f1 = np.asarray(wrapped["render"](s1))
    assert not np.array_equal(f0, f1), "the gripper moved; the frame must change"
    a, b, c = _frames(s1.obs["pixels"])
    np.testing.assert_array_equal(a, f0)
    np.testing.assert_array_equal(b, f0)
    np.testing.assert_array_equal(c, f1)  # newest last
    np.testing.assert_array_equal(np.asarray(newest_frame(s1.obs["pixels"])), f1)
    # Step 2 ends the episode; its final stack is (f0, f1, f_last).
    a, b, c = _frames(s2.final_obs["pixels"])
    np.testing.assert_array_equal(a, f0)
    np.testing.assert_array_equal(b, f1)
    assert not np.array_equal(c, f1)


def test_auto_reset_restarts_the_stack(wrapped, rollout):
    s2 = rollout[2]
    assert bool(s2.truncated) and int(s2.step_count) == 0
    fresh = np.asarray(wrapped["render"](s2))  # s2.data is the new episode's first state
    for f in _frames(s2.obs["pixels"]):
        np.testing.assert_array_equal(f, fresh)
    # The final stack's newest frame is the finished episode's last state: equal to what
    # the same episode gives without auto-reset.
    no_reset = PixelObsWrapper(E.make("FetchReach", episode_length=EPISODE, auto_reset=False))
    step = jax.jit(no_reset.step)
    t = no_reset.reset(jax.random.PRNGKey(3))
    t = step(step(t, ACTION), ACTION)
    np.testing.assert_array_equal(np.asarray(s2.final_obs["pixels"]), np.asarray(t.obs["pixels"]))
    np.testing.assert_array_equal(np.asarray(t.final_obs["pixels"]), np.asarray(t.obs["pixels"]))
    # The next step continues the new episode's stack.
    s3 = rollout[3]
    a, b, c = _frames(s3.obs["pixels"])
    np.testing.assert_array_equal(a, fresh)
    np.testing.assert_array_equal(b, fresh)
    np.testing.assert_array_equal(c, np.asarray(wrapped["render"](s3)))


def test_non_pixel_fields_match_the_env(rollout):
    """The wrapper's own auto-reset gives exactly the env's states (no drift from base)."""
    env = E.make("FetchReach", episode_length=EPISODE)
    step = jax.jit(env.step)
    s = jax.jit(env.reset)(jax.random.PRNGKey(3))
    for i, ws in enumerate(rollout):
        if i:
            s = step(s, ACTION)
        stripped = ws.replace(
            obs={k: v for k, v in ws.obs.items() if k != "pixels"},
            final_obs={k: v for k, v in ws.final_obs.items() if k != "pixels"},
        )
        jax.tree.map(
            lambda a, b, i=i: np.testing.assert_allclose(
                np.asarray(a), np.asarray(b), atol=1e-6, err_msg=f"step {i}"
            ),
            stripped,
            s,
        )


def test_vmap_batch(wrapped):
    env = wrapped["env"]
    keys = jax.random.split(jax.random.PRNGKey(0), 2)

    @jax.jit
    def run(keys):
        s = jax.vmap(env.reset)(keys)
        return jax.vmap(env.step)(s, jnp.tile(ACTION, (2, 1)))

    s = run(keys)
    assert s.obs["pixels"].shape == (2, 84, 84, 9) and s.obs["pixels"].dtype == jnp.uint8
    assert s.final_obs["pixels"].shape == (2, 84, 84, 9)
    single = wrapped["step"](wrapped["reset"](keys[1]), ACTION)
    np.testing.assert_array_equal(np.asarray(s.obs["pixels"][1]), np.asarray(single.obs["pixels"]))


def test_frames_once_reconstructs_every_stack(rollout):
    """A buffer storing one frame per step (+ final frames) rebuilds all the stacks."""
    frames = jnp.stack([newest_frame(s.obs["pixels"]) for s in rollout])  # [T, H, W, 3]
    start, starts = 0, []
    for t, s in enumerate(rollout):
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
