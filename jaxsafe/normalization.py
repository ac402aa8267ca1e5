"""Running mean / variance of observations, on device (``--obs-norm``).

The statistics of a stream of vectors are kept as ``count``, ``mean`` and ``m2`` (the sum
of squared deviations from the mean), and a new batch is merged with the parallel
update of Chan, Golub and LeVeque (1979): for two parts ``a`` and ``b`` with
``delta = mean_b - mean_a`` and ``n = n_a + n_b``,

* ``mean = mean_a + delta * n_b / n``,
* ``m2 = m2_a + m2_b + delta^2 * n_a * n_b / n``,

so the result does not depend on how the stream was cut into batches (up to float
rounding) and never subtracts two large sums. The variance is the population variance
``m2 / count`` (numpy's ``var`` with ``ddof=0``).

:func:`normalize` maps ``x`` to ``clip((x - mean) / sqrt(max(var, eps^2)), -clip, clip)``:
a dimension that never varies (var 0) maps to 0 instead of blowing up, and a rare
outlier cannot push the network input past ``clip`` standard deviations. The defaults
``eps = 1e-2`` and ``clip = 5`` are those of the normaliser of the original HER code
(OpenAI baselines ``her.normalizer``: ``eps=1e-2``, ``clip_range=5``).

Shapes: ``D`` is the vector size and ``...`` any leading batch axes.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

DEFAULT_CLIP = 5.0
"""Default bound of a normalised value, in standard deviations."""
DEFAULT_EPS = 1e-2
"""Default smallest standard deviation used to divide (``sqrt(max(var, eps^2))``)."""


@struct.dataclass
class RunningStats:
    """Running statistics of a stream of ``D``-vectors.

    Attributes:
        count: int32[], vectors seen (the stream must stay below 2^31 vectors).
        mean: float32[D], their mean (0 before the first vector).
        m2: float32[D], the sum of squared deviations from ``mean``.
    """

    count: jax.Array
    mean: jax.Array
    m2: jax.Array

    @property
    def variance(self) -> jax.Array:
        """float32[D], the population variance ``m2 / count`` (1 before the first vector)."""
        count = self.count.astype(jnp.float32)
        return jnp.where(self.count > 0, self.m2 / jnp.maximum(count, 1.0), 1.0)


def init_stats(dim: int) -> RunningStats:
    """Empty statistics of ``dim``-vectors (count 0, mean 0, m2 0)."""
    if isinstance(dim, bool) or not isinstance(dim, int) or dim < 1:
        raise ValueError(f"RunningStats dim must be an int >= 1, got {dim!r}")
    return RunningStats(
        count=jnp.zeros((), jnp.int32),
        mean=jnp.zeros((dim,), jnp.float32),
        m2=jnp.zeros((dim,), jnp.float32),
    )


def merge(a: RunningStats, b: RunningStats) -> RunningStats:
    """The statistics of the union of two streams (Chan's parallel update).

    Either part may be empty (count 0); two empty parts give empty statistics.
    """
    count = a.count + b.count
    n = jnp.maximum(count, 1).astype(jnp.float32)
    n_a = a.count.astype(jnp.float32)
    n_b = b.count.astype(jnp.float32)
    delta = b.mean - a.mean
    mean = a.mean + delta * (n_b / n)
    m2 = a.m2 + b.m2 + jnp.square(delta) * (n_a * n_b / n)
    return RunningStats(count=count, mean=mean, m2=m2)


def batch_stats(x: jax.Array) -> RunningStats:
    """The statistics of one batch ``float[..., D]`` (all leading axes are samples)."""
    flat = jnp.reshape(x, (-1, x.shape[-1])).astype(jnp.float32)
    mean = jnp.mean(flat, axis=0)
    m2 = jnp.sum(jnp.square(flat - mean), axis=0)
    return RunningStats(count=jnp.asarray(flat.shape[0], jnp.int32), mean=mean, m2=m2)


def update(stats: RunningStats, x: jax.Array) -> RunningStats:
    """``stats`` with the batch ``x`` ``float[..., D]`` merged in.

    Raises:
        ValueError: if the trailing dim of ``x`` is not the statistics' ``D``.
    """
    if x.shape[-1:] != stats.mean.shape:
        raise ValueError(
            f"observations of trailing size {x.shape[-1:]} do not fit running statistics "
            f"of size {stats.mean.shape}"
        )
    return merge(stats, batch_stats(x))


def normalize(
    stats: RunningStats,
    x: jax.Array,
    *,
    clip: float = DEFAULT_CLIP,
    eps: float = DEFAULT_EPS,
) -> jax.Array:
    """``clip((x - mean) / sqrt(max(var, eps^2)), -clip, clip)``, no gradient to the stats.

    Args:
        stats: the running statistics (``D``).
        x: float32[..., D].
        clip: bound of the result (> 0).
        eps: smallest standard deviation (> 0).

    Returns:
        float32[..., D].
    """
    mean = jax.lax.stop_gradient(stats.mean)
    variance = jax.lax.stop_gradient(stats.variance)
    std = jnp.sqrt(jnp.maximum(variance, eps * eps))
    return jnp.clip((x - mean) / std, -clip, clip)


def check_options(clip: float, eps: float) -> None:
    """Raises ValueError unless ``clip > 0`` and ``eps > 0`` (finite numbers)."""
    for name, value in (("obs_norm_clip", clip), ("obs_norm_eps", eps)):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ValueError(f"{name} must be a number > 0, got {value!r}")
        if not 0.0 < float(value) < float("inf"):
            raise ValueError(f"{name} must be a finite number > 0, got {value!r}")


__all__ = [
    "DEFAULT_CLIP",
    "DEFAULT_EPS",
    "RunningStats",
    "batch_stats",
    "check_options",
    "init_stats",
    "merge",
    "normalize",
    "update",
]
