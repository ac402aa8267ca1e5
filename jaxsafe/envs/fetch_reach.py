"""FetchReach: move the grip site to a goal in the air (SPEC A.1, 50 steps)."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from jaxsafe.envs.fetch import INITIAL_GRIP_REACH, TARGET_RANGE, FetchEnv


class FetchReach(FetchEnv):
    """Observation 10 values: grip_pos, gripper_state, grip_velp, gripper_vel."""

    name = "FetchReach"
    has_object = False
    initial_grip = INITIAL_GRIP_REACH

    def _sample_task(self, key):
        g = jnp.asarray(self.initial_gripper_xpos, jnp.float32)
        goal = g + jax.random.uniform(key, (3,), jnp.float32, -TARGET_RANGE, TARGET_RANGE)
        return jnp.zeros((2,), jnp.float32), jnp.zeros((3,), jnp.float32), goal
