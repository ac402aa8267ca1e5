"""Batching of single-env tasks with ``jax.vmap``."""

from __future__ import annotations

import jax

from jaxsafe.envs.base import EnvState


class VmapEnv:
    """A batch of independent envs: ``reset(keys[E, 2])``, ``step(states[E], actions[E, A])``.

    Each env keeps its own PRNG key inside its state, so env i of the batch is exactly
    the single env reset with ``keys[i]``.
    """

    def __init__(self, env):
        self.env = env
        self.name = env.name
        self.episode_length = env.episode_length
        self.action_size = env.action_size
        self._reset = jax.vmap(env.reset)
        self._step = jax.vmap(env.step)

    def reset(self, keys: jax.Array) -> EnvState:
        if keys.ndim != 2:
            raise ValueError(f"VmapEnv.reset expects keys of shape [E, 2], got {keys.shape}")
        return self._reset(keys)

    def step(self, state: EnvState, actions: jax.Array) -> EnvState:
        if actions.ndim != 2 or actions.shape[-1] != self.action_size:
            raise ValueError(
                f"VmapEnv.step expects actions of shape [E, {self.action_size}], "
                f"got {actions.shape}"
            )
        return self._step(state, actions)


def vmap_env(env) -> VmapEnv:
    """Wraps a single-env task for batches of envs."""
    return VmapEnv(env)
