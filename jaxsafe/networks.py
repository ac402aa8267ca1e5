"""Flax Linen networks of the SAC agents (state and pixel) and the tanh-Gaussian policy head.

Nothing outside this module knows that the networks are Linen modules: callers
get a :class:`Network` pair of pure functions ``init(key) -> params`` and
``apply(params, *inputs)``, brax style, so a later move to another Flax API only
changes this file.

The ``"thesis"`` preset reproduces SPEC C.1 (the ``sac_state`` model):

* every network (actor, critic, cost critic and each target) owns a
  ``projection`` head, ``RLProjection`` = Linear(O -> F) -> LayerNorm -> ReLU;
* the trunks are ``[Linear -> LayerNorm -> ReLU] x len(hidden_dims)`` then a
  Linear output layer;
* every Linear is orthogonal with gain sqrt(2) and bias 0, output layers included;
  LayerNorm has PyTorch's default init and epsilon (1e-5);
* the actor outputs ``(mu, raw)`` and ``log_std = -10 + 6 (raw + 1)``, an
  *unbounded* affine map (no tanh, no clamp; SPEC H.6);
* the critic is a twin: one projection feeds two Q trunks on
  ``concat(features, action)``.

``layer_norm=False`` (state SAC's ``--no-layer-norm``) removes every LayerNorm of the
state networks (projection and trunks), and ``num_atoms = N > 0`` makes the twin critic
output ``N`` logits per head (a categorical critic); the defaults are SPEC C.1.

The ``"modern"`` preset keeps the architecture but uses PyTorch-default-like
fan-in uniform init and a tanh-bounded ``log_std`` in ``[-5, 2]`` (DrQ style).
It is not part of the thesis system.

Pixel networks (SPEC C.1; :func:`make_pixel_sac_networks`, used by
:mod:`jaxsafe.algos.pixel_sac`): :class:`PixelEncoder` (``SharedCNN``: ``x / 255``, a 3x3
stride-2 conv then 3 stride-1 convs, 32 filters, no padding, 84 x 84 x 9 -> 39200
features, channels-last), :class:`RobotEncoder` (Linear -> ReLU -> Linear -> LayerNorm
-> ReLU), the heads :class:`PixelActor` / :class:`PixelTwinCritic` (own projection, robot
features concatenated after it) and the SAC-AE :class:`PixelDecoder` (PyTorch-default-like
init). The CNN and robot encoder are separate networks because they are shared.

Parameter trees: every leaf under the top-level module name ``"projection"``
(see :data:`ENCODER_MODULES`) belongs to the *encoder* group, which the soft
target update moves with ``encoder_tau``; everything else is a *head* and moves
with ``critic_tau`` (SPEC C.2 step 4). :func:`encoder_mask` returns this split.

Shapes use the axis letters ``O`` observation dims, ``A`` action dims, ``F``
feature dims and ``...`` any leading batch axes.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp

from jaxsafe.types import Params, PRNGKey

PRESETS = ("thesis", "modern")

# Top-level module names whose parameters form the "encoder" group of the
# soft target update (encoder_tau). The pixel agents keep their shared CNN and robot
# encoder in a separate subtree that moves with encoder_tau as a whole
# (jaxsafe.algos.pixel_sac); their per-network heads use this mask unchanged.
ENCODER_MODULES = ("projection",)

# SPEC C.1 / C.5: log_std in [-10, 2].
THESIS_LOG_STD_MIN = -10.0
THESIS_LOG_STD_MAX = 2.0
MODERN_LOG_STD_MIN = -5.0
MODERN_LOG_STD_MAX = 2.0

# PyTorch's LayerNorm epsilon (flax's default is 1e-6).
_LAYER_NORM_EPS = 1e-5


@jax.custom_batching.custom_vmap
def _qr(matrix: jax.Array) -> tuple[jax.Array, jax.Array]:
    q, r = jnp.linalg.qr(matrix)
    return q, r


@_qr.def_vmap
def _qr_vmap(axis_size, in_batched, matrix):
    # Batched QR runs as a loop of single QRs. jax 0.10's CPU runtime deadlocks on a
    # 2-core machine when two batched LAPACK calls are in flight at once (a vmapped init
    # of several thesis networks does exactly that); single QRs do not.
    del axis_size
    if not in_batched[0]:
        return _qr(matrix), (False, False)
    return jax.lax.map(_qr, matrix), (True, True)


def orthogonal(scale: float = 1.0) -> Callable[..., jax.Array]:
    """``flax.linen.initializers.orthogonal(scale)`` (last axis = columns), same values.

    The difference is only how a *batch* of these inits (``jax.vmap`` over seeds, the
    ``nn.vmap`` twin Q heads) runs: one QR after the other instead of one batched LAPACK
    call, which avoids a CPU-runtime deadlock of jax 0.10 on small machines (see
    :func:`_qr_vmap`).
    """

    def init(key: jax.Array, shape: Sequence[int], dtype: Any = jnp.float32) -> jax.Array:
        shape = tuple(shape)
        if len(shape) < 2:
            raise ValueError(f"orthogonal init needs at least 2 dims, got shape {shape}")
        n_cols = shape[-1]
        n_rows = math.prod(shape) // n_cols
        matrix_shape = (n_cols, n_rows) if n_rows < n_cols else (n_rows, n_cols)
        a = jax.random.normal(key, matrix_shape, dtype)
        q, r = _qr(a)
        q = q * jnp.sign(jnp.diag(r))
        if n_rows < n_cols:
            q = q.T
        return (scale * q.reshape(shape)).astype(dtype)

    return init


def _kernel_init(preset: str) -> Callable[..., jax.Array]:
    if preset == "thesis":
        return orthogonal(scale=math.sqrt(2.0))
    # PyTorch nn.Linear default: U(-1/sqrt(fan_in), 1/sqrt(fan_in)).
    return nn.initializers.variance_scaling(1.0 / 3.0, "fan_in", "uniform")


class Projection(nn.Module):
    """``RLProjection``: Linear(O -> F) -> LayerNorm -> ReLU (SPEC C.1).

    ``layer_norm=False`` drops the LayerNorm (Linear -> ReLU; state SAC's
    ``--no-layer-norm``). Shapes: ``[..., O] -> [..., F]``.
    """

    feature_dim: int
    preset: str = "thesis"
    layer_norm: bool = True

    @nn.compact
    def __call__(self, obs: jax.Array) -> jax.Array:
        x = nn.Dense(
            self.feature_dim,
            kernel_init=_kernel_init(self.preset),
            bias_init=nn.initializers.zeros,
            name="dense",
        )(obs)
        if self.layer_norm:
            x = nn.LayerNorm(epsilon=_LAYER_NORM_EPS, name="norm")(x)
        return nn.relu(x)


class Trunk(nn.Module):
    """``[Linear -> LayerNorm -> ReLU] * len(hidden_dims)`` then ``Linear(out_dim)``.

    The LayerNorm sits between each hidden Linear and its ReLU (as in the thesis'
    networks and FastSAC's critic); ``layer_norm=False`` drops them.
    Parameter names: ``hidden_{i}``, ``norm_{i}`` (with LayerNorm) and ``output``.
    Shapes: ``[..., D] -> [..., out_dim]``.
    """

    hidden_dims: Sequence[int]
    out_dim: int
    preset: str = "thesis"
    layer_norm: bool = True

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        kernel_init = _kernel_init(self.preset)
        for i, width in enumerate(self.hidden_dims):
            x = nn.Dense(
                width, kernel_init=kernel_init, bias_init=nn.initializers.zeros, name=f"hidden_{i}"
            )(x)
            if self.layer_norm:
                x = nn.LayerNorm(epsilon=_LAYER_NORM_EPS, name=f"norm_{i}")(x)
            x = nn.relu(x)
        return nn.Dense(
            self.out_dim, kernel_init=kernel_init, bias_init=nn.initializers.zeros, name="output"
        )(x)


def _log_std(raw: jax.Array, preset: str) -> jax.Array:
    """The actor's ``log_std`` from the raw trunk output (SPEC C.1, H.6)."""
    if preset == "thesis":
        # Unbounded affine map: -10 + 0.5 * (2 - (-10)) * (raw + 1) = -10 + 6 (raw + 1).
        lo, hi = THESIS_LOG_STD_MIN, THESIS_LOG_STD_MAX
        return lo + 0.5 * (hi - lo) * (raw + 1.0)
    lo, hi = MODERN_LOG_STD_MIN, MODERN_LOG_STD_MAX
    return lo + 0.5 * (hi - lo) * (jnp.tanh(raw) + 1.0)


class Actor(nn.Module):
    """Gaussian policy parameters before the tanh squashing (SPEC C.1 "Actor").

    Returns ``(mu, log_std)``; the policy is ``tanh(Normal(mu, exp(log_std)))``.
    Shapes: ``[..., O] -> ([..., A], [..., A])``.
    """

    action_dim: int
    feature_dim: int
    hidden_dims: Sequence[int]
    preset: str = "thesis"
    layer_norm: bool = True

    @nn.compact
    def __call__(self, obs: jax.Array) -> tuple[jax.Array, jax.Array]:
        features = Projection(self.feature_dim, self.preset, self.layer_norm, name="projection")(
            obs
        )
        out = Trunk(
            self.hidden_dims, 2 * self.action_dim, self.preset, self.layer_norm, name="trunk"
        )(features)
        mu, raw = jnp.split(out, 2, axis=-1)
        return mu, _log_std(raw, self.preset)


class _QTrunk(nn.Module):
    """One Q trunk; returns ``[...]`` (the trailing 1 squeezed), or with ``num_atoms > 0``
    the ``[..., num_atoms]`` logits of a categorical value distribution."""

    hidden_dims: Sequence[int]
    preset: str = "thesis"
    layer_norm: bool = True
    num_atoms: int = 0

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        out_dim = self.num_atoms if self.num_atoms > 0 else 1
        out = Trunk(self.hidden_dims, out_dim, self.preset, self.layer_norm, name="trunk")(x)
        return out if self.num_atoms > 0 else out[..., 0]


def _twin_q_heads(hidden_dims, preset, layer_norm=True, num_atoms=0):
    """The two Q trunks as one ``nn.vmap`` module (params with a leading axis of 2).

    Call it inside a parent's ``@nn.compact`` method; its parameters are named
    ``q_heads``.
    """
    twin = nn.vmap(
        _QTrunk,
        variable_axes={"params": 0},
        split_rngs={"params": True},
        in_axes=None,
        out_axes=0,
        axis_size=2,
    )
    return twin(hidden_dims, preset, layer_norm, num_atoms, name="q_heads")


class TwinCritic(nn.Module):
    """Projection head shared by two Q trunks (SPEC C.1 "Critic").

    The two trunks are one ``nn.vmap``-ed module, so their parameters carry a
    leading axis of size 2 (``q_heads/trunk/hidden_0/kernel: [2, F + A, H]``).
    The cost critic uses the identical structure with its own parameters (always
    scalar). With ``num_atoms > 0`` each head outputs the logits of a categorical value
    distribution (:mod:`jaxsafe.algos.distributional`).

    Shapes: ``([..., O], [..., A]) -> [2, ...]`` (axis 0 = Q1, Q2), or ``[2, ..., N]``
    logits with ``N = num_atoms > 0``.
    """

    feature_dim: int
    hidden_dims: Sequence[int]
    preset: str = "thesis"
    layer_norm: bool = True
    num_atoms: int = 0

    @nn.compact
    def __call__(self, obs: jax.Array, action: jax.Array) -> jax.Array:
        features = Projection(self.feature_dim, self.preset, self.layer_norm, name="projection")(
            obs
        )
        x = jnp.concatenate([features, action], axis=-1)
        return _twin_q_heads(self.hidden_dims, self.preset, self.layer_norm, self.num_atoms)(x)


class Network(NamedTuple):
    """A pure ``init`` / ``apply`` pair (the Flax boundary).

    Attributes:
        init: ``key -> params``.
        apply: ``(params, *inputs) -> outputs``.
    """

    init: Callable[[PRNGKey], Params]
    apply: Callable[..., Any]


class SACNetworks(NamedTuple):
    """The state SAC networks.

    Attributes:
        actor: ``apply(params, obs [..., O]) -> (mu [..., A], log_std [..., A])``.
        critic: ``apply(params, obs [..., O], action [..., A]) -> q [2, ...]`` (or
            logits ``[2, ..., N]`` with ``num_atoms = N > 0``); also the target's.
        cost_critic: the cost critic (and its target), always scalar: ``q [2, ...]``.
            The same network as ``critic`` when that is scalar.
    """

    actor: Network
    critic: Network
    cost_critic: Network


def make_sac_networks(
    obs_dim: int,
    action_dim: int,
    *,
    preset: str = "thesis",
    feature_dim: int = 1024,
    hidden_dims: Sequence[int] = (1024, 512, 256),
    layer_norm: bool = True,
    num_atoms: int = 0,
) -> SACNetworks:
    """Builds the actor and twin-critic networks of the state SAC agent.

    Args:
        obs_dim: ``O``, the flat observation size (``flatten_obs``).
        action_dim: ``A``.
        preset: ``"thesis"`` (SPEC C.1) or ``"modern"`` (see module docstring).
        feature_dim: ``F``, the projection width (``encoder_feature_dim``).
        hidden_dims: widths of the hidden layers of every trunk.
        layer_norm: LayerNorm between every hidden Linear (projection included) and its
            ReLU, in actor and critics (SPEC C.1 has them); False drops them all.
        num_atoms: 0 for a scalar reward critic, else ``N >= 2`` logits per head (C51).

    Returns:
        The :class:`SACNetworks` pair of pure ``init``/``apply`` functions.

    Raises:
        ValueError: for an unknown preset or non-positive sizes.
    """
    if preset not in PRESETS:
        raise ValueError(f"unknown network preset {preset!r}; expected one of {PRESETS}")
    for name, value in (
        ("obs_dim", obs_dim),
        ("action_dim", action_dim),
        ("feature_dim", feature_dim),
    ):
        if int(value) < 1:
            raise ValueError(f"{name} must be >= 1, got {value}")
    hidden_dims = tuple(int(h) for h in hidden_dims)
    if any(h < 1 for h in hidden_dims):
        raise ValueError(f"hidden_dims must all be >= 1, got {hidden_dims}")
    valid_atoms = isinstance(num_atoms, int) and not isinstance(num_atoms, bool)
    if not valid_atoms or not (num_atoms == 0 or num_atoms >= 2):
        raise ValueError(f"num_atoms must be 0 (scalar critic) or >= 2, got {num_atoms!r}")

    actor = Actor(action_dim, feature_dim, hidden_dims, preset, layer_norm)
    dummy_obs = jnp.zeros((1, obs_dim), jnp.float32)
    dummy_action = jnp.zeros((1, action_dim), jnp.float32)

    def critic_network(atoms: int) -> Network:
        critic = TwinCritic(feature_dim, hidden_dims, preset, layer_norm, atoms)
        return Network(
            init=lambda key: critic.init(key, dummy_obs, dummy_action), apply=critic.apply
        )

    critic = critic_network(num_atoms)
    return SACNetworks(
        actor=Network(
            init=lambda key: actor.init(key, dummy_obs),
            apply=actor.apply,
        ),
        critic=critic,
        cost_critic=critic if num_atoms == 0 else critic_network(0),
    )


def encoder_mask(params: Params) -> Params:
    """Marks the encoder-group leaves of a network's parameter tree.

    A leaf is in the encoder group when its path (below the ``"params"``
    collection) starts with one of :data:`ENCODER_MODULES`.

    Args:
        params: a parameter tree as returned by ``Network.init``.

    Returns:
        A tree of Python bools with the structure of ``params``: True for the
        encoder group (soft-updated with ``encoder_tau``), False for the heads
        (``critic_tau``).
    """

    def is_encoder(path: tuple[Any, ...], _leaf: Any) -> bool:
        names = [getattr(entry, "key", getattr(entry, "name", None)) for entry in path]
        names = [n for n in names if n != "params"]
        return bool(names) and names[0] in ENCODER_MODULES

    return jax.tree_util.tree_map_with_path(is_encoder, params)


def tanh_log_det_jacobian(x: jax.Array) -> jax.Array:
    """``log |d tanh(x) / dx| = log(1 - tanh(x)^2)``, computed stably.

    Uses ``2 (log 2 - x - softplus(-2 x))`` (PyTorch ``TanhTransform``), which
    stays finite where ``1 - tanh(x)^2`` underflows.

    Shapes: ``[...] -> [...]`` (element-wise).
    """
    return 2.0 * (jnp.log(2.0) - x - jax.nn.softplus(-2.0 * x))


def tanh_gaussian_log_prob(x: jax.Array, mu: jax.Array, log_std: jax.Array) -> jax.Array:
    """Log-density of ``a = tanh(x)``, ``x ~ Normal(mu, exp(log_std))``, at pre-tanh ``x``.

    ``log pi(a) = sum_i [log N(x_i; mu_i, std_i) - log(1 - tanh(x_i)^2)]`` (change
    of variables, summed over the action dims).

    Shapes: ``[..., A], [..., A], [..., A] -> [...]``.
    """
    z = (x - mu) * jnp.exp(-log_std)
    normal = -0.5 * jnp.square(z) - log_std - 0.5 * jnp.log(2.0 * jnp.pi)
    return jnp.sum(normal - tanh_log_det_jacobian(x), axis=-1)


def sample_tanh_gaussian(
    mu: jax.Array, log_std: jax.Array, key: PRNGKey
) -> tuple[jax.Array, jax.Array]:
    """Reparameterised sample of the squashed Gaussian and its log-probability.

    ``x = mu + exp(log_std) * eps`` with ``eps = jax.random.normal(key, mu.shape)``,
    ``a = tanh(x)``. The log-probability is computed from ``eps`` directly (same
    value as :func:`tanh_gaussian_log_prob` at ``x``, with less rounding).

    Args:
        mu: float32[..., A].
        log_std: float32[..., A].
        key: PRNG key; consumed by exactly one ``jax.random.normal`` draw of shape
            ``mu.shape`` (tests rely on this).

    Returns:
        ``(action float32[..., A] in (-1, 1), log_prob float32[...])``.
    """
    eps = jax.random.normal(key, mu.shape, mu.dtype)
    x = mu + jnp.exp(log_std) * eps
    normal = -0.5 * jnp.square(eps) - log_std - 0.5 * jnp.log(2.0 * jnp.pi)
    log_prob = jnp.sum(normal - tanh_log_det_jacobian(x), axis=-1)
    return jnp.tanh(x), log_prob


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
            f"(need at least {2 * num_layers + 1} pixels per side)"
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
                kernel_init=_kernel_init(self.preset),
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
        kernel_init = _kernel_init(self.preset)
        for i, width in enumerate(self.hidden_dims):
            x = nn.Dense(
                width, kernel_init=kernel_init, bias_init=nn.initializers.zeros, name=f"dense_{i}"
            )(x)
            if i == len(self.hidden_dims) - 1:
                x = nn.LayerNorm(epsilon=_LAYER_NORM_EPS, name="norm")(x)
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
        return mu, _log_std(raw, self.preset)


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
        return _twin_q_heads(self.hidden_dims, self.preset)(x)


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
        kernel_init = _kernel_init("modern")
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
