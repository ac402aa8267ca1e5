"""FetchPush: push a 5 cm block to a goal on the table (SPEC A.1, 100 steps)."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from jaxsafe.envs.fetch import (
    INITIAL_GRIP_PUSH,
    TARGET_RANGE,
    FetchEnv,
    sample_object_xy,
)


class FetchPush(FetchEnv):
    """Observation 25 values (SPEC A.1 rows 1-9); the goal is not kept away from the block."""

    name = "FetchPush"
    has_object = True
    initial_grip = INITIAL_GRIP_PUSH

    def _sample_task(self, key):
        key_object, key_goal = jax.random.split(key)
        g = jnp.asarray(self.initial_gripper_xpos, jnp.float32)
        object_xy = sample_object_xy(key_object, g[:2])
        goal = g + jax.random.uniform(key_goal, (3,), jnp.float32, -TARGET_RANGE, TARGET_RANGE)
        goal = goal.at[2].set(self.height_offset)
        return object_xy, jnp.zeros((3,), jnp.float32), goal
