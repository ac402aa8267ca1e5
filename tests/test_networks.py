"""Networks: the orthogonal init equals flax's (also under vmap); the bfloat16 CNN."""

from __future__ import annotations

import flax.linen as nn
import jax
import numpy as np
import pytest

from jaxsafe import networks, pixel_networks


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


@pytest.mark.slow
def test_bfloat16_cnn_keeps_float32_params_and_matches_float32():
    """Mixed precision changes the compute dtype only: same parameters, close features."""
    kwargs = dict(robot_dim=0, action_dim=4, feature_dim=16, hidden_dims=(32,))
    f32 = pixel_networks.make_pixel_sac_networks((20, 20, 9), **kwargs)
    bf16 = pixel_networks.make_pixel_sac_networks((20, 20, 9), cnn_dtype="bfloat16", **kwargs)
    key = jax.random.PRNGKey(0)
    # jitted: eager, the inits and applies take seconds of op-by-op compiles (the jitted
    # init gives the eager init's parameters bit for bit).
    params = jax.jit(f32.encoder.init)(key)
    params_bf16 = jax.jit(bf16.encoder.init)(key)
    for a, b in zip(jax.tree.leaves(params), jax.tree.leaves(params_bf16), strict=True):
        assert b.dtype == np.float32
        np.testing.assert_array_equal(a, b)
    pixels = jax.random.randint(jax.random.PRNGKey(1), (5, 20, 20, 9), 0, 256).astype(np.uint8)
    out32, _ = jax.jit(f32.encoder.apply)(params, pixels)
    out16, _ = jax.jit(bf16.encoder.apply)(params, pixels)
    assert out16.dtype == np.float32 and out16.shape == out32.shape
    scale = float(np.abs(out32).max())
    assert scale > 0
    np.testing.assert_allclose(out16, out32, atol=0.05 * scale)
    assert not np.array_equal(out16, out32)  # the bfloat16 path really ran


def test_unknown_cnn_dtype_is_rejected():
    with pytest.raises(ValueError, match="cnn_dtype 'float16'.*float32"):
        pixel_networks.make_pixel_sac_networks((20, 20, 9), 0, 4, cnn_dtype="float16")


@pytest.mark.slow
def test_sliced_conv_equals_xla_convolution_with_gradients():
    """cnn_conv="slices" (the CPU default) computes the thesis CNN of cnn_conv="xla"."""
    xla = pixel_networks.PixelEncoder(conv="xla")
    sliced = pixel_networks.PixelEncoder(conv="slices")
    pixels = jax.random.randint(jax.random.PRNGKey(1), (3, 84, 84, 9), 0, 256).astype(np.uint8)
    params = jax.jit(xla.init)(jax.random.PRNGKey(0), pixels)  # jitted: no op-by-op compiles
    same = jax.jit(sliced.init)(jax.random.PRNGKey(0), pixels)
    for a, b in zip(jax.tree.leaves(params), jax.tree.leaves(same), strict=True):
        np.testing.assert_array_equal(a, b)  # the same parameters (and checkpoints)
    out_xla, out_sliced = jax.jit(xla.apply)(params, pixels), jax.jit(sliced.apply)(params, pixels)
    assert out_sliced.shape == out_xla.shape == (3, 35 * 35 * 32)
    scale = float(np.abs(out_xla).max())
    np.testing.assert_allclose(out_sliced, out_xla, atol=1e-5 * scale)

    def loss(module):
        return lambda p: (module.apply(p, pixels) ** 2).mean()

    grads_xla = jax.jit(jax.grad(loss(xla)))(params)
    grads_sliced = jax.jit(jax.grad(loss(sliced)))(params)
    for a, b in zip(jax.tree.leaves(grads_xla), jax.tree.leaves(grads_sliced), strict=True):
        np.testing.assert_allclose(b, a, atol=1e-5 * float(np.abs(a).max()))


def test_sliced_conv_handles_strides_and_refuses_other_convolutions():
    key_x, key_k = jax.random.split(jax.random.PRNGKey(2))
    x = jax.random.normal(key_x, (2, 11, 9, 3))
    kernel = jax.random.normal(key_k, (3, 2, 3, 5))  # non-square kernel
    for strides in [(1, 1), (2, 3)]:
        expected = jax.lax.conv_general_dilated(
            x, kernel, strides, "VALID", dimension_numbers=("NHWC", "HWIO", "NHWC")
        )
        got = pixel_networks.sliced_conv(x, kernel, strides, "VALID")
        np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-5)
    with pytest.raises(ValueError, match="VALID padding"):
        pixel_networks.sliced_conv(x, kernel, (1, 1), "SAME")
    with pytest.raises(ValueError, match="rhs_dilation=\\(2, 2\\)"):
        pixel_networks.sliced_conv(x, kernel, (1, 1), "VALID", rhs_dilation=(2, 2))


def test_cnn_conv_auto_picks_slices_on_cpu_and_names_are_checked():
    assert pixel_networks.resolve_cnn_conv("auto") == (
        "slices" if jax.default_backend() == "cpu" else "xla"
    )
    assert pixel_networks.resolve_cnn_conv("xla") == "xla"
    with pytest.raises(ValueError, match="cnn_conv 'im2col'.*auto"):
        pixel_networks.make_pixel_sac_networks((20, 20, 9), 0, 4, cnn_conv="im2col")


@pytest.mark.parametrize("num_layers", [1, 2, 4])
def test_conv_output_hw_names_the_true_minimum_size(num_layers):
    assert pixel_networks.conv_output_hw((84, 84)) == (35, 35)
    smallest = 4 * num_layers - 1
    assert pixel_networks.conv_output_hw((smallest, smallest + 5), num_layers)[0] == 1
    with pytest.raises(ValueError, match=f"need at least {smallest} pixels per side"):
        pixel_networks.conv_output_hw((smallest - 1, 84), num_layers)
