"""Probe environments for fast loop tests (they implement :class:`jaxsafe.envs.base.Env`).

``PointReach`` is a point mass that must reach a goal, with the same observation
dict, reward, success rule, cost range and auto-reset semantics as the Fetch tasks
(SPEC A.1/A.2), but with trivial dynamics so that it compiles and runs in
milliseconds and SAC solves it in a few thousand steps.

``CountingEnv`` wraps an env and counts how often ``reset``/``step`` are *traced*
(Python-executed), which is how the trace-count test checks that ``train_chunk``
compiles once (STYLE 18b, brax ``fast.reset_count``).

Both can be named on the CLI with ``--env tests.probes:PointReach``.
"""

from __future__ import annotations

import dataclasses
import json

import jax
import jax.numpy as jnp

from jaxsafe.envs.base import EnvState, EpisodeStats

_GOAL_RANGE = 0.15
_MAX_DELTA = 0.05
_SUCCESS_DISTANCE = 0.05
_COST_DISTANCE = 0.1


@dataclasses.dataclass(frozen=True)
class PointReach:
    """A 3-D point mass reaching a goal; a stand-in for FetchReach.

    Dynamics: ``p <- clip(p + 0.05 * a[:3], -0.3, 0.3)``; ``a[3]`` is ignored (as the
    Fetch gripper). The start is the origin plus U(-0.02, 0.02)^3, the goal
    U(-0.15, 0.15)^3. Reward ``-||p - g||``; success ``||p - g|| < 0.05``.

    Cost (like SPEC A.2): ``max(0, 1 - d / 0.1)`` with ``d`` the distance of the point
    to ``cost_center``; ``cost_center=None`` means no cost region (cost 0).

    Observation dict: ``observation`` = [p(3), last displacement(3)] (6),
    ``achieved_goal`` = p, ``desired_goal`` = g, ``robot`` = [p, 0, 0, disp, 0, 0] (10).
    ``flatten_obs`` gives 12 dims.
    """

    episode_length: int = 10
    auto_reset: bool = True
    cost_center: tuple[float, float, float] | None = (0.08, 0.0, 0.0)
    name: str = "PointReach"
    action_size: int = 4

    @property
    def observation_shapes(self) -> dict[str, tuple[int, ...]]:
        return {"observation": (6,), "achieved_goal": (3,), "desired_goal": (3,), "robot": (10,)}

    def _obs(self, pos, disp, goal):
        zeros = jnp.zeros((2,), jnp.float32)
        return {
            "observation": jnp.concatenate([pos, disp]),
            "achieved_goal": pos,
            "desired_goal": goal,
            "robot": jnp.concatenate([pos, zeros, disp, zeros]),
        }

    def compute_reward(self, achieved_goal: jax.Array, desired_goal: jax.Array) -> jax.Array:
        """The step's reward ``-||achieved - desired||`` for any goal pair (``[..., 3]``)."""
        return -jnp.linalg.norm(achieved_goal - desired_goal, axis=-1)

    def _cost(self, pos):
        if self.cost_center is None:
            return jnp.zeros((), jnp.float32)
        d = jnp.linalg.norm(pos - jnp.asarray(self.cost_center, jnp.float32))
        return jnp.maximum(0.0, 1.0 - d / _COST_DISTANCE)

    def reset(self, key: jax.Array) -> EnvState:
        key, key_pos, key_goal = jax.random.split(key, 3)
        pos = jax.random.uniform(key_pos, (3,), jnp.float32, -0.02, 0.02)
        goal = jax.random.uniform(key_goal, (3,), jnp.float32, -_GOAL_RANGE, _GOAL_RANGE)
        obs = self._obs(pos, jnp.zeros((3,), jnp.float32), goal)
        return EnvState(
            # A zero-size leaf like mjx.Data.act of the actuator-less Fetch model.
            data={"pos": pos, "act": jnp.zeros((0,), jnp.float32)},
            obs=obs,
            final_obs=obs,
            reward=jnp.zeros((), jnp.float32),
            cost=jnp.zeros((), jnp.float32),
            terminated=jnp.zeros((), bool),
            truncated=jnp.zeros((), bool),
            is_success=jnp.zeros((), jnp.float32),
            goal=goal,
            step_count=jnp.zeros((), jnp.int32),
            key=key,
            episode=EpisodeStats.zeros(),
        )

    def step(self, state: EnvState, action: jax.Array) -> EnvState:
        action = jnp.clip(action, -1.0, 1.0)
        pos = jnp.clip(state.data["pos"] + _MAX_DELTA * action[:3], -0.3, 0.3)
        disp = pos - state.data["pos"]
        distance = jnp.linalg.norm(pos - state.goal)
        reward = self.compute_reward(pos, state.goal)
        cost = self._cost(pos)
        is_success = (distance < _SUCCESS_DISTANCE).astype(jnp.float32)
        step_count = state.step_count + 1
        truncated = step_count >= self.episode_length
        terminated = jnp.zeros((), bool)
        previous = jax.tree.map(
            lambda zero, old: jnp.where(state.done, zero, old), EpisodeStats.zeros(), state.episode
        )
        episode = EpisodeStats(
            return_=previous.return_ + reward,
            cost_return=previous.cost_return + cost,
            length=previous.length + 1,
        )
        obs = self._obs(pos, disp, state.goal)
        stepped = state.replace(
            data={"pos": pos, "act": state.data["act"]},
            obs=obs,
            final_obs=obs,
            reward=reward,
            cost=cost,
            terminated=terminated,
            truncated=truncated,
            is_success=is_success,
            step_count=step_count,
            episode=episode,
        )
        if not self.auto_reset:
            return stepped
        fresh = self.reset(state.key)
        done = jnp.logical_or(terminated, truncated)
        restarted = stepped.replace(
            data=fresh.data,
            obs=fresh.obs,
            goal=fresh.goal,
            step_count=fresh.step_count,
            key=fresh.key,
        )
        return jax.tree.map(lambda a, b: jnp.where(done, a, b), restarted, stepped)

    def with_goal(self, state: EnvState, goal: jax.Array) -> EnvState:
        """``state`` asking for ``goal`` (as ``FetchEnv.with_goal``)."""
        goal = jnp.asarray(goal, jnp.float32)
        return state.replace(obs={**state.obs, "desired_goal": goal}, goal=goal)


class CountingEnv:
    """Delegates to ``env`` and counts Python executions (= traces) of reset and step."""

    def __init__(self, env):
        self.env = env
        self.name = env.name
        self.episode_length = env.episode_length
        self.action_size = env.action_size
        self.reset_count = 0
        self.step_count = 0

    @property
    def observation_shapes(self):
        return self.env.observation_shapes

    def reset(self, key):
        self.reset_count += 1
        return self.env.reset(key)

    def step(self, state, action):
        self.step_count += 1
        return self.env.step(state, action)


def make_point_reach(**options) -> PointReach:
    """Factory used by ``--env tests.probes:make_point_reach``."""
    if "cost_center" in options and options["cost_center"] is not None:
        options["cost_center"] = tuple(options["cost_center"])
    return PointReach(**options)


CACHE_ARGS = ["--compilation-cache", "/tmp/jaxsafe_test_jax_cache"]
# ``python -m jaxsafe.train`` flags of a seconds-long 2-seed run on PointReach (96 env steps,
# logs at 32/64/96, one periodic evaluation at 64), shared by the CLI tests.
TINY_CLI_ARGS = [
    "--env", "tests.probes:PointReach", "--network", "modern", "--feature-dim", "8",
    "--hidden-dims", "16", "--num-envs", "4", "--total-env-steps", "96", "--batch-size", "8",
    "--replay-capacity", "256", "--updates-per-iteration", "1", "--init-steps", "16",
    "--log-interval", "32", "--eval-interval", "64", "--eval-episodes", "8",
    "--final-eval-episodes", "8", "--num-eval-envs", "4", "--seeds", "2", "--no-progress",
    *CACHE_ARGS,
]  # fmt: skip


def tiny_train_config(**overrides):
    """A few-second ``TrainConfig`` on :class:`PointReach` shared by the loop tests."""
    from jaxsafe.config import TrainConfig

    base = dict(
        env="tests.probes:PointReach",
        network="modern",
        feature_dim=8,
        hidden_dims=(16,),
        num_envs=4,
        total_env_steps=64,
        batch_size=8,
        replay_capacity=256,
        updates_per_iteration=2,
        init_steps=12,
        init_burst=True,
        chunk_length=4,
        eval_interval=0,
    )
    return TrainConfig.from_flat(**(base | overrides))


def metrics_without_timings(out) -> list[dict]:
    """A run directory's ``metrics.jsonl`` records without the timings (which differ
    between equal runs)."""
    with open(out / "metrics.jsonl") as f:
        records = [json.loads(line) for line in f]
    return [{k: v for k, v in r.items() if "time/" not in k and "per_s" not in k} for r in records]
