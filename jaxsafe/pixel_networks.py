"""Flax Linen networks of the pixel agents (SPEC C.1): the shared CNN, the robot encoder,
the pixel actor and critic heads and the SAC-AE decoder.

:class:`PixelEncoder` (``SharedCNN``: ``x / 255``, a 3x3 stride-2 conv then 3 stride-1
convs, 32 filters, no padding, 84 x 84 x 9 -> 39200 features, channels-last),
:class:`RobotEncoder` (Linear -> ReLU -> Linear -> LayerNorm -> ReLU), the heads
:class:`PixelActor` / :class:`PixelTwinCritic` (own projection, robot features
concatenated after it) and the SAC-AE :class:`PixelDecoder` (PyTorch-default-like init).
The heads reuse :mod:`jaxsafe.networks`' projection, trunks, init and log-std map, so
both presets mean the same here. Callers get :class:`jaxsafe.networks.Network` pairs of
pure functions (:func:`make_pixel_sac_networks`).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp

from jaxsafe.networks import (
    LAYER_NORM_EPS,
    PRESETS,
    Network,
    Projection,
    Trunk,
    log_std_from_raw,
    preset_kernel_init,
    twin_q_heads,
)
from jaxsafe.types import Params, PRNGKey

# Pixel networks (SPEC C.1: SharedCNN, RobotEncoder, pixel actor/critic heads, SAC-AE decoder).


def conv_output_hw(image_hw: tuple[int, int], num_layers: int = 4) -> tuple[int, int]:
    """Spatial size after the :class:`PixelEncoder` convs (3x3, no padding, stride 2 then 1).

    84 -> 41 -> 39 -> 37 -> 35 for the thesis' 84 x 84 images and 4 layers.
    """
    out = []
    for size in image_hw:
        size = (size - 3) // 2 + 1
        size -= 2 * (num_layers - 1)
        out.append(size)
    if min(out) < 1:
        raise ValueError(
            f"images of {tuple(image_hw)} are too small for {num_layers} conv layers "
            f"(need at least {4 * num_layers - 1} pixels per side)"
        )
    return out[0], out[1]


CNN_DTYPES = ("float32", "bfloat16")
CNN_CONVS = ("auto", "xla", "slices")
"""How the CNN convolves: ``xla`` (``lax.conv_general_dilated``), ``slices``
(:func:`sliced_conv`: shifted strided slices and one matmul) or ``auto`` (``slices`` on
the CPU backend, ``xla`` elsewhere)."""


def resolve_cnn_conv(conv: str) -> str:
    """``auto`` -> ``slices`` on the CPU backend, else ``xla``; checks the name."""
    if conv not in CNN_CONVS:
        raise ValueError(f"unknown cnn_conv {conv!r}; expected one of {CNN_CONVS}")
    if conv == "auto":
        return "slices" if jax.default_backend() == "cpu" else "xla"
    return conv


def sliced_conv(
    lhs: jax.Array,
    rhs: jax.Array,
    window_strides: Sequence[int],
    padding: Any,
    lhs_dilation: Sequence[int] | None = None,
    rhs_dilation: Sequence[int] | None = None,
    dimension_numbers: Any = None,
    feature_group_count: int = 1,
    precision: Any = None,
    **unused: Any,
) -> jax.Array:
    """A VALID 2-D convolution as ``kh * kw`` shifted strided slices and one matmul.

    Drop-in for ``lax.conv_general_dilated`` in ``flax.linen.Conv`` (the same parameters),
    for NHWC inputs and HWIO kernels without padding, dilation or groups. It computes the
    same sums in another order. Why: XLA's CPU backend runs convolution *gradients*
    inside a loop (the training program's ``lax.scan``) many times slower than outside
    one (jax-ml/jax#12868); slices and a matmul have no such slow path. On a GPU the
    native convolution is faster (``cnn_conv="auto"`` picks it there).

    Raises:
        ValueError: padding, dilation, groups or layouts that this form does not cover.
    """
    if isinstance(padding, str):
        valid = padding.upper() == "VALID"
    else:
        valid = all(tuple(p) == (0, 0) for p in padding)
    dilated = any(d != 1 for d in (lhs_dilation or ()) + tuple(rhs_dilation or ()))
    layouts = dimension_numbers
    if layouts is not None and not isinstance(layouts, tuple):
        layouts = (layouts.lhs_spec, layouts.rhs_spec, layouts.out_spec)
    nhwc = layouts is None or tuple(layouts) in (
        ("NHWC", "HWIO", "NHWC"),
        ((0, 3, 1, 2), (3, 2, 0, 1), (0, 3, 1, 2)),
    )
    if not valid or dilated or feature_group_count != 1 or not nhwc or lhs.ndim != 4:
        raise ValueError(
            "sliced_conv covers 2-D NHWC/HWIO convolutions with VALID padding, no "
            f"dilation and one group; got padding={padding!r}, lhs_dilation={lhs_dilation}, "
            f"rhs_dilation={rhs_dilation}, groups={feature_group_count}, "
            f"dimension_numbers={dimension_numbers}, input rank {lhs.ndim}"
        )
    kh, kw, cin, cout = rhs.shape
    sh, sw = window_strides
    n, h, w, c = lhs.shape
    oh, ow = (h - kh) // sh + 1, (w - kw) // sw + 1
    columns = [
        jax.lax.slice(
            lhs, (0, i, j, 0), (n, i + (oh - 1) * sh + 1, j + (ow - 1) * sw + 1, c), (1, sh, sw, 1)
        )
        for i in range(kh)
        for j in range(kw)
    ]
    patches = jnp.concatenate(columns, axis=-1)  # [N, OH, OW, kh * kw * C], (i, j, c) order
    kernel = rhs.reshape(kh * kw * cin, cout)  # HWIO flattens in the same (i, j, c) order
    return jnp.einsum("nhwk,ko->nhwo", patches, kernel, precision=precision)


class PixelEncoder(nn.Module):
    """``SharedCNN`` (SPEC C.1): ``x / 255`` then ``num_layers`` 3x3 convs, flattened.

    Conv(C -> F, stride 2) -> ReLU, then ``num_layers - 1`` x [Conv(F -> F, stride 1) ->
    ReLU], no padding: 84 x 84 x 9 -> 35 x 35 x 32 = 39200 features. Channels-last input;
    the features are flattened in (H, W, C) order (PyTorch flattens (C, H, W); only the
    parameter layout of the next Linear differs). Parameter names ``conv_{i}``.

    ``dtype`` is the convolutions' compute dtype: ``float32`` (the original) or
    ``bfloat16`` (mixed precision: float32 parameters, bfloat16 activations and
    convolutions, float32 features out; about half the memory traffic on a GPU).
    ``conv`` is ``"xla"`` (``lax.conv_general_dilated``) or ``"slices"``
    (:func:`sliced_conv`, for the CPU); both have the same parameters.

    Shapes: ``uint8 (or float)[..., H, W, C] -> float32[..., D]``.
    """

    num_layers: int = 4
    num_filters: int = 32
    preset: str = "thesis"
    dtype: Any = jnp.float32
    conv: str = "xla"

    @nn.compact
    def __call__(self, pixels: jax.Array) -> jax.Array:
        if self.conv not in ("xla", "slices"):
            raise ValueError(f"PixelEncoder.conv must be 'xla' or 'slices', got {self.conv!r}")
        convolve = sliced_conv if self.conv == "slices" else jax.lax.conv_general_dilated
        lead = pixels.shape[:-3]
        x = pixels.reshape((-1,) + pixels.shape[-3:]).astype(jnp.float32) / 255.0
        x = x.astype(self.dtype)
        for i in range(self.num_layers):
            x = nn.Conv(
                self.num_filters,
                (3, 3),
                strides=2 if i == 0 else 1,
                padding="VALID",
                kernel_init=preset_kernel_init(self.preset),
                bias_init=nn.initializers.zeros,
                dtype=self.dtype,
                param_dtype=jnp.float32,
                conv_general_dilated=convolve,
                name=f"conv_{i}",
            )(x)
            x = nn.relu(x)
        return x.astype(jnp.float32).reshape(lead + (-1,))


class RobotEncoder(nn.Module):
    """``RobotEncoder`` (SPEC C.1): [Linear -> ReLU] per hidden width, then Linear -> LN -> ReLU.

    With ``hidden_dims = (64, 128)``: Linear(R -> 64), ReLU, Linear(64 -> 128),
    LayerNorm(128), ReLU (LayerNorm before the last ReLU). Parameter names ``dense_{i}``
    and ``norm``. Shapes: ``[..., R] -> [..., hidden_dims[-1]]``.
    """

    hidden_dims: Sequence[int] = (64, 128)
    preset: str = "thesis"

    @nn.compact
    def __call__(self, robot: jax.Array) -> jax.Array:
        x = robot.astype(jnp.float32)
        kernel_init = preset_kernel_init(self.preset)
        for i, width in enumerate(self.hidden_dims):
            x = nn.Dense(
                width, kernel_init=kernel_init, bias_init=nn.initializers.zeros, name=f"dense_{i}"
            )(x)
            if i == len(self.hidden_dims) - 1:
                x = nn.LayerNorm(epsilon=LAYER_NORM_EPS, name="norm")(x)
            x = nn.relu(x)
        return x


def _with_robot(features: jax.Array, robot_features: jax.Array | None) -> jax.Array:
    if robot_features is None:
        return features
    return jnp.concatenate([features, robot_features], axis=-1)


class PixelActor(nn.Module):
    """Pixel actor head: Projection(CNN features) ++ robot features -> trunk -> (mu, log_std).

    SPEC C.1 "Actor": input ``concat(image_proj, robot_feat)`` (or the projection alone).
    The CNN and the robot encoder are *not* part of this module (they are shared).
    Shapes: ``([..., D], [..., R'] | None) -> ([..., A], [..., A])``.
    """

    action_dim: int
    feature_dim: int
    hidden_dims: Sequence[int]
    preset: str = "thesis"

    @nn.compact
    def __call__(
        self, features: jax.Array, robot_features: jax.Array | None = None
    ) -> tuple[jax.Array, jax.Array]:
        x = Projection(self.feature_dim, self.preset, name="projection")(features)
        x = _with_robot(x, robot_features)
        out = Trunk(self.hidden_dims, 2 * self.action_dim, self.preset, name="trunk")(x)
        mu, raw = jnp.split(out, 2, axis=-1)
        return mu, log_std_from_raw(raw, self.preset)


class PixelTwinCritic(nn.Module):
    """Pixel twin-critic head: Projection(CNN features) ++ robot features ++ action -> Q1, Q2.

    SPEC C.1 "Critic" (the cost critic has the identical structure). Parameter names as
    :class:`TwinCritic` (``projection``, ``q_heads``), so :func:`encoder_mask` applies.
    Shapes: ``([..., D], [..., R'] | None, [..., A]) -> [2, ...]``.
    """

    feature_dim: int
    hidden_dims: Sequence[int]
    preset: str = "thesis"

    @nn.compact
    def __call__(
        self, features: jax.Array, robot_features: jax.Array | None, action: jax.Array
    ) -> jax.Array:
        x = Projection(self.feature_dim, self.preset, name="projection")(features)
        x = jnp.concatenate([_with_robot(x, robot_features), action], axis=-1)
        return twin_q_heads(self.hidden_dims, self.preset)(x)


class PixelDecoder(nn.Module):
    """SAC-AE decoder (SPEC C.1): mirrors :class:`PixelEncoder`.

    Linear(F -> filters * h * w) -> ReLU -> reshape [h, w, filters], then ``num_layers -
    1`` x [ConvTranspose(3x3, stride 1) -> ReLU] (35 -> 37 -> 39 -> 41), then
    ConvTranspose(filters -> C, 3x3, stride 2, PyTorch ``output_padding`` as needed)
    (41 -> 84). No output activation. Init: PyTorch-default-like fan-in uniform (the
    original does not re-initialise the decoder); biases 0.

    Shapes: ``[..., F] -> float32[..., H, W, C]``.
    """

    image_shape: tuple[int, int, int]
    num_layers: int = 4
    num_filters: int = 32

    @nn.compact
    def __call__(self, latent: jax.Array) -> jax.Array:
        height, width, channels = self.image_shape
        h, w = conv_output_hw((height, width), self.num_layers)
        kernel_init = preset_kernel_init("modern")
        lead = latent.shape[:-1]
        x = nn.Dense(
            self.num_filters * h * w,
            kernel_init=kernel_init,
            bias_init=nn.initializers.zeros,
            name="dense",
        )(latent.reshape((-1, latent.shape[-1])))
        x = nn.relu(x).reshape((-1, h, w, self.num_filters))
        for i in range(self.num_layers - 1):
            x = nn.ConvTranspose(
                self.num_filters,
                (3, 3),
                strides=(1, 1),
                padding="VALID",
                kernel_init=kernel_init,
                bias_init=nn.initializers.zeros,
                name=f"deconv_{i}",
            )(x)
            x = nn.relu(x)
        # Stride-2 transposed conv; "VALID" pads the dilated input by k - 1 = 2 per side,
        # PyTorch's output_padding adds the missing rows/cols at the high end.
        extra_h = height - (2 * x.shape[-3] + 1)
        extra_w = width - (2 * x.shape[-2] + 1)
        x = nn.ConvTranspose(
            channels,
            (3, 3),
            strides=(2, 2),
            padding=((2, 2 + extra_h), (2, 2 + extra_w)),
            kernel_init=kernel_init,
            bias_init=nn.initializers.zeros,
            name=f"deconv_{self.num_layers - 1}",
        )(x)
        return x.reshape(lead + (height, width, channels))


class PixelSACNetworks(NamedTuple):
    """The pixel-agent networks (SPEC C.1), as pure ``init``/``apply`` pairs.

    Attributes:
        encoder: the *shared* encoder. ``init(key) -> {"cnn": ..., "robot_encoder": ...}``
            (no ``robot_encoder`` entry without a robot vector); ``apply(params, pixels
            [..., H, W, C], robot [..., R] | None) -> (features [..., D], robot_features
            [..., R'] | None)``.
        actor: ``apply(params, features, robot_features) -> (mu [..., A], log_std [..., A])``.
        critic: ``apply(params, features, robot_features, action) -> q [2, ...]``; also
            the cost critic and the targets' heads.
        decoder: ``apply(params, latent [..., F]) -> float32[..., H, W, C]`` (SAC-AE).
        cnn: ``(cnn_params, pixels [..., H, W, C]) -> features [..., D]``, the CNN alone
            (``cnn_params = encoder_params["cnn"]``).
        critic_latent: ``(projection_params, features [..., D]) -> [..., F]``, a head's
            projection alone (``projection_params = head_params["params"]["projection"]``;
            on the critic's head this is the SAC-AE latent).
        feature_dim: ``D``, the CNN output size (39200 at 84 x 84 x 9).
    """

    encoder: Network
    actor: Network
    critic: Network
    decoder: Network
    cnn: Callable[[Params, jax.Array], jax.Array]
    critic_latent: Callable[[Params, jax.Array], jax.Array]
    feature_dim: int


def make_pixel_sac_networks(
    image_shape: Sequence[int],
    robot_dim: int,
    action_dim: int,
    *,
    preset: str = "thesis",
    feature_dim: int = 1024,
    hidden_dims: Sequence[int] = (1024, 512, 256),
    robot_hidden_dims: Sequence[int] = (64, 128),
    cnn_layers: int = 4,
    cnn_filters: int = 32,
    cnn_dtype: str = "float32",
    cnn_conv: str = "auto",
) -> PixelSACNetworks:
    """Builds the pixel SAC networks (SPEC C.1).

    Args:
        image_shape: ``(H, W, C)`` of the stacked pixels (84, 84, 9).
        robot_dim: ``R``, size of the robot vector (10), or 0 for pixels only.
        action_dim: ``A``.
        preset: ``"thesis"`` (orthogonal gain sqrt 2, unbounded log_std) or ``"modern"``.
        feature_dim: ``F``, the projection width of every head (``encoder_feature_dim``).
        hidden_dims: trunk widths of the actor and critic heads.
        robot_hidden_dims: robot encoder widths (thesis Push/Barrier (64, 128)).
        cnn_layers: conv layers of the CNN (4).
        cnn_filters: filters per conv layer (32).
        cnn_dtype: compute dtype of the CNN, one of ``CNN_DTYPES`` (``"float32"``, the
            original; ``"bfloat16"``, mixed precision).
        cnn_conv: one of ``CNN_CONVS``: how the CNN convolves (``"auto"``: slices on
            the CPU, XLA's convolution elsewhere); the parameters are the same.

    Returns:
        :class:`PixelSACNetworks`.

    Raises:
        ValueError: for an unknown preset, bad sizes or images too small for the CNN.
    """
    if preset not in PRESETS:
        raise ValueError(f"unknown network preset {preset!r}; expected one of {PRESETS}")
    image_shape = tuple(int(s) for s in image_shape)
    if len(image_shape) != 3:
        raise ValueError(f"image_shape must be (H, W, C), got {image_shape}")
    hidden_dims = tuple(int(h) for h in hidden_dims)
    robot_hidden_dims = tuple(int(h) for h in robot_hidden_dims)
    for name, value in (
        ("action_dim", action_dim),
        ("feature_dim", feature_dim),
        ("cnn_layers", cnn_layers),
        ("cnn_filters", cnn_filters),
    ):
        if int(value) < 1:
            raise ValueError(f"{name} must be >= 1, got {value}")
    if robot_dim < 0 or (robot_dim and not robot_hidden_dims):
        raise ValueError(f"bad robot encoder: robot_dim={robot_dim}, dims={robot_hidden_dims}")
    if cnn_dtype not in CNN_DTYPES:
        raise ValueError(f"unknown cnn_dtype {cnn_dtype!r}; expected one of {CNN_DTYPES}")
    h, w = conv_output_hw(image_shape[:2], cnn_layers)
    cnn_features = h * w * cnn_filters

    cnn = PixelEncoder(
        cnn_layers, cnn_filters, preset, jnp.dtype(cnn_dtype), resolve_cnn_conv(cnn_conv)
    )
    robot_encoder = RobotEncoder(robot_hidden_dims, preset) if robot_dim else None
    actor = PixelActor(action_dim, feature_dim, hidden_dims, preset)
    critic = PixelTwinCritic(feature_dim, hidden_dims, preset)
    decoder = PixelDecoder(image_shape, cnn_layers, cnn_filters)
    projection = Projection(feature_dim, preset)

    dummy_pixels = jnp.zeros((1,) + image_shape, jnp.uint8)
    dummy_robot = jnp.zeros((1, max(robot_dim, 1)), jnp.float32)
    dummy_features = jnp.zeros((1, cnn_features), jnp.float32)
    dummy_robot_features = jnp.zeros((1, robot_hidden_dims[-1]), jnp.float32) if robot_dim else None
    dummy_action = jnp.zeros((1, action_dim), jnp.float32)
    dummy_latent = jnp.zeros((1, feature_dim), jnp.float32)

    def encoder_init(key: PRNGKey) -> Params:
        key_cnn, key_robot = jax.random.split(key)
        params = {"cnn": cnn.init(key_cnn, dummy_pixels)}
        if robot_encoder is not None:
            params["robot_encoder"] = robot_encoder.init(key_robot, dummy_robot)
        return params

    def encoder_apply(params: Params, pixels: jax.Array, robot: jax.Array | None = None):
        features = cnn.apply(params["cnn"], pixels)
        if robot_encoder is None:
            return features, None
        if robot is None:
            raise ValueError("this pixel encoder has a robot encoder: pass the robot vector")
        return features, robot_encoder.apply(params["robot_encoder"], robot)

    def critic_latent(projection_params: Params, features: jax.Array) -> jax.Array:
        return projection.apply({"params": projection_params}, features)

    return PixelSACNetworks(
        encoder=Network(init=encoder_init, apply=encoder_apply),
        actor=Network(
            init=lambda key: actor.init(key, dummy_features, dummy_robot_features),
            apply=actor.apply,
        ),
        critic=Network(
            init=lambda key: critic.init(key, dummy_features, dummy_robot_features, dummy_action),
            apply=critic.apply,
        ),
        decoder=Network(init=lambda key: decoder.init(key, dummy_latent), apply=decoder.apply),
        cnn=cnn.apply,
        critic_latent=critic_latent,
        feature_dim=cnn_features,
    )
