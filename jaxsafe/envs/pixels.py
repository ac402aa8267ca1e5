"""Pixel observations: the thesis' 3-frame stack of 84 x 84 RGB images (SPEC B).

    env = PixelObsWrapper(jaxsafe.envs.make("FetchPushBarrier"))
    state = env.reset(key)                 # state.obs["pixels"]: uint8[84, 84, 9]
    state = env.step(state, action)        # single env; batch with jax.vmap / vmap_env

``obs["pixels"]`` is ``uint8[H, W, 3k]`` (k = ``frame_stack`` = 3), **channels-last**, the
frames ordered oldest to newest along the last axis, each as R, G, B:
``pixels[..., 3 * i : 3 * i + 3]`` is frame i, and ``pixels[..., -3:]`` the newest. The
original stores the same stack channel-first, ``(9, 84, 84)``; the two are one
``jnp.moveaxis(pixels, -1, -3)`` apart. On reset the first frame is repeated k times. All
other observation entries are the wrapped env's; ``obs["robot"]`` is the thesis' "robot"
augmentation (``robot_shape 10``), so a pixel agent reads ``{"pixels", "robot"}``.

Auto-reset (the wrapped env's ``config.auto_reset``): when a step ends an episode,
``final_obs["pixels"]`` is the finished episode's stack (its last k frames) and
``obs["pixels"]`` restarts with the new episode's first frame repeated, consistent with
the rest of ``EnvState`` (see :mod:`jaxsafe.envs.base`). Such a step needs two renders
(the finished episode's last state and the new episode's first), so every step renders
twice under ``vmap`` (a select, not a branch), just as every step of the wrapped env
computes a reset. The wrapper steps an ``auto_reset=False`` copy of the env and performs
the reset itself, with the same fields as :meth:`FetchEnv.step`.

Replay buffers should not store stacks: consecutive stacks share k - 1 frames, and
``next_obs`` repeats ``obs``. Store the newest frame of every observation once
(:func:`newest_frame`), plus the final frame at episode ends, and rebuild stacks with
:func:`stack_indices` / :func:`stack_frames`. :func:`transition_bytes` gives the sizes
(84 x 84 x 3, k = 3, 10 robot floats, 4 actions, 150-step episodes):

============================================  ===================  ==================
layout                                        bytes / transition   transitions in 80 GB
============================================  ===================  ==================
(a) naive: obs + next_obs stacks              127,114              629 k
(b) newest frame once (+ final frame per ep)  21,415               3.74 M
============================================  ===================  ==================

(both include 106 bytes of robot vectors, action, reward, cost and flags; (b) adds one
final frame per episode, 21,168 / 150 bytes a step; a frame is 21,168 bytes).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from jaxsafe.envs import physics
from jaxsafe.envs.base import EnvState, Obs, observation_shapes
from jaxsafe.render import make_renderer

PIXELS_KEY = "pixels"
FRAME_CHANNELS = 3


def newest_frame(pixels: jax.Array) -> jax.Array:
    """uint8[..., H, W, 3]: the newest frame of stacks uint8[..., H, W, 3k]."""
    return pixels[..., -FRAME_CHANNELS:]


def push_frame(pixels: jax.Array, frame: jax.Array) -> jax.Array:
    """Drops the oldest frame of a stack and appends ``frame``: [H, W, 3k], [H, W, 3]."""
    return jnp.concatenate([pixels[..., FRAME_CHANNELS:], frame], axis=-1)


def repeat_frame(frame: jax.Array, frame_stack: int) -> jax.Array:
    """The reset stack: ``frame`` uint8[H, W, 3] repeated -> uint8[H, W, 3k]."""
    return jnp.concatenate([frame] * frame_stack, axis=-1)


def stack_indices(t: jax.Array, episode_start: jax.Array, frame_stack: int = 3) -> jax.Array:
    """Indices of the frames of the stack at step ``t`` in a per-step frame history.

    With ``frames[s]`` the newest frame of the observation at step s, the stack at t is
    ``frames[stack_indices(t, start)]``, start being the step at which t's episode began
    (its frame is repeated, like the reset stack).

    Args:
        t: int[...], step indices.
        episode_start: int[...], the first step of t's episode (<= t).
        frame_stack: k.

    Returns:
        int[..., k], oldest first.
    """
    offsets = jnp.arange(frame_stack - 1, -1, -1)
    return jnp.maximum(t[..., None] - offsets, episode_start[..., None])


def stack_frames(frames: jax.Array, indices: jax.Array) -> jax.Array:
    """Gathers a stack: frames uint8[T, H, W, 3], indices int[k] -> uint8[H, W, 3k]."""
    picked = frames[indices]  # [k, H, W, 3]
    return jnp.concatenate(list(picked), axis=-1)


def transition_bytes(
    height: int = 84,
    width: int = 84,
    frame_stack: int = 3,
    robot_dim: int = 10,
    action_dim: int = 4,
    episode_length: int = 150,
    budget_bytes: float = 80e9,
) -> dict[str, float]:
    """Replay-buffer bytes per transition, naive stacks vs frames stored once.

    Counts uint8 pixels and float32 robot vectors (obs and next_obs), action, reward,
    cost, plus two one-byte flags (terminated, truncated).

    Returns:
        dict with ``naive`` and ``frames_once`` bytes per transition and the matching
        ``naive_capacity`` and ``frames_once_capacity`` (transitions in ``budget_bytes``).
    """
    frame = height * width * FRAME_CHANNELS
    scalars = 4 * (2 * robot_dim + action_dim + 2) + 2
    naive = 2 * frame_stack * frame + scalars
    frames_once = frame + frame / episode_length + scalars
    return {
        "naive": float(naive),
        "frames_once": float(frames_once),
        "naive_capacity": budget_bytes / naive,
        "frames_once_capacity": budget_bytes / frames_once,
    }


class PixelObsWrapper:
    """Adds ``obs["pixels"]`` (uint8[H, W, 3k], channels-last stack) to a single-env task.

    ``reset`` and ``step`` stay pure single-env functions (jit/vmap compatible); batching
    is by ``jax.vmap`` as for every jaxsafe env. With the ``"warp"`` backend the vmap size
    must equal the renderer's ``num_worlds``.

    Attributes:
        env: the wrapped env (its ``config.auto_reset`` decides the reset behaviour).
        renderer: a :class:`jaxsafe.render.Renderer`.
        frame_stack: k.
    """

    def __init__(
        self,
        env,
        renderer=None,
        *,
        frame_stack: int = 3,
        backend: str = "jax",
        num_worlds: int | None = None,
    ):
        """Wraps ``env``.

        Args:
            env: a jaxsafe Fetch env (built with any config).
            renderer: a renderer of ``env``'s scene; default
                ``make_renderer(env, backend, num_worlds=num_worlds)`` (84 x 84, thesis
                camera).
            frame_stack: frames per observation, k >= 1 (3 in the thesis).
            backend: ``"jax"`` or ``"warp"`` when no renderer is given.
            num_worlds: ``warp`` only: the vmap size the wrapper will run at.
        """
        if frame_stack < 1:
            raise ValueError(f"frame_stack must be >= 1, got {frame_stack}")
        self.env = env
        self.frame_stack = frame_stack
        self.renderer = (
            make_renderer(env, backend, num_worlds=num_worlds) if renderer is None else renderer
        )
        self.name = env.name
        self.episode_length = env.episode_length
        self.action_size = env.action_size
        self.auto_reset = bool(env.config.auto_reset)
        # Step without the env's own auto-reset: the finished episode's last state must be
        # rendered before it is replaced.
        self._inner = (
            type(env)(dataclasses.replace(env.config, auto_reset=False)) if self.auto_reset else env
        )

    def __getattr__(self, name):
        # Everything else (mj_model, dt, config, helpers) is the wrapped env's.
        if name == "env":
            raise AttributeError(name)
        return getattr(self.env, name)

    @property
    def observation_shapes(self) -> dict[str, tuple[int, ...]]:
        return observation_shapes(self)

    def _with_pixels(self, obs: Obs, pixels: jax.Array) -> Obs:
        return {**obs, PIXELS_KEY: pixels}

    def reset(self, key: jax.Array) -> EnvState:
        """The env's reset, with the first frame repeated k times as ``obs["pixels"]``."""
        state = self.env.reset(key)
        pixels = repeat_frame(self.renderer.render_one(state.data), self.frame_stack)
        obs = self._with_pixels(state.obs, pixels)
        return state.replace(obs=obs, final_obs=obs)

    def step(self, state: EnvState, action: jax.Array) -> EnvState:
        """The env's step; the stack gains the new frame (restarts after an auto-reset)."""
        pixels = state.obs[PIXELS_KEY]
        inner_state = state.replace(
            obs={k: v for k, v in state.obs.items() if k != PIXELS_KEY},
            final_obs={k: v for k, v in state.final_obs.items() if k != PIXELS_KEY},
        )
        nxt = self._inner.step(inner_state, action)
        if not self.auto_reset:
            stack = push_frame(pixels, self.renderer.render_one(nxt.data))
            obs = self._with_pixels(nxt.obs, stack)
            return nxt.replace(obs=obs, final_obs=obs)
        # The same auto-reset as FetchEnv.step, plus the frames.
        fresh = self._inner.reset(state.key)
        last_frame, fresh_frame = self.renderer.render_many(nxt.data, fresh.data)
        final_stack = push_frame(pixels, last_frame)
        done = nxt.done

        def pick(new, old):
            return jnp.where(done, new, old)

        obs = jax.tree.map(pick, fresh.obs, nxt.obs)
        stack = pick(repeat_frame(fresh_frame, self.frame_stack), final_stack)
        return nxt.replace(
            data=physics.select_data(done, fresh.data, nxt.data),
            obs=self._with_pixels(obs, stack),
            final_obs=self._with_pixels(nxt.final_obs, final_stack),
            goal=pick(fresh.goal, state.goal),
            step_count=jnp.where(done, 0, nxt.step_count),
            key=jax.tree.map(pick, fresh.key, state.key),
        )


def make_pixel_env(
    name: str,
    *,
    backend: str = "jax",
    frame_stack: int = 3,
    num_worlds: int | None = None,
    **options,
) -> PixelObsWrapper:
    """``jaxsafe.envs.make(name, **options)`` wrapped with pixel observations."""
    from jaxsafe.envs import make

    return PixelObsWrapper(
        make(name, **options), backend=backend, frame_stack=frame_stack, num_worlds=num_worlds
    )
