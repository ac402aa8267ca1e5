"""The static config and the state pytrees of the pixel agents (SPEC B, C.1-C.3).

:class:`PixelSACConfig` (hashable, closed over by
:func:`jaxsafe.algos.pixel_sac.make_pixel_sac`), :class:`PixelAgentState` (what one pixel
agent carries; see :mod:`jaxsafe.algos.pixel_sac` for who trains which parameters) and
:class:`PixelLosses` (the pure loss functions, exposed for tests).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp
from flax import struct

from jaxsafe import networks as nets
from jaxsafe import pixel_networks
from jaxsafe.algos import safety
from jaxsafe.algos.common import ActorAux, Learner, check_cost_mode, check_positive_ints
from jaxsafe.algos.hyperparams import COST_CRITIC_MODES, LAGRANGE_MODES
from jaxsafe.algos.sac_ae import AutoencoderState
from jaxsafe.types import Params

AUGMENTATIONS = ("none", "crop")


@dataclass(frozen=True)
class PixelSACConfig:
    """Static (hashable) configuration of the pixel agents.

    Attributes:
        image_shape: ``(H, W, C)`` of the stacked pixels, (84, 84, 9) in the thesis.
        action_dim: ``A`` (4 for Fetch).
        robot_dim: ``R``, length of ``obs["robot"]`` fed to the RobotEncoder (10, the
            thesis' ``--robot_shape 10``), or 0 for pixels only.
        network: ``"thesis"`` (SPEC C.1) or ``"modern"`` (see :mod:`jaxsafe.networks`).
        feature_dim: projection width ``F`` of every head (Reach 128, Push/Barrier 1024).
        hidden_dims: trunk widths (Reach (256, 256), Barrier (1024, 512, 256)).
        robot_hidden_dims: RobotEncoder widths (Push/Barrier (64, 128), Reach (32, 64)).
        cnn_layers: conv layers of the SharedCNN (4).
        cnn_filters: filters per conv layer (32).
        cnn_dtype: the CNN's compute dtype, ``"float32"`` (original) or ``"bfloat16"``.
        cnn_conv: how the CNN convolves, one of ``pixel_networks.CNN_CONVS`` (``"auto"``: slices
            on the CPU, XLA's convolution elsewhere).
        cost_mode: one of ``COST_MODES``, as :class:`jaxsafe.algos.sac.SACConfig`
            (``per_run``: several cost modes in one program, see :mod:`jaxsafe.algos.sac`).
        entropy_in_cost_target: the cost target includes ``-alpha log pi`` (SPEC C.3).
        safety_eval_samples: candidates of the safety-evaluation selector.
        actor_update_freq: actor/alpha step every this many updates.
        target_update_freq: soft target update every this many updates.
        use_teacher_reward: train on the Preference Reward (``teacher_reward``,
            ``teacher_alpha``; :func:`jaxsafe.algos.safety.compose_reward`).
        lagrange_normalize: divide the ``lagrangian`` actor loss by ``1 + lambda`` (not
            with ``per_run``).
        augmentation: ``"none"`` or ``"crop"`` (DrQ's pad + random crop).
        image_pad: crop padding (``image_pad``, 4).
        target_augmentations: K, next-obs views averaged in the target (DrQ 2).
        q_augmentations: M, obs views in the critic loss (DrQ 2).
        autoencoder: add the SAC-AE decoder and reconstruction step.
        autoencoder_update_freq: SAC-AE step every this many updates (1).
        latent_penalty: weight of SAC-AE's latent L2 term (0: none, as in the thesis).
        reproduce_drq_robot_bug: SPEC H.5; target views k >= 1 use augmented copies of the
            current obs (image and robot) instead of next_obs (only with a robot vector).
        flat_optimizer: every Adam on one flat parameter vector
            (:func:`jaxsafe.algos.common.make_adam`).
    """

    image_shape: tuple[int, int, int]
    action_dim: int
    robot_dim: int = 0
    network: str = "thesis"
    feature_dim: int = 1024
    hidden_dims: tuple[int, ...] = (1024, 512, 256)
    robot_hidden_dims: tuple[int, ...] = (64, 128)
    cnn_layers: int = 4
    cnn_filters: int = 32
    cnn_dtype: str = "float32"
    cnn_conv: str = "auto"
    cost_mode: str = "none"
    entropy_in_cost_target: bool = True
    safety_eval_samples: int = 10
    actor_update_freq: int = 1
    target_update_freq: int = 1
    use_teacher_reward: bool = False
    lagrange_normalize: bool = False
    augmentation: str = "none"
    image_pad: int = 4
    target_augmentations: int = 1
    q_augmentations: int = 1
    autoencoder: bool = False
    autoencoder_update_freq: int = 1
    latent_penalty: float = 0.0
    reproduce_drq_robot_bug: bool = False
    flat_optimizer: bool = False

    def __post_init__(self):
        for name in ("image_shape", "hidden_dims", "robot_hidden_dims"):
            object.__setattr__(self, name, tuple(int(v) for v in getattr(self, name)))
        if len(self.image_shape) != 3 or min(self.image_shape) < 1:
            raise ValueError(
                f"PixelSACConfig.image_shape must be (H, W, C), got {self.image_shape}"
            )
        check_cost_mode(self)
        if self.network not in nets.PRESETS:
            raise ValueError(f"unknown network {self.network!r}; expected one of {nets.PRESETS}")
        if self.cnn_conv not in pixel_networks.CNN_CONVS:
            raise ValueError(
                f"unknown cnn_conv {self.cnn_conv!r}; expected one of {pixel_networks.CNN_CONVS}"
            )
        if self.cnn_dtype not in pixel_networks.CNN_DTYPES:
            raise ValueError(
                f"unknown cnn_dtype {self.cnn_dtype!r}; expected one of {pixel_networks.CNN_DTYPES}"
            )
        if self.augmentation not in AUGMENTATIONS:
            raise ValueError(
                f"unknown augmentation {self.augmentation!r}; expected one of {AUGMENTATIONS}"
            )
        check_positive_ints(
            self,
            "action_dim",
            "feature_dim",
            "cnn_layers",
            "cnn_filters",
            "safety_eval_samples",
            "actor_update_freq",
            "target_update_freq",
            "target_augmentations",
            "q_augmentations",
            "autoencoder_update_freq",
        )
        for name in ("robot_dim", "image_pad"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                raise ValueError(f"PixelSACConfig.{name} must be an int >= 0, got {value!r}")
        if not self.hidden_dims or min(self.hidden_dims) < 1:
            raise ValueError(f"PixelSACConfig.hidden_dims must be positive, got {self.hidden_dims}")
        if self.robot_dim and (not self.robot_hidden_dims or min(self.robot_hidden_dims) < 1):
            raise ValueError(
                f"PixelSACConfig.robot_hidden_dims must be positive, got {self.robot_hidden_dims}"
            )
        if self.augmentation == "none" and (self.target_augmentations, self.q_augmentations) != (
            1,
            1,
        ):
            raise ValueError(
                "target_augmentations and q_augmentations > 1 need augmentation='crop' "
                f"(got K={self.target_augmentations}, M={self.q_augmentations} without it)"
            )
        if self.latent_penalty < 0:
            raise ValueError(f"latent_penalty must be >= 0, got {self.latent_penalty}")
        pixel_networks.conv_output_hw(self.image_shape[:2], self.cnn_layers)  # raises if too small

    @classmethod
    def drq(cls, image_shape, action_dim, **fields) -> PixelSACConfig:
        """DrQ defaults (SPEC C.2): crops with pad 4, K = M = 2."""
        defaults = {
            "augmentation": "crop",
            "image_pad": 4,
            "target_augmentations": 2,
            "q_augmentations": 2,
        }
        return cls(image_shape=image_shape, action_dim=action_dim, **{**defaults, **fields})

    @classmethod
    def sac_ae(cls, image_shape, action_dim, **fields) -> PixelSACConfig:
        """SAC-AE defaults (SPEC C.2): the autoencoder step, no augmentation."""
        return cls(image_shape=image_shape, action_dim=action_dim, autoencoder=True, **fields)

    @property
    def use_cost_critic(self) -> bool:
        return self.cost_mode in COST_CRITIC_MODES

    @property
    def use_lagrange(self) -> bool:
        return self.cost_mode in LAGRANGE_MODES

    @property
    def use_robot(self) -> bool:
        return self.robot_dim > 0

    @property
    def target_entropy(self) -> float:
        return -float(self.action_dim)


@struct.dataclass
class PixelAgentState:
    """All state of one pixel agent (see the module docstring for the ownership).

    Attributes:
        actor: actor head (projection + trunk) + Adam state.
        critic: ``{"encoder": {"cnn", "robot_encoder"}, "head": twin critic}`` + Adam.
        critic_target: ``{"encoder": ..., "head": ...}``, the targets' encoder copy and
            the target critic head.
        cost_critic: the cost-critic head + Adam (None without a cost critic).
        cost_critic_target: the target cost head (None without a cost critic); reads
            ``critic_target["encoder"]``.
        log_alpha: ``log alpha`` + Adam state.
        lagrange: the Lagrange multiplier (cost modes ``lagrangian`` and ``per_run``) or
            None.
        autoencoder: SAC-AE decoder + Adam state (None unless ``autoencoder``).
        update_step: int32[], number of updates done.
    """

    actor: Learner
    critic: Learner
    critic_target: Params
    cost_critic: Learner | None
    cost_critic_target: Params | None
    log_alpha: Learner
    lagrange: safety.LagrangeState | None
    autoencoder: AutoencoderState | None
    update_step: jax.Array

    @property
    def alpha(self) -> jax.Array:
        return jnp.exp(self.log_alpha.params)


class PixelLosses(NamedTuple):
    """The pure loss functions of :func:`make_pixel_sac` (exposed for tests).

    Attributes:
        critic: ``(critic_params, critic_target_params, actor_params, alpha, obs_views
            [M], next_views [K], action [B, A], reward [B], not_done [B], gamma, key) ->
            (loss, aux)``; ``key`` draws the next-action noise ``normal(key, [K, B, A])``.
        cost_critic: ``(cost_params, cost_target_params, critic_params,
            critic_target_params, actor_params, alpha, obs_views, next_views, action,
            cost [B], terminated [B], gamma, key) -> (loss, aux)``; same key use. Reads
            the online encoder through ``stop_gradient``.
        actor: ``(actor_params, critic_params, cost_critic_params, alpha, multiplier,
            pixels [B, H, W, C], robot [B, R] | None, key) -> (loss, ActorAux)``; ``key``
            draws ``normal(key, [B, A])``; the encoder is read through ``stop_gradient``.
        alpha: ``(log_alpha, log_prob [B]) -> loss``.
        autoencoder: ``(ae_params {"cnn", "projection", "decoder"}, pixels [B, H, W, C],
            key) -> (loss, aux)``; ``key`` draws the target noise.
    """

    critic: Callable[..., tuple[jax.Array, dict[str, jax.Array]]]
    cost_critic: Callable[..., tuple[jax.Array, dict[str, jax.Array]]]
    actor: Callable[..., tuple[jax.Array, ActorAux]]
    alpha: Callable[..., jax.Array]
    autoencoder: Callable[..., tuple[jax.Array, dict[str, jax.Array]]]


__all__ = ["AUGMENTATIONS", "PixelAgentState", "PixelLosses", "PixelSACConfig"]
