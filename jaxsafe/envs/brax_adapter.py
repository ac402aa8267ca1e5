"""A brax ``Env`` view of a jaxsafe task, so brax's own training agents run on it.

brax's training wrappers (``brax.envs.wrappers.training.wrap``) add the time limit,
batching and auto-reset themselves, so the adapter wraps the task with
``auto_reset=False`` and reports ``done`` = ``terminated`` (never true for Fetch); the
time limit becomes brax's ``truncation``. Observations are the flat state-agent vector
(``flatten_obs``); ``metrics`` carry ``cost`` and ``is_success``.

Note that brax's AutoResetWrapper restores the *first* state of each env instead of
re-sampling; use jaxsafe's own loop for training that needs fresh episodes.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from brax.envs.base import Env as BraxEnvBase
from brax.envs.base import State

from jaxsafe.envs.base import flatten_obs
from jaxsafe.envs.fetch import FetchEnv


class BraxAdapter(BraxEnvBase):
    """brax's ``Env`` interface (``reset``, ``step``, ``observation_size``, ``action_size``)."""

    def __init__(self, env: FetchEnv):
        if env.config.auto_reset:
            env = type(env)(dataclasses.replace(env.config, auto_reset=False))
        self._env = env

    @property
    def jaxsafe_env(self) -> FetchEnv:
        return self._env

    def _to_brax(self, env_state) -> State:
        return State(
            pipeline_state=env_state,
            obs=flatten_obs(env_state.obs),
            reward=env_state.reward,
            done=env_state.terminated.astype(jnp.float32),
            metrics={"cost": env_state.cost, "is_success": env_state.is_success},
            info={},
        )

    def reset(self, rng: jax.Array) -> State:
        return self._to_brax(self._env.reset(rng))

    def step(self, state: State, action: jax.Array) -> State:
        new = self._to_brax(self._env.step(state.pipeline_state, action))
        # Keep metric keys that brax's wrappers added on reset.
        return new.replace(metrics={**state.metrics, **new.metrics}, info=state.info)

    @property
    def observation_size(self) -> int:
        shapes = self._env.observation_shapes
        return shapes["observation"][0] + shapes["achieved_goal"][0] + shapes["desired_goal"][0]

    @property
    def action_size(self) -> int:
        return self._env.action_size

    @property
    def backend(self) -> str:
        return "mjx"


def make_brax_env(name: str, **options) -> BraxAdapter:
    """``jaxsafe.envs.make(name, **options)`` seen through brax's ``Env`` interface."""
    from jaxsafe.envs import make

    return BraxAdapter(make(name, **options))


def install_brax_jax_compat() -> None:
    """Lets brax 0.14.2's training agents run on jax >= 0.10.

    brax 0.14.2 (the newest release) still calls ``jax.device_put_replicated``, which
    jax 0.10 removed. This restores it as a stacked copy per device (pmap accepts that).
    It changes nothing when the function still exists.
    """
    try:
        jax.device_put_replicated  # noqa: B018
        return
    except AttributeError:
        pass

    def device_put_replicated(x, devices):
        n = len(devices)
        return jax.tree.map(lambda a: jnp.broadcast_to(a, (n, *jnp.shape(a))), x)

    jax.device_put_replicated = device_put_replicated
