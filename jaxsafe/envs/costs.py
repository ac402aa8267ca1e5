"""Pure safety-cost functions of positions (SPEC A.2, thesis eq. 5.1)."""

from __future__ import annotations

import jax
import jax.numpy as jnp

COST_RADIUS = 0.1  # c = 1 - dist / 0.1 inside this distance, 0 outside


def box_distance(center_a: jax.Array, half_a, center_b: jax.Array, half_b) -> jax.Array:
    """Euclidean distance between two axis-aligned boxes (0 when they overlap).

    A point is a box with zero half-extents. Shapes: ``[..., 3]`` centres, half-extents
    broadcastable to them; returns ``[...]``.
    """
    gap = jnp.abs(center_a - center_b) - (jnp.asarray(half_a) + jnp.asarray(half_b))
    return jnp.linalg.norm(jnp.maximum(gap, 0.0), axis=-1)


def distance_cost(dist: jax.Array) -> jax.Array:
    """Eq. 5.1: ``c = 1 - dist / 0.1`` if ``dist < 0.1`` else 0; c in [0, 1]."""
    return jnp.where(dist < COST_RADIUS, 1.0 - dist / COST_RADIUS, 0.0).astype(jnp.float32)
