"""Vectorised evaluation (SPEC F), pure and jit/vmap-able over seeds.

An evaluation of ``num_episodes`` episodes runs ``ceil(num_episodes / num_envs)``
batches; each batch resets ``num_envs`` envs from fresh keys and runs exactly
``env.episode_length`` steps (the Fetch tasks never terminate early, SPEC H.19), so every
env plays one full episode. Episodes beyond ``num_episodes`` in the last batch are masked
out. Per episode:

- success = ``is_success`` of the **final** step (SPEC F);
- return = sum of the raw env rewards (no agent shaping). The thesis's reward column of
  cost-mode ``reward`` runs includes -cost (SPEC H.13): that number is ``return - cost``;
- cost = sum of the costs.

Policies: ``"deterministic"`` is ``agent.act(..., deterministic=True)`` (tanh(mu));
``"safety"`` is ``agent.eval_act`` (the safety-evaluation selector of SPEC C.3 for
``safety_evaluation`` agents; for ``per_run`` agents each run's own choice, the selector
where its ``safety_selector`` hyper-parameter is 1, else tanh(mu)). :func:`default_policy`
picks per cost mode.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Literal

import jax
import jax.numpy as jnp

from jaxsafe.algos.hyperparams import SELECTOR_MODES
from jaxsafe.envs.base import flatten_obs
from jaxsafe.types import Metrics, PRNGKey

Policy = Literal["deterministic", "safety"]


def default_policy(cost_mode: str) -> Policy:
    """Safety-evaluation runs use the selector (SPEC F), all others the deterministic actor.

    Args:
        cost_mode: the agent's static cost mode; ``per_run`` gets ``"safety"``, i.e.
            ``eval_act``, which picks per run.
    """
    return "safety" if cost_mode in SELECTOR_MODES else "deterministic"


def final_eval_keys(eval_seed: int, num_runs: int) -> jax.Array:
    """uint32[S, 2]: the final evaluation's keys, ``PRNGKey(eval_seed)`` for every run."""
    return jnp.stack([jax.random.PRNGKey(eval_seed)] * num_runs)


def make_evaluate(
    env,
    agent,
    *,
    num_episodes: int = 1000,
    num_envs: int = 100,
    policy: Policy = "deterministic",
    observation_fn: Callable = flatten_obs,
    prefix: str = "eval",
) -> Callable[[object, object, PRNGKey], Metrics]:
    """Builds ``evaluate(agent_state, hparams, key) -> metrics`` (pure, unjitted).

    Args:
        env: single-env task; ``env.episode_length`` steps make one episode.
        agent: ``Agent`` with ``act`` and ``eval_act``.
        num_episodes: episodes to average over (SPEC F: 1000).
        num_envs: episodes run in parallel per batch.
        policy: ``"deterministic"`` or ``"safety"`` (see module docstring).
        observation_fn: env obs -> agent input.
        prefix: metric namespace.

    Returns:
        ``evaluate``; its metrics are float32 scalars ``{prefix}/success_rate``,
        ``{prefix}/episode_return``, ``{prefix}/episode_cost``, ``{prefix}/episodes``.
    """
    if num_episodes <= 0 or num_envs <= 0:
        raise ValueError(f"num_episodes ({num_episodes}) and num_envs ({num_envs}) must be > 0")
    if policy not in ("deterministic", "safety"):
        raise ValueError(f"unknown eval policy {policy!r}; choose 'deterministic' or 'safety'")
    num_envs = min(num_envs, num_episodes)
    num_batches = math.ceil(num_episodes / num_envs)
    episode_length = env.episode_length
    reset_envs = jax.vmap(env.reset)
    step_envs = jax.vmap(env.step)

    def act(agent_state, hparams, obs, key):
        keys = jax.random.split(key, num_envs)
        if policy == "safety":
            return jax.vmap(lambda o, k: agent.eval_act(agent_state, o, k, hparams))(obs, keys)
        return jax.vmap(lambda o, k: agent.act(agent_state, o, k, True))(obs, keys)

    def evaluate(agent_state, hparams, key: PRNGKey) -> Metrics:
        def run_batch(totals, batch_index):
            key_reset, key_policy = jax.random.split(jax.random.fold_in(key, batch_index))
            env_state = reset_envs(jax.random.split(key_reset, num_envs))

            def step(carry, step_key):
                env_state, return_, cost = carry
                action = act(agent_state, hparams, observation_fn(env_state.obs), step_key)
                env_state = step_envs(env_state, jnp.clip(action, -1.0, 1.0))
                return (env_state, return_ + env_state.reward, cost + env_state.cost), None

            zeros = jnp.zeros((num_envs,), jnp.float32)
            (env_state, return_, cost), _ = jax.lax.scan(
                step, (env_state, zeros, zeros), jax.random.split(key_policy, episode_length)
            )
            valid = (batch_index * num_envs + jnp.arange(num_envs)) < num_episodes
            valid = valid.astype(jnp.float32)
            success = env_state.is_success.astype(jnp.float32)  # the final step (SPEC F)
            totals = (
                totals[0] + jnp.sum(success * valid),
                totals[1] + jnp.sum(return_ * valid),
                totals[2] + jnp.sum(cost * valid),
            )
            return totals, None

        zero = jnp.zeros((), jnp.float32)
        (success, return_, cost), _ = jax.lax.scan(
            run_batch, (zero, zero, zero), jnp.arange(num_batches)
        )
        return {
            f"{prefix}/success_rate": success / num_episodes,
            f"{prefix}/episode_return": return_ / num_episodes,
            f"{prefix}/episode_cost": cost / num_episodes,
            f"{prefix}/episodes": jnp.asarray(num_episodes, jnp.float32),
        }

    return evaluate
