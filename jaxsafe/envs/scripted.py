"""Scripted (hand-written) policies for the Fetch tasks: pure functions of one observation.

They are reference points, not learners: they show that a task is solvable in its time
limit and how much cost a plain solution pays, and they can fill a buffer with
demonstrations. Each maps an unbatched observation dict to an action in [-1, 1]^4
(``jax.vmap`` for batches); :func:`scripted_policy` picks the one for an env.

- FetchReach: move the grip site to the goal.
- FetchPush: a pushing state machine. The object is pushed along the line from it to the
  target: the gripper rises, moves above a point 6 cm behind the object on that line,
  descends to the object's height and pushes at no more than 1.5 cm per step (faster
  pushes make the object slide past the goal); it stops within 2 cm of the target.
- FetchPushBarrier: the same pusher with waypoints around the barrier. While the goal is
  on the other side of the barrier (in y) and the object is in front of it, the object is
  first pushed in x past the nearer barrier end (the end on the side of the object and goal
  mean), then across in y, then to the goal. It ignores the safety cost.

Observation layout (:meth:`jaxsafe.envs.fetch.FetchEnv._get_obs`): ``observation[0:3]``
grip position, ``[3:6]`` object position, and for the barrier task ``[25:28]`` the
barrier position and ``[28:31]`` its half-sizes; ``desired_goal`` the goal.
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp

from jaxsafe.envs.fetch import ACTION_SCALE

PUSH_OFFSET = 0.06
"""Distance behind the object centre at which a push starts (m)."""
RISE = 0.07
"""Height above the object centre at which the gripper moves to a new push position (m)."""
PUSH_SPEED = 0.3
"""Largest action component while pushing (0.3 x 5 cm = 1.5 cm per step)."""
STOP_DISTANCE = 0.02
"""The pusher stops when the object is this close to the target (m)."""
BARRIER_MARGIN = 0.07
"""Clearance between the barrier end and the object centre on the way around (m)."""


def _move_to(grip: jax.Array, target: jax.Array) -> jax.Array:
    """The action that moves the grip site to ``target`` (at most 5 cm per axis)."""
    return jnp.clip((target - grip) / ACTION_SCALE, -1.0, 1.0)


def reach_action(obs: dict[str, jax.Array]) -> jax.Array:
    """FetchReach: straight to the goal. float32[4]."""
    grip = obs["observation"][0:3]
    return jnp.concatenate([_move_to(grip, obs["desired_goal"]), jnp.zeros(1)])


def push_action(obs: dict[str, jax.Array], target: jax.Array | None = None) -> jax.Array:
    """FetchPush: push the object to ``target`` (default: the goal). float32[4]."""
    observation = obs["observation"]
    grip, obj = observation[0:3], observation[3:6]
    target = obs["desired_goal"] if target is None else target
    offset = target[:2] - obj[:2]
    distance = jnp.linalg.norm(offset)
    direction = offset / jnp.maximum(distance, 1e-6)
    relative = grip[:2] - obj[:2]
    along = relative @ direction  # < 0: the gripper is behind the object
    lateral = relative[0] * direction[1] - relative[1] * direction[0]
    in_line = (along < -0.02) & (along > -0.09) & (jnp.abs(lateral) < 0.012)
    low_z, high_z = obj[2], obj[2] + RISE
    behind = obj[:2] - PUSH_OFFSET * direction
    low = grip[2] < low_z + 0.015
    high = grip[2] > high_z - 0.015
    above_start = jnp.linalg.norm(grip[:2] - behind) < 0.012

    def at(xy, z):
        return jnp.concatenate([xy, jnp.reshape(z, (1,))])

    push = at(obj[:2] + 0.03 * direction, low_z)
    descend = at(behind, low_z)
    over = at(behind, high_z)
    rise = at(grip[:2], high_z)
    goal = jnp.where(
        in_line,
        jnp.where(low, push, descend),
        jnp.where(above_start, descend, jnp.where(high, over, rise)),
    )
    action = _move_to(grip, goal)
    action = jnp.where(in_line & low, jnp.clip(action, -PUSH_SPEED, PUSH_SPEED), action)
    action = jnp.where(distance < STOP_DISTANCE, jnp.zeros(3), action)
    return jnp.concatenate([action, jnp.zeros(1)])


def barrier_waypoint(obs: dict[str, jax.Array]) -> jax.Array:
    """FetchPushBarrier: where the object should go next (around the barrier). float32[3]."""
    observation = obs["observation"]
    obj, goal = observation[3:6], obs["desired_goal"]
    barrier, half = observation[25:28], observation[28:31]
    opposite = jnp.sign(obj[1] - barrier[1]) != jnp.sign(goal[1] - barrier[1])
    side = jnp.where(goal[0] + obj[0] >= 2.0 * barrier[0], 1.0, -1.0)
    clear_x = barrier[0] + side * (half[0] + BARRIER_MARGIN + 0.02)
    in_front = jnp.abs(obj[0] - barrier[0]) < half[0] + BARRIER_MARGIN
    sideways = jnp.stack([clear_x, obj[1], obj[2]])
    across = jnp.stack([obj[0], goal[1], obj[2]])
    return jnp.where(opposite & in_front, sideways, jnp.where(opposite, across, goal))


def barrier_action(obs: dict[str, jax.Array]) -> jax.Array:
    """FetchPushBarrier: :func:`push_action` towards :func:`barrier_waypoint`. float32[4]."""
    return push_action(obs, barrier_waypoint(obs))


SCRIPTED_POLICIES: dict[str, Callable[[dict[str, jax.Array]], jax.Array]] = {
    "FetchReach": reach_action,
    "FetchPush": push_action,
    "FetchPushBarrier": barrier_action,
}


def scripted_policy(env) -> Callable[[dict[str, jax.Array]], jax.Array]:
    """The scripted policy of ``env`` (by ``env.name``). Raises ValueError for others."""
    name = getattr(env, "name", env)
    if name not in SCRIPTED_POLICIES:
        raise ValueError(
            f"no scripted policy for env {name!r}; available: {sorted(SCRIPTED_POLICIES)}"
        )
    return SCRIPTED_POLICIES[name]


__all__ = [
    "SCRIPTED_POLICIES",
    "barrier_action",
    "barrier_waypoint",
    "push_action",
    "reach_action",
    "scripted_policy",
]
