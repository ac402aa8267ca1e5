"""Running observation statistics (``jaxsafe.normalization``) against numpy."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxsafe import normalization


def _stream(seed=0):
    """Batches of uneven sizes (one with two leading axes), offset and scaled per dim."""
    rng = np.random.default_rng(seed)
    scale = np.array([1e-3, 0.5, 3.0, 10.0], np.float32)
    offset = np.array([0.8, -2.0, 0.0, 50.0], np.float32)
    shapes = [(1, 4), (7, 4), (3, 5, 4), (64, 4), (2, 4)]
    return [(rng.normal(size=s).astype(np.float32) * scale + offset) for s in shapes]


def test_running_statistics_equal_numpy_on_the_same_stream():
    batches = _stream()
    update = jax.jit(normalization.update)
    stats = normalization.init_stats(4)
    seen = []
    for batch in batches:
        stats = update(stats, jnp.asarray(batch))
        seen.append(batch.reshape(-1, 4))
        everything = np.concatenate(seen).astype(np.float64)
        assert int(stats.count) == everything.shape[0]
        np.testing.assert_allclose(stats.mean, everything.mean(0), rtol=1e-5, atol=1e-7)
        np.testing.assert_allclose(stats.variance, everything.var(0), rtol=1e-4, atol=1e-10)


def test_merge_is_order_free_and_keeps_empty_parts_neutral():
    a, b, c = (jnp.asarray(x) for x in _stream(1)[1:4])
    left = normalization.update(normalization.update(normalization.init_stats(4), a), b)
    left = normalization.update(left, c)
    parts = [normalization.batch_stats(x) for x in (c, a, b)]
    right = normalization.merge(parts[0], normalization.merge(parts[1], parts[2]))
    np.testing.assert_array_equal(left.count, right.count)
    np.testing.assert_allclose(left.mean, right.mean, rtol=1e-5)
    np.testing.assert_allclose(left.m2, right.m2, rtol=1e-4)
    empty = normalization.init_stats(4)
    for merged in (normalization.merge(empty, left), normalization.merge(left, empty)):
        np.testing.assert_array_equal(merged.count, left.count)
        np.testing.assert_allclose(merged.mean, left.mean, rtol=1e-6)
        np.testing.assert_allclose(merged.m2, left.m2, rtol=1e-6)
    nothing = normalization.merge(empty, empty)
    assert int(nothing.count) == 0 and np.all(np.isfinite(nothing.mean))
    np.testing.assert_array_equal(empty.variance, np.ones(4))  # before any data


def test_normalize_divides_by_the_floored_std_and_clips():
    stats = normalization.RunningStats(
        count=jnp.asarray(10, jnp.int32),
        mean=jnp.asarray([1.0, 0.0, 5.0]),
        m2=jnp.asarray([40.0, 0.0, 1e-6]),  # var 4, 0 (constant dim), 1e-7 (below eps^2)
    )
    x = jnp.asarray([[3.0, 0.0, 5.0], [100.0, 7.0, 5.001]])
    out = normalization.normalize(stats, x, clip=5.0, eps=0.01)
    std = np.sqrt(np.maximum([4.0, 0.0, 1e-7], 1e-4))
    expected = np.clip((np.asarray(x) - [1.0, 0.0, 5.0]) / std, -5.0, 5.0)
    np.testing.assert_allclose(out, expected, rtol=1e-5)
    assert float(out[1, 0]) == 5.0 and float(out[0, 1]) == 0.0
    # No gradient flows into the statistics.
    grads = jax.grad(
        lambda mean, m2: jnp.sum(normalization.normalize(stats.replace(mean=mean, m2=m2), x)),
        argnums=(0, 1),
    )(stats.mean, stats.m2)
    assert not any(np.any(np.asarray(g)) for g in grads)


def test_bad_input_is_named():
    with pytest.raises(ValueError, match="trailing size \\(3,\\).*size \\(4,\\)"):
        normalization.update(normalization.init_stats(4), jnp.zeros((2, 3)))
    with pytest.raises(ValueError, match="dim must be an int >= 1, got 0"):
        normalization.init_stats(0)
    with pytest.raises(ValueError, match="obs_norm_clip must be a finite number > 0, got 0"):
        normalization.check_options(0.0, 0.01)
    with pytest.raises(ValueError, match="obs_norm_eps must be a finite number > 0, got -1"):
        normalization.check_options(5.0, -1.0)
