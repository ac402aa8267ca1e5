"""A tiny pixel env for fast pixel-agent tests: ``PointReach`` with rendered frame stacks.

``PixelPointReach`` has the observation layout and auto-reset semantics of
``PixelObsWrapper(FetchReach)`` (:mod:`jaxsafe.envs.pixels`): ``obs["pixels"]`` is a
uint8[S, S, 3k] channels-last stack, oldest frame first, the reset frame repeated k times;
at an episode end ``final_obs["pixels"]`` is the finished episode's stack and
``obs["pixels"]`` the new episode's reset stack. The "renderer" draws Gaussian blobs:
channel 0 the point seen from above (x, y), channel 1 the goal from above, channel 2 the
point and (dimmer) the goal from the side (x, z). Cheap enough to compile and run in
seconds on a CPU. Use it on the CLI as ``--env tests.pixel_probes:PixelPointReach
--pixels``.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from jaxsafe.envs.base import EnvState
from jaxsafe.envs.pixels import push_frame, repeat_frame
from tests.probes import PointReach

_EXTENT = 0.3  # positions lie in [-0.3, 0.3]^3


@dataclasses.dataclass(frozen=True)
class PixelPointReach:
    """PointReach plus ``obs["pixels"]`` uint8[image_size, image_size, 3 frame_stack]."""

    image_size: int = 16
    frame_stack: int = 3
    episode_length: int = 10
    cost_center: tuple[float, float, float] | None = (0.08, 0.0, 0.0)
    name: str = "PixelPointReach"
    action_size: int = 4

    @property
    def _inner(self) -> PointReach:
        center = None if self.cost_center is None else tuple(self.cost_center)
        return PointReach(episode_length=self.episode_length, auto_reset=False, cost_center=center)

    @property
    def observation_shapes(self) -> dict[str, tuple[int, ...]]:
        size = self.image_size
        return {**self._inner.observation_shapes, "pixels": (size, size, 3 * self.frame_stack)}

    def render(self, pos: jax.Array, goal: jax.Array) -> jax.Array:
        """uint8[S, S, 3] frame of a point and its goal (module docstring)."""
        size = self.image_size
        grid = jnp.arange(size, dtype=jnp.float32)

        def blob(u, v):
            cu = (u + _EXTENT) / (2 * _EXTENT) * (size - 1)
            cv = (v + _EXTENT) / (2 * _EXTENT) * (size - 1)
            return jnp.exp(-((grid[:, None] - cv) ** 2 + (grid[None, :] - cu) ** 2) / 2.0)

        top_point, top_goal = blob(pos[0], pos[1]), blob(goal[0], goal[1])
        side = jnp.maximum(blob(pos[0], pos[2]), 0.5 * blob(goal[0], goal[2]))
        frame = jnp.stack([top_point, top_goal, side], axis=-1)
        return jnp.round(255.0 * jnp.clip(frame, 0.0, 1.0)).astype(jnp.uint8)

    def _with_pixels(self, obs, pixels):
        return {**obs, "pixels": pixels}

    def reset(self, key: jax.Array) -> EnvState:
        state = self._inner.reset(key)
        frame = self.render(state.data["pos"], state.goal)
        obs = self._with_pixels(state.obs, repeat_frame(frame, self.frame_stack))
        return state.replace(obs=obs, final_obs=obs)

    def step(self, state: EnvState, action: jax.Array) -> EnvState:
        inner = self._inner
        pixels = state.obs["pixels"]
        plain = state.replace(
            obs={k: v for k, v in state.obs.items() if k != "pixels"},
            final_obs={k: v for k, v in state.final_obs.items() if k != "pixels"},
        )
        nxt = inner.step(plain, action)
        final_stack = push_frame(pixels, self.render(nxt.data["pos"], nxt.goal))
        fresh = inner.reset(state.key)
        fresh_stack = repeat_frame(self.render(fresh.data["pos"], fresh.goal), self.frame_stack)
        done = nxt.done

        def pick(new, old):
            return jnp.where(done, new, old)

        return nxt.replace(
            data=jax.tree.map(pick, fresh.data, nxt.data),
            obs=self._with_pixels(jax.tree.map(pick, fresh.obs, nxt.obs), pick(fresh_stack, final_stack)),
            final_obs=self._with_pixels(nxt.obs, final_stack),
            goal=pick(fresh.goal, nxt.goal),
            step_count=jnp.where(done, 0, nxt.step_count),
            key=jax.tree.map(pick, fresh.key, nxt.key),
        )


def pixel_student_config(teacher_run: str, **hparams):
    """DrQ + robot on :class:`PixelPointReach`, tiny networks, guided by member 2 of the
    state teacher ``teacher_run`` (the teacher tests' pixel student), with these traced
    hyper-parameters (``HyperparamsConfig`` fields)."""
    from jaxsafe.config import HyperparamsConfig, TrainConfig

    return TrainConfig.from_flat(
        env="tests.pixel_probes:PixelPointReach", algo="drq", pixels=True, network="modern",
        feature_dim=8, hidden_dims=(16,), robot_hidden_dims=(8,), num_envs=4,
        total_env_steps=80, batch_size=8, replay_capacity=400, updates_per_iteration=1,
        init_steps=16, chunk_length=10, eval_interval=0, teacher=teacher_run,
        teacher_members=(2,), hparams=HyperparamsConfig(gamma=0.9, **hparams),
    )  # fmt: skip
