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

Pixel networks (SPEC C.1; :func:`jaxsafe.pixel_networks.make_pixel_sac_networks`, used by
:mod:`jaxsafe.algos.pixel_sac`; they share this module's projection, trunks and init): :class:`PixelEncoder` (``SharedCNN``: ``x / 255``, a 3x3
stride-2 conv then 3 stride-1 convs, 32 filters, no padding, 84 x 84 x 9 -> 39200
features, channels-last), :class:`RobotEncoder` (Linear -> ReLU -> Linear -> LayerNorm
-> ReLU), the heads :class:`PixelActor` / :class:`PixelTwinCritic` (own projection, robot
features concatenated after it) and the SAC-AE :class:`PixelDecoder` (PyTorch-default-like
init). The CNN and robot encoder are separate networks because they are shared.
They live in :mod:`jaxsafe.pixel_networks`.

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
LAYER_NORM_EPS = 1e-5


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


def preset_kernel_init(preset: str) -> Callable[..., jax.Array]:
    """The Linear kernel init of a preset: orthogonal gain sqrt 2 (thesis) or fan-in uniform."""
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
            kernel_init=preset_kernel_init(self.preset),
            bias_init=nn.initializers.zeros,
            name="dense",
        )(obs)
        if self.layer_norm:
            x = nn.LayerNorm(epsilon=LAYER_NORM_EPS, name="norm")(x)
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
        kernel_init = preset_kernel_init(self.preset)
        for i, width in enumerate(self.hidden_dims):
            x = nn.Dense(
                width, kernel_init=kernel_init, bias_init=nn.initializers.zeros, name=f"hidden_{i}"
            )(x)
            if self.layer_norm:
                x = nn.LayerNorm(epsilon=LAYER_NORM_EPS, name=f"norm_{i}")(x)
            x = nn.relu(x)
        return nn.Dense(
            self.out_dim, kernel_init=kernel_init, bias_init=nn.initializers.zeros, name="output"
        )(x)


def log_std_from_raw(raw: jax.Array, preset: str) -> jax.Array:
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
        return mu, log_std_from_raw(raw, self.preset)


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


def twin_q_heads(hidden_dims, preset, layer_norm=True, num_atoms=0):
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
        return twin_q_heads(self.hidden_dims, self.preset, self.layer_norm, self.num_atoms)(x)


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
