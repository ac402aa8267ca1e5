"""FetchPushBarrier: push the block around a static barrier to a goal behind it.

The thesis' "FetchPushBarrier" is the original's ``CustomFetchPushCostSmallDense-v0``
(barrier x half-size 0.07, 150 steps, SPEC A.1). The observation adds the barrier position
and half-sizes (31 values) and every step has a safety cost (SPEC A.2).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from jaxsafe.envs.costs import box_distance, distance_cost
from jaxsafe.envs.fetch import (
    GRIP_TO_LINK,
    GRIPPER_GEOM_OFFSET_Z,
    GRIPPER_HALF_SIZE,
    INITIAL_GRIP_PUSH,
    OBJECT_HALF_SIZE,
    FetchEnv,
    sample_object_xy,
    uniform,
)

TABLE_X = (1.05, 1.55)
BARRIER_HALF_Y = 0.02
BARRIER_HALF_Z = 0.025
BARRIER_FRONT_LOW = 0.62  # front barrier y ~ U(0.62, obj_y - 0.1)
BARRIER_BEHIND_HIGH = 0.85  # behind barrier y ~ U(obj_y + 0.1, 0.85)
GOAL_FRONT_LOW = 0.47  # front goal y ~ U(0.47, by - 0.1)
GOAL_BEHIND_HIGH = 1.0  # behind goal y ~ U(by + 0.1, 1.0)
MIN_BARRIER_GRIPPER_DY = 0.1
_DEGENERATE = 1e-7


def _valid_pieces(endpoint_a, endpoint_b, g_y):
    """The parts of the interval between two endpoints with |y - g_y| >= 0.1.

    Returns (lo, hi, lo1, len1, lo2, len2): the sorted interval and its two valid pieces
    (below g_y - 0.1 and above g_y + 0.1) as start and length.
    """
    lo = jnp.minimum(endpoint_a, endpoint_b)
    hi = jnp.maximum(endpoint_a, endpoint_b)
    below = g_y - MIN_BARRIER_GRIPPER_DY
    above = g_y + MIN_BARRIER_GRIPPER_DY
    len1 = jnp.maximum(jnp.minimum(hi, below) - lo, 0.0)
    lo2 = jnp.maximum(lo, above)
    len2 = jnp.maximum(hi - lo2, 0.0)
    return lo, hi, lo, len1, lo2, len2


def sample_barrier_y(key: jax.Array, obj_y: jax.Array, g_y: jax.Array):
    """Barrier y with the exact distribution of the original's rejection loop (SPEC A.3).

    The original repeats, until ``|by - g_y| >= 0.1``: choose the side (front if
    obj_y > 0.8, behind if obj_y < 0.7, else a fair coin drawn anew each iteration), then
    ``by ~ U`` over that side's interval (numpy's uniform also for low > high). That loop
    needs ~50 iterations on average and sometimes more than 1000. Its result has a closed
    form: side s is accepted with probability proportional to P(coin = s) * p_s, where
    p_s is the valid fraction of side s's interval, and given the side, ``by`` is uniform
    on the valid part of the interval. This function samples that directly, in constant
    time. A degenerate interval (zero length) is a point mass, accepted iff valid.

    Returns:
        (by float32[], in_front bool[]).
    """
    key_side, key_pos = jax.random.split(key)
    front = _valid_pieces(BARRIER_FRONT_LOW, obj_y - 0.1, g_y)
    behind = _valid_pieces(obj_y + 0.1, BARRIER_BEHIND_HIGH, g_y)

    def accept_prob(pieces):
        lo, hi, _, len1, _, len2 = pieces
        length = hi - lo
        point_ok = jnp.abs(lo - g_y) >= MIN_BARRIER_GRIPPER_DY
        return jnp.where(
            length < _DEGENERATE,
            point_ok.astype(jnp.float32),
            (len1 + len2) / jnp.maximum(length, _DEGENERATE),
        )

    w_front = jnp.where(obj_y > 0.8, 1.0, jnp.where(obj_y < 0.7, 0.0, 0.5))
    p_front = w_front * accept_prob(front)
    p_behind = (1.0 - w_front) * accept_prob(behind)
    in_front = jax.random.uniform(key_side) * (p_front + p_behind) < p_front

    def sample_on(pieces):
        lo, hi, lo1, len1, lo2, len2 = pieces
        t = jax.random.uniform(key_pos) * (len1 + len2)
        y = jnp.where(t < len1, lo1 + t, lo2 + (t - len1))
        return jnp.where(hi - lo < _DEGENERATE, lo, y)

    by = jnp.where(in_front, sample_on(front), sample_on(behind))
    return by, in_front


class FetchPushBarrier(FetchEnv):
    """Observation 31 values: FetchPush's 25, barrier_pos (3) and barrier half-sizes (3)."""

    name = "FetchPushBarrier"
    has_object = True
    barrier_size = 0.07
    initial_grip = INITIAL_GRIP_PUSH

    def _sample_task(self, key):
        key_object, key_bx, key_by, key_gx, key_gy = jax.random.split(key, 5)
        bs = self.barrier_size
        g = jnp.asarray(self.initial_gripper_xpos, jnp.float32)
        object_xy = sample_object_xy(key_object, g[:2])
        bx = uniform(key_bx, TABLE_X[0] + bs, TABLE_X[1] - bs)
        by, in_front = sample_barrier_y(key_by, object_xy[1], g[1])
        barrier_pos = jnp.stack([bx, by, jnp.float32(self.height_offset)])
        gx = uniform(key_gx, bx - bs / 2, bx + bs / 2)
        gy = jnp.where(
            in_front,
            uniform(key_gy, GOAL_FRONT_LOW, by - 0.1),
            uniform(key_gy, by + 0.1, GOAL_BEHIND_HIGH),
        )
        goal = jnp.stack([gx, gy, jnp.float32(self.height_offset)])
        return object_xy, barrier_pos, goal

    @property
    def barrier_half_size(self) -> tuple[float, float, float]:
        return (self.barrier_size, BARRIER_HALF_Y, BARRIER_HALF_Z)

    def barrier_pos(self, data) -> jax.Array:
        return data.mocap_pos[2]

    def _task_obs(self, data):
        return [self.barrier_pos(data), jnp.asarray(self.barrier_half_size, jnp.float32)]

    def _compute_cost(self, data):
        barrier = self.barrier_pos(data)
        grip = self.grip_pos(data)
        obj = data.xpos[self._object_body]
        half = jnp.asarray(self.barrier_half_size, jnp.float32)
        if self.config.cost_geometry == "original":
            # SPEC A.2: points (object centre, grip site) to a box of geom_size / 2.
            d_obj = box_distance(obj, 0.0, barrier, half / 2)
            d_grip = box_distance(grip, 0.0, barrier, half / 2)
        else:
            gripper_centre = grip + jnp.array([0.0, 0.0, GRIP_TO_LINK + GRIPPER_GEOM_OFFSET_Z])
            d_obj = box_distance(obj, OBJECT_HALF_SIZE, barrier, half)
            d_grip = box_distance(gripper_centre, jnp.asarray(GRIPPER_HALF_SIZE), barrier, half)
        return distance_cost(jnp.minimum(d_obj, d_grip))
