"""The C51 projection, twin target and loss against hand computations."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxsafe.algos import distributional as dist

# Support 0, 1, 2, 3, 4 (dz = 1): every hand computation below reads off it.
V_MIN, V_MAX, N = 0.0, 4.0, 5


def _project(probs, reward, discount, next_offset=0.0):
    return np.asarray(
        dist.categorical_projection(
            jnp.asarray(probs, jnp.float32),
            jnp.asarray(reward, jnp.float32),
            discount,
            V_MIN,
            V_MAX,
            next_offset,
        )
    )


def test_projection_by_hand_on_a_five_atom_support():
    p = np.array([[0.1, 0.2, 0.3, 0.4, 0.0]])
    # r = 1, discount 1: every atom moves up by exactly one atom (exact hits), the mass
    # of atom 3 (-> 4) stays, the mass of atom 4 (-> 5) is clipped onto atom 4.
    np.testing.assert_allclose(_project(p, [1.0], 1.0), [[0.0, 0.1, 0.2, 0.3, 0.4]], atol=1e-6)
    # r = 0.5, discount 0.5: atoms move to 0.5, 1.0, 1.5, 2.0, 2.5.
    #   0.1 at 0.5 -> 0.05 / 0.05 on atoms 0 / 1; 0.2 on atom 1 exactly;
    #   0.3 at 1.5 -> 0.15 / 0.15 on atoms 1 / 2; 0.4 on atom 2 exactly.
    np.testing.assert_allclose(
        _project(p, [0.5], 0.5), [[0.05, 0.05 + 0.2 + 0.15, 0.15 + 0.4, 0.0, 0.0]], atol=1e-6
    )
    # Clipping below: r = -3, discount 1 -> -3, -2, -1, 0, 1: atoms 0-3 land on atom 0,
    # atom 4 (mass 0) on atom 1.
    np.testing.assert_allclose(_project(p, [-3.0], 1.0), [[1.0, 0, 0, 0, 0]], atol=1e-6)
    # A terminal transition (discount 0): all mass on r, here 2.25 -> 0.75 / 0.25 on 2 / 3.
    np.testing.assert_allclose(_project(p, [2.25], 0.0), [[0, 0, 0.75, 0.25, 0]], atol=1e-6)
    # Clipping above: r = 10.
    np.testing.assert_allclose(_project(p, [10.0], 0.9), [[0, 0, 0, 0, 1.0]], atol=1e-6)


def test_per_sample_discount_and_next_offset_match_a_loop_of_single_samples():
    rng = np.random.default_rng(0)
    probs = rng.dirichlet(np.ones(N), size=6)
    reward = np.array([0.0, 0.3, -0.7, 1.0, 3.9, 2.0])
    discount = np.array([0.99, 0.0, 0.5, 0.9**3, 1.0, 0.25])  # e.g. n-step gamma^n
    offset = np.array([0.1, -0.2, 0.0, 0.5, -1.0, 0.3])
    batched = _project(probs, reward, jnp.asarray(discount, jnp.float32), offset)
    atoms = np.arange(N, dtype=np.float64)
    for b in range(6):
        expected = np.zeros(N)
        for i in range(N):
            value = np.clip(reward[b] + discount[b] * (atoms[i] + offset[b]), V_MIN, V_MAX)
            expected += probs[b, i] * np.maximum(0.0, 1.0 - np.abs(value - atoms))
        np.testing.assert_allclose(batched[b], expected, atol=1e-6)
    np.testing.assert_allclose(batched.sum(-1), 1.0, atol=1e-6)
    # A scalar discount is the same as a constant array.
    np.testing.assert_allclose(
        _project(probs, reward, 0.9), _project(probs, reward, jnp.full((6,), 0.9)), atol=1e-7
    )


def test_projection_keeps_the_mean_inside_the_support_and_jits():
    support = np.asarray(dist.support(-10.0, 10.0, 51))
    probs = jax.nn.softmax(jax.random.normal(jax.random.PRNGKey(0), (32, 51)))
    reward = jax.random.uniform(jax.random.PRNGKey(1), (32,), minval=-1.0, maxval=0.0)
    projected = jax.jit(
        lambda p, r: dist.categorical_projection(p, r, 0.9, -10.0, 10.0)
    )(probs, reward)
    # No clipping happens here, and the projection is linear: the mean is r + 0.9 E[z].
    np.testing.assert_allclose(
        dist.expected_value(projected, support),
        np.asarray(reward) + 0.9 * np.asarray(dist.expected_value(probs, support)),
        atol=1e-5,
    )


def test_twin_target_takes_the_head_with_the_smaller_mean_and_the_loss_is_a_sum():
    atoms = dist.support(V_MIN, V_MAX, N)
    low = jnp.asarray([[1.0, 0, 0, 0, 0], [0, 0, 0, 0, 1.0]])  # means 0 and 4
    high = jnp.asarray([[0, 0, 1.0, 0, 0], [0, 0, 1.0, 0, 0]])  # means 2 and 2
    target = dist.twin_target(jnp.stack([low, high]), atoms)
    np.testing.assert_allclose(target, [[1.0, 0, 0, 0, 0], [0, 0, 1.0, 0, 0]])
    logits = jax.random.normal(jax.random.PRNGKey(0), (2, 2, N))
    log_p = np.asarray(jax.nn.log_softmax(logits, axis=-1))
    expected = sum(np.mean(-np.sum(np.asarray(target) * log_p[h], axis=-1)) for h in range(2))
    np.testing.assert_allclose(dist.twin_cross_entropy(logits, target), expected, rtol=1e-6)
    grad = jax.grad(lambda t: dist.twin_cross_entropy(logits, t))(target)
    assert not np.any(np.asarray(grad))  # the target is a constant


@pytest.mark.parametrize(
    ("num_atoms", "v_min", "v_max", "message"),
    [
        (1, -1.0, 1.0, "num_atoms=1 is not a distribution; use 0 .* or >= 2"),
        (-3, -1.0, 1.0, "num_atoms must be 0 \\(scalar critic\\) or an int >= 2, got -3"),
        (2.5, -1.0, 1.0, "num_atoms must be 0 .* got 2.5"),
        (51, 1.0, 1.0, "v_min < v_max, got v_min=1.0, v_max=1.0"),
        (51, 2.0, -2.0, "v_min < v_max, got v_min=2.0, v_max=-2.0"),
        (51, float("-inf"), 1.0, "v_min must be finite"),
    ],
)
def test_bad_supports_are_refused(num_atoms, v_min, v_max, message):
    with pytest.raises(ValueError, match=message):
        dist.check_support(num_atoms, v_min, v_max)
