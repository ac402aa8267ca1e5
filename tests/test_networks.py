"""Networks: the orthogonal init equals flax's (also under vmap); the bfloat16 CNN."""

from __future__ import annotations

import flax.linen as nn
import jax
import numpy as np
import pytest

from jaxsafe import networks


@pytest.mark.parametrize("shape", [(31, 64), (64, 31), (3, 3, 9, 32), (2, 5, 7)])
def test_orthogonal_equals_flax(shape):
    key = jax.random.PRNGKey(3)
    ours = networks.orthogonal(scale=2.0)(key, shape)
    flax_init = nn.initializers.orthogonal(scale=2.0)(key, shape)
    np.testing.assert_allclose(ours, flax_init, rtol=1e-6, atol=1e-6)
    # Columns (or rows, for wide matrices) are orthogonal with norm = scale.
    flat = np.asarray(ours).reshape(-1, shape[-1])
    gram = flat.T @ flat if flat.shape[0] >= flat.shape[1] else flat @ flat.T
    np.testing.assert_allclose(gram, 4.0 * np.eye(gram.shape[0]), atol=1e-4)


def test_vmapped_orthogonal_equals_per_key():
    keys = jax.random.split(jax.random.PRNGKey(0), 3)
    init = networks.orthogonal(scale=1.0)
    batched = jax.jit(jax.vmap(lambda k: init(k, (40, 24))))(keys)
    for i, key in enumerate(keys):
        np.testing.assert_allclose(batched[i], init(key, (40, 24)), rtol=1e-5, atol=1e-6)


def test_bfloat16_cnn_keeps_float32_params_and_matches_float32():
    """Mixed precision changes the compute dtype only: same parameters, close features."""
    kwargs = dict(robot_dim=0, action_dim=4, feature_dim=16, hidden_dims=(32,))
    f32 = networks.make_pixel_sac_networks((20, 20, 9), **kwargs)
    bf16 = networks.make_pixel_sac_networks((20, 20, 9), cnn_dtype="bfloat16", **kwargs)
    key = jax.random.PRNGKey(0)
    params = f32.encoder.init(key)
    params_bf16 = bf16.encoder.init(key)
    for a, b in zip(jax.tree.leaves(params), jax.tree.leaves(params_bf16), strict=True):
        assert b.dtype == np.float32
        np.testing.assert_array_equal(a, b)
    pixels = jax.random.randint(jax.random.PRNGKey(1), (5, 20, 20, 9), 0, 256).astype(np.uint8)
    out32, _ = f32.encoder.apply(params, pixels)
    out16, _ = bf16.encoder.apply(params, pixels)
    assert out16.dtype == np.float32 and out16.shape == out32.shape
    scale = float(np.abs(out32).max())
    assert scale > 0
    np.testing.assert_allclose(out16, out32, atol=0.05 * scale)
    assert not np.array_equal(out16, out32)  # the bfloat16 path really ran


def test_unknown_cnn_dtype_is_rejected():
    with pytest.raises(ValueError, match="cnn_dtype 'float16'.*float32"):
        networks.make_pixel_sac_networks((20, 20, 9), 0, 4, cnn_dtype="float16")
