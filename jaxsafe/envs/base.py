"""The environment interface shared by every jaxsafe task.

Every task is a *single-environment* pure-function pair:

    state = env.reset(key)            # key: uint32[2] legacy PRNGKey
    state = env.step(state, action)   # action: float32[A]

Both are jit-compatible and free of Python side effects. Batching is done with
``jax.vmap`` (see :func:`jaxsafe.envs.wrappers.vmap_env`), never inside the env.

Auto-reset semantics (``auto_reset=True``, the default): when a step ends an
episode (``terminated | truncated``), the returned state already holds the
*first observation of a freshly sampled episode* in ``obs`` and the true last
observation of the finished episode in ``final_obs``. ``reward``, ``cost``,
``terminated``, ``truncated`` and ``is_success`` always describe the transition
just taken, and ``episode`` holds the statistics of the episode including that
transition (it is cleared at the start of the next step). For a step that did
not end an episode, ``final_obs == obs``.

Shapes use these axis letters: ``A`` action dims, ``O`` observation dims.
"""

from __future__ import annotations

from typing import Any, Protocol

import jax
import jax.numpy as jnp
from flax import struct

Obs = dict[str, jax.Array]


@struct.dataclass
class EpisodeStats:
    """Running statistics of the current episode (per env).

    Attributes:
        return_: float32[], sum of rewards so far.
        cost_return: float32[], sum of costs so far.
        length: int32[], number of steps so far.
    """

    return_: jax.Array
    cost_return: jax.Array
    length: jax.Array

    @classmethod
    def zeros(cls) -> EpisodeStats:
        return cls(
            return_=jnp.zeros((), jnp.float32),
            cost_return=jnp.zeros((), jnp.float32),
            length=jnp.zeros((), jnp.int32),
        )


@struct.dataclass
class EnvState:
    """State of one environment; a pytree, batched to ``[E, ...]`` by vmap.

    Attributes:
        data: the ``mjx.Data`` of the simulation.
        obs: dict with ``observation`` float32[O], ``achieved_goal`` float32[3],
            ``desired_goal`` float32[3], ``robot`` float32[10] (SPEC A.1), and
            ``pixels`` uint8[H, W, 3k] when a pixel wrapper is used.
        final_obs: the observation reached by the last step, before any
            auto-reset (equal to ``obs`` unless the episode just ended).
        reward: float32[], reward of the last transition.
        cost: float32[], safety cost of the last transition (0 without barrier).
        terminated: bool[], true end of the task (never true for Fetch tasks).
        truncated: bool[], time limit reached on the last transition.
        is_success: float32[], 1.0 if goal distance < 0.05 after the last step.
        goal: float32[3], the desired goal of the current episode.
        step_count: int32[], steps taken in the current episode.
        key: uint32[2], the env's PRNG key (consumed by resets).
        episode: statistics of the current (or just finished) episode.
    """

    data: Any
    obs: Obs
    final_obs: Obs
    reward: jax.Array
    cost: jax.Array
    terminated: jax.Array
    truncated: jax.Array
    is_success: jax.Array
    goal: jax.Array
    step_count: jax.Array
    key: jax.Array
    episode: EpisodeStats

    @property
    def done(self) -> jax.Array:
        """bool[]: the last transition ended the episode."""
        return jnp.logical_or(self.terminated, self.truncated)


class Env(Protocol):
    """What every jaxsafe environment provides."""

    name: str
    episode_length: int
    action_size: int

    def reset(self, key: jax.Array) -> EnvState: ...

    def step(self, state: EnvState, action: jax.Array) -> EnvState: ...

    @property
    def observation_shapes(self) -> dict[str, tuple[int, ...]]: ...


def flatten_obs(obs: Obs) -> jax.Array:
    """State-agent input: concat(observation, achieved_goal, desired_goal).

    Shapes: ``[..., O] , [..., 3], [..., 3] -> [..., O + 6]`` (Reach 16, Push 31,
    Barrier 37; SPEC A.1 "State-agent input"). Works with or without batch axes.
    """
    return jnp.concatenate([obs["observation"], obs["achieved_goal"], obs["desired_goal"]], axis=-1)


def observation_shapes(env: Env) -> dict[str, tuple[int, ...]]:
    """Shapes of the observation dict, found with ``jax.eval_shape`` (no reset runs)."""
    state = jax.eval_shape(env.reset, jax.ShapeDtypeStruct((2,), jnp.uint32))
    return {k: tuple(v.shape) for k, v in state.obs.items()}
