"""Pixel SAC agents as pure functions: plain pixel SAC, DrQ and SAC-AE (SPEC B, C.1-C.3).

``make_pixel_sac(config)`` closes over the static :class:`PixelSACConfig` and returns a
:class:`jaxsafe.algos.sac.Agent` (the same ``init``/``update``/``act``/``eval_act``
interface as state SAC, so the loop, evaluation, sweeps and checkpoints are unchanged).
The three thesis agents are configurations of it:

- ``sac`` on pixels: no augmentation, no autoencoder;
- ``drq`` (:func:`jaxsafe.algos.drq.make_drq`): random crops, K = 2 target views,
  M = 2 Q views;
- ``sac_ae`` (:func:`jaxsafe.algos.sac_ae.make_sac_ae`): a reconstruction step on the
  critic encoder after every update.

Observations are dicts ``{"pixels": uint8[..., H, W, C], "robot": float32[..., R]}``
(``C = 3k``, the channels-last frame stack of :mod:`jaxsafe.envs.pixels`; ``robot``
only read when ``robot_dim > 0``; other keys are ignored).

Parameters and who trains them (SPEC C.1, C.3, H.4):

- ``critic.params = {"encoder": {"cnn", "robot_encoder"}, "head": ...}``: the *shared*
  encoder (SharedCNN and RobotEncoder) lives with the reward critic and is trained
  **only** by the reward-critic loss (and the SAC-AE loss). The actor and the cost
  critic read it through ``stop_gradient`` (the thesis' claim in §4.3; jaxrl2's
  ``PixelMultiplexer(stop_gradient=True)``).
- Every network owns its projection head (``projection`` inside ``actor.params``,
  ``critic.params["head"]``, ``cost_critic.params``), trained by its own loss.
- ``critic_target = {"encoder": ..., "head": ...}``: the target encoder (the targets'
  own CNN and robot-encoder copy, polyak with ``encoder_tau``) and the target critic head
  (projection with ``encoder_tau``, Q heads with ``critic_tau``).
  ``cost_critic_target`` holds only the target cost head; it reads the *same* target
  encoder. In the original the two targets own one CNN copy each, but both copies start
  from the shared CNN and follow it with the same ``encoder_tau``, so they are identical
  at every step: one copy is exact and saves a target-CNN forward pass.

Deviations from the original code (SPEC H.4, H.5), deliberate:

- DrQ's cost critic: the original's augmented branch (``obs_aug``) calls the shared CNN
  with ``detach=False``, so the cost loss trains the CNN; here it never does.
- The original's RobotEncoder is trained by the actor, critic *and* cost-critic losses
  (three Adam optimisers); here it is part of the shared encoder (reward critic only).
  No switch reproduces this.
- DrQ + robot: the original's second target (y_aug) uses an augmented copy of the
  *current* obs (image and robot vector) instead of ``next_obs``. Off by default;
  ``reproduce_drq_robot_bug=True`` reproduces it (no effect without a robot vector or
  with K = 1).

One ``update`` is one gradient step in the order of SPEC C.2: (0) augment, (1) cost
critic, (2) reward critic, (3) actor + temperature (+ Lagrange multiplier) on the first
obs view and the *updated* encoder, (4) soft target updates, (5) SAC-AE step. The
frequencies work as in :mod:`jaxsafe.algos.sac` (a skipped step is computed and
discarded with ``jnp.where``). Computations shared between steps (the online and target
CNN on the next-state views, the CNN on the obs views before the critic step) appear
once per step in the jaxpr; XLA's common-subexpression elimination merges them.

Shapes use ``B`` batch, ``H``/``W``/``C`` image axes, ``R`` robot dims, ``D`` CNN
features, ``A`` action dims, ``K``/``M`` target/Q views, ``N`` safety candidates.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import optax
from flax import struct

from jaxsafe import networks as nets
from jaxsafe.algos import augment, drq, sac_ae, safety
from jaxsafe.algos.sac import (
    COST_CRITIC_METRICS,
    COST_CRITIC_MODES,
    PER_RUN,
    REWARD_CRITIC_METRICS,
    RUN_COST_MODES,
    ActorAux,
    Agent,
    Learner,
    SACHyperparams,
    _select,
    apply_actor_step,
    apply_critic_step,
    apply_gradients,
    apply_target_step,
    init_learner,
    make_adam,
    polyak_update,
    target_taus,
    training_reward,
)
from jaxsafe.algos.sac import default_hyperparams as sac_default_hyperparams
from jaxsafe.types import Metrics, Params, PRNGKey, Transition

AUGMENTATIONS = ("none", "crop")
PIXELS_KEY = "pixels"
ROBOT_KEY = "robot"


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
        cnn_conv: how the CNN convolves, one of ``networks.CNN_CONVS`` (``"auto"``: slices
            on the CPU, XLA's convolution elsewhere).
        cost_mode: one of ``RUN_COST_MODES`` (as :class:`jaxsafe.algos.sac.SACConfig`;
            ``per_run`` is state-agent only).
        entropy_in_cost_target: the cost target includes ``-alpha log pi`` (SPEC C.3).
        safety_eval_samples: candidates of the safety-evaluation selector.
        actor_update_freq: actor/alpha step every this many updates.
        target_update_freq: soft target update every this many updates.
        use_teacher_reward: train on the Preference Reward (``teacher_reward``,
            ``teacher_alpha``; :func:`jaxsafe.algos.safety.compose_reward`).
        lagrange_normalize: divide the ``lagrangian`` actor loss by ``1 + lambda``.
        augmentation: ``"none"`` or ``"crop"`` (DrQ's pad + random crop).
        image_pad: crop padding (``image_pad``, 4).
        target_augmentations: K, next-obs views averaged in the target (DrQ 2).
        q_augmentations: M, obs views in the critic loss (DrQ 2).
        autoencoder: add the SAC-AE decoder and reconstruction step.
        autoencoder_update_freq: SAC-AE step every this many updates (1).
        latent_penalty: weight of SAC-AE's latent L2 term (0: none, as in the thesis).
        reproduce_drq_robot_bug: SPEC H.5; target views k >= 1 use augmented copies of the
            current obs (image and robot) instead of next_obs (only with a robot vector).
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

    def __post_init__(self):
        for name in ("image_shape", "hidden_dims", "robot_hidden_dims"):
            object.__setattr__(self, name, tuple(int(v) for v in getattr(self, name)))
        if len(self.image_shape) != 3 or min(self.image_shape) < 1:
            raise ValueError(
                f"PixelSACConfig.image_shape must be (H, W, C), got {self.image_shape}"
            )
        if self.cost_mode == PER_RUN:
            raise ValueError(
                "the pixel agents do not support cost_mode 'per_run' (several cost modes in "
                f"one program, --sweep.cost); use one cost mode per program, one of "
                f"{RUN_COST_MODES}, or the state agent (jaxsafe.algos.sac)"
            )
        if self.cost_mode not in RUN_COST_MODES:
            raise ValueError(
                f"unknown cost_mode {self.cost_mode!r}; expected one of {RUN_COST_MODES}"
            )
        if self.network not in nets.PRESETS:
            raise ValueError(f"unknown network {self.network!r}; expected one of {nets.PRESETS}")
        if self.cnn_conv not in nets.CNN_CONVS:
            raise ValueError(
                f"unknown cnn_conv {self.cnn_conv!r}; expected one of {nets.CNN_CONVS}"
            )
        if self.cnn_dtype not in nets.CNN_DTYPES:
            raise ValueError(
                f"unknown cnn_dtype {self.cnn_dtype!r}; expected one of {nets.CNN_DTYPES}"
            )
        if self.augmentation not in AUGMENTATIONS:
            raise ValueError(
                f"unknown augmentation {self.augmentation!r}; expected one of {AUGMENTATIONS}"
            )
        for name in (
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
        ):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"PixelSACConfig.{name} must be an int >= 1, got {value!r}")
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
        nets.conv_output_hw(self.image_shape[:2], self.cnn_layers)  # raises if too small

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
    def use_robot(self) -> bool:
        return self.robot_dim > 0

    @property
    def target_entropy(self) -> float:
        return -float(self.action_dim)


@struct.dataclass
class PixelSACHyperparams(SACHyperparams):
    """:class:`jaxsafe.algos.sac.SACHyperparams` plus the SAC-AE learning rate (traced).

    Attributes:
        autoencoder_lr: Adam learning rate of the SAC-AE step (``sacae_autoencoder_lr``,
            1e-5); unused by pixel SAC and DrQ.
    """

    autoencoder_lr: jax.Array

    @classmethod
    def default(cls, **overrides: Any) -> PixelSACHyperparams:
        return default_hyperparams(**overrides)


# The state defaults of jaxsafe.algos.sac, with the thesis pixel runs' discount 0.85
# (SPEC C.5, H.16) and the SAC-AE lr 1e-5. Pixel Reach runs use lr 1e-4 (the default);
# Push / pixel Barrier runs 1e-5.
_PIXEL_OVERRIDES = {"gamma": 0.85, "autoencoder_lr": 1e-5}


def default_hyperparams(**overrides: Any) -> PixelSACHyperparams:
    """Pixel-agent hyperparameters as float32 arrays, with overrides.

    Raises:
        TypeError: for an unknown field name.
    """
    values = {**_PIXEL_OVERRIDES, **overrides}
    autoencoder_lr = values.pop("autoencoder_lr")
    base = sac_default_hyperparams(**values)
    fields = {f.name: getattr(base, f.name) for f in dataclasses.fields(base)}
    return PixelSACHyperparams(**fields, autoencoder_lr=jnp.asarray(autoencoder_lr, jnp.float32))


@struct.dataclass
class AutoencoderState:
    """The SAC-AE decoder and the autoencoder's own Adam state.

    Attributes:
        decoder: decoder parameters.
        opt_state: Adam state over ``{"cnn", "projection", "decoder"}`` (the shared CNN,
            the critic head's projection and the decoder), separate from the critic's.
    """

    decoder: Params
    opt_state: optax.OptState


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
        lagrange: the Lagrange multiplier (``cost_mode == "lagrangian"``) or None.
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


class PixelViews(NamedTuple):
    """V views of a batch of pixel observations.

    Attributes:
        pixels: [V, B, H, W, C] (uint8, possibly augmented).
        robot: float32[V, B, R], or None without a robot vector.
    """

    pixels: jax.Array
    robot: jax.Array | None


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


def pixel_observation(obs: Mapping[str, jax.Array]) -> dict[str, jax.Array]:
    """The pixel agents' input: ``obs["pixels"]`` and, if present, ``obs["robot"]``.

    Used as the loop's ``observation_fn`` (what the replay buffer stores). The robot
    vector is kept even for agents that ignore it (80 bytes per transition).
    """
    if PIXELS_KEY not in obs:
        raise ValueError(
            f"pixel agents need obs[{PIXELS_KEY!r}] (wrap the env with "
            f"jaxsafe.envs.pixels.PixelObsWrapper); got keys {sorted(obs)}"
        )
    return {k: obs[k] for k in (PIXELS_KEY, ROBOT_KEY) if k in obs}


def _soft(tau: jax.Array, online: Params, target: Params) -> Params:
    return jax.tree.map(lambda n, o: (tau * n + (1.0 - tau) * o).astype(o.dtype), online, target)


def _obs_robot(config: PixelSACConfig, obs: Mapping[str, jax.Array]) -> jax.Array | None:
    if not config.use_robot:
        return None
    if ROBOT_KEY not in obs:
        raise ValueError(
            f"PixelSACConfig.robot_dim={config.robot_dim} but the observation has no "
            f"{ROBOT_KEY!r} entry (keys {sorted(obs)})"
        )
    robot = obs[ROBOT_KEY].astype(jnp.float32)
    if robot.shape[-1] != config.robot_dim:
        raise ValueError(
            f"obs[{ROBOT_KEY!r}] has {robot.shape[-1]} dims, config {config.robot_dim}"
        )
    return robot


def _obs_pixels(config: PixelSACConfig, obs: Mapping[str, jax.Array]) -> jax.Array:
    if not isinstance(obs, Mapping) or PIXELS_KEY not in obs:
        raise ValueError(f"pixel agents take obs dicts with a {PIXELS_KEY!r} entry")
    pixels = obs[PIXELS_KEY]
    if tuple(pixels.shape[-3:]) != config.image_shape:
        raise ValueError(
            f"obs[{PIXELS_KEY!r}] has trailing shape {tuple(pixels.shape[-3:])}, "
            f"config image_shape {config.image_shape}"
        )
    return pixels


def make_views(
    config: PixelSACConfig, batch: Transition, key: PRNGKey
) -> tuple[PixelViews, PixelViews]:
    """The M obs views and K next-obs views of a stored (un-augmented) batch.

    ``augmentation="crop"``: ``key_obs, key_next, key_bug = jax.random.split(key, 3)``;
    obs views ``random_crop_views(key_obs, obs, M, pad)``, next views
    ``random_crop_views(key_next, next_obs, K, pad)`` (independent crops). With
    ``reproduce_drq_robot_bug`` and a robot vector, next view 0 is
    ``random_crop_views(key_next, next_obs, 1, pad)`` and views 1..K-1 are
    ``random_crop_views(key_bug, obs, K - 1, pad)`` with the *obs* robot vector (SPEC
    H.5). ``augmentation="none"``: one view each, the batch itself. Robot vectors are
    never augmented.

    Returns:
        ``(obs_views [M, B, ...], next_views [K, B, ...])``, pixels uint8.
    """
    pixels, next_pixels = _obs_pixels(config, batch.obs), _obs_pixels(config, batch.next_obs)
    robot, next_robot = _obs_robot(config, batch.obs), _obs_robot(config, batch.next_obs)
    num_q_views, num_target_views = config.q_augmentations, config.target_augmentations
    pad = config.image_pad
    buggy = (
        config.augmentation == "crop"
        and config.reproduce_drq_robot_bug
        and config.use_robot
        and num_target_views > 1
    )
    if config.augmentation == "crop":
        key_obs, key_next, key_bug = jax.random.split(key, 3)
        obs_pixels = augment.random_crop_views(key_obs, pixels, num_q_views, pad)
        if buggy:  # SPEC H.5: views k >= 1 are augmented copies of the current obs.
            first = augment.random_crop_views(key_next, next_pixels, 1, pad)
            rest = augment.random_crop_views(key_bug, pixels, num_target_views - 1, pad)
            next_views_pixels = jnp.concatenate([first, rest], axis=0)
        else:
            next_views_pixels = augment.random_crop_views(
                key_next, next_pixels, num_target_views, pad
            )
    else:
        obs_pixels, next_views_pixels = pixels[None], next_pixels[None]
    obs_robot = next_views_robot = None
    if config.use_robot:
        obs_robot = jnp.broadcast_to(robot, (num_q_views,) + robot.shape)
        if buggy:
            rest = jnp.broadcast_to(robot, (num_target_views - 1,) + robot.shape)
            next_views_robot = jnp.concatenate([next_robot[None], rest], axis=0)
        else:
            next_views_robot = jnp.broadcast_to(next_robot, (num_target_views,) + robot.shape)
    return PixelViews(obs_pixels, obs_robot), PixelViews(next_views_pixels, next_views_robot)


def make_pixel_sac(config: PixelSACConfig) -> Agent:
    """Builds the pure pixel-agent functions for a static config.

    Args:
        config: the :class:`PixelSACConfig`.

    Returns:
        A :class:`jaxsafe.algos.sac.Agent` whose ``networks`` are
        :class:`jaxsafe.networks.PixelSACNetworks` and ``losses`` :class:`PixelLosses`.
    """
    networks = nets.make_pixel_sac_networks(
        config.image_shape,
        config.robot_dim,
        config.action_dim,
        preset=config.network,
        feature_dim=config.feature_dim,
        hidden_dims=config.hidden_dims,
        robot_hidden_dims=config.robot_hidden_dims,
        cnn_layers=config.cnn_layers,
        cnn_filters=config.cnn_filters,
        cnn_dtype=config.cnn_dtype,
        cnn_conv=config.cnn_conv,
    )
    encode = networks.encoder.apply
    actor_apply = networks.actor.apply
    critic_apply = networks.critic.apply
    use_cost_critic = config.use_cost_critic
    target_entropy = config.target_entropy

    actor_tx = make_adam(0.9)
    critic_tx = make_adam(0.9)
    cost_critic_tx = make_adam(0.9)
    alpha_tx = make_adam(0.5)
    autoencoder_tx = make_adam(0.9)

    def encode_views(encoder_params: Params, views: PixelViews):
        return encode(encoder_params, views.pixels, views.robot)

    def next_actions(encoder_params, actor_params, next_views: PixelViews, key):
        """a'_k ~ pi(.|s'_k) for every view, with the online encoder detached."""
        features, robot_features = jax.lax.stop_gradient(encode_views(encoder_params, next_views))
        mu, log_std = actor_apply(actor_params, features, robot_features)
        return nets.sample_tanh_gaussian(mu, log_std, key)

    def views_action(action: jax.Array, views: PixelViews) -> jax.Array:
        return jnp.broadcast_to(action, views.pixels.shape[:1] + action.shape)

    # Loss functions (pure; exposed as Agent.losses).

    def critic_loss(
        critic_params,
        critic_target_params,
        actor_params,
        alpha,
        obs_views,
        next_views,
        action,
        reward,
        not_done,
        gamma,
        key,
    ):
        """DrQ / SAC critic loss: ``sum_m twin_MSE(Q(o_m, a), mean_k y_k)`` (SPEC C.2)."""
        next_action, next_log_prob = next_actions(
            critic_params["encoder"], actor_params, next_views, key
        )
        target_features = encode_views(critic_target_params["encoder"], next_views)
        next_q = critic_apply(critic_target_params["head"], *target_features, next_action)
        target = drq.drq_target(reward, not_done, next_q, next_log_prob, alpha=alpha, gamma=gamma)
        features = encode_views(critic_params["encoder"], obs_views)
        q = critic_apply(critic_params["head"], *features, views_action(action, obs_views))
        return drq.multi_view_twin_mse(q, target), {"q": q, "target": target}

    def cost_critic_loss(
        cost_params,
        cost_target_params,
        critic_params,
        critic_target_params,
        actor_params,
        alpha,
        obs_views,
        next_views,
        action,
        cost,
        terminated,
        gamma,
        key,
    ):
        """Cost-critic loss, target eq. 4.4 averaged over K views (SPEC C.3)."""
        next_action, next_log_prob = next_actions(
            critic_params["encoder"], actor_params, next_views, key
        )
        target_features = encode_views(critic_target_params["encoder"], next_views)
        next_cost_q = critic_apply(cost_target_params, *target_features, next_action)
        target = drq.drq_cost_target(
            cost,
            terminated,
            next_cost_q,
            next_log_prob,
            alpha=alpha,
            gamma=gamma,
            entropy_in_cost_target=config.entropy_in_cost_target,
        )
        # The shared encoder is the reward critic's: read, never trained here (SPEC H.4).
        features = jax.lax.stop_gradient(encode_views(critic_params["encoder"], obs_views))
        cost_q = critic_apply(cost_params, *features, views_action(action, obs_views))
        return drq.multi_view_twin_mse(cost_q, target), {"q": cost_q, "target": target}

    def actor_loss(
        actor_params, critic_params, cost_critic_params, alpha, multiplier, pixels, robot, key
    ):
        """``mean(a log pi - min Q (+ max QC | + lambda max QC))`` on detached features."""
        features, robot_features = jax.lax.stop_gradient(
            encode(critic_params["encoder"], pixels, robot)
        )
        mu, log_std = actor_apply(actor_params, features, robot_features)
        action, log_prob = nets.sample_tanh_gaussian(mu, log_std, key)
        q_pi = jnp.min(critic_apply(critic_params["head"], features, robot_features, action), 0)
        per_sample = alpha * log_prob - q_pi
        if use_cost_critic:
            cost_q_pi = jnp.max(
                critic_apply(cost_critic_params, features, robot_features, action), axis=0
            )
        else:
            cost_q_pi = jnp.zeros_like(q_pi)
        if config.cost_mode == "safety_training":
            per_sample = per_sample + cost_q_pi
        elif config.cost_mode == "lagrangian":
            per_sample = per_sample + multiplier * cost_q_pi
            if config.lagrange_normalize:
                per_sample = per_sample / (1.0 + multiplier)
        aux = ActorAux(log_prob=log_prob, q_pi=q_pi, cost_q_pi=cost_q_pi)
        return jnp.mean(per_sample), jax.tree.map(jax.lax.stop_gradient, aux)

    def alpha_loss(log_alpha, log_prob):
        """``mean(alpha (-log pi - target_entropy).detach())`` (SPEC C.2)."""
        entropy_gap = jax.lax.stop_gradient(-log_prob - target_entropy)
        return jnp.mean(jnp.exp(log_alpha) * entropy_gap)

    def autoencoder_loss(ae_params, pixels, key):
        """SAC-AE: ``MSE(decoder(projection(cnn(obs))), reconstruction_target(obs))``."""
        latent = networks.critic_latent(
            ae_params["projection"], networks.cnn(ae_params["cnn"], pixels)
        )
        decoded = networks.decoder.apply(ae_params["decoder"], latent)
        target = sac_ae.reconstruction_target(pixels, key)
        reconstruction = sac_ae.reconstruction_loss(decoded, target)
        loss = reconstruction
        if config.latent_penalty > 0:
            loss = loss + config.latent_penalty * sac_ae.latent_l2(latent)
        return loss, {"reconstruction": reconstruction}

    losses = PixelLosses(
        critic=critic_loss,
        cost_critic=cost_critic_loss,
        actor=actor_loss,
        alpha=alpha_loss,
        autoencoder=autoencoder_loss,
    )

    # Agent functions.

    def autoencoder_params(critic_params: Params, decoder_params: Params) -> Params:
        return {
            "cnn": critic_params["encoder"]["cnn"],
            "projection": critic_params["head"]["params"]["projection"],
            "decoder": decoder_params,
        }

    def init(key: PRNGKey, hparams: PixelSACHyperparams) -> PixelAgentState:
        """Fresh agent state; the targets start equal to their online networks.

        Args:
            key: PRNG key, split into encoder, actor, critic, cost-critic and decoder init
                keys (all five in every configuration).
            hparams: learning rates, init temperature, init multiplier.
        """
        key_encoder, key_actor, key_critic, key_cost, key_decoder = jax.random.split(key, 5)
        critic_params = {
            "encoder": networks.encoder.init(key_encoder),
            "head": networks.critic.init(key_critic),
        }
        if use_cost_critic:
            cost_params = networks.critic.init(key_cost)
            cost_critic = init_learner(cost_critic_tx, cost_params, hparams.critic_lr)
            cost_critic_target = jax.tree.map(jnp.copy, cost_params)
        else:
            cost_critic, cost_critic_target = None, None
        autoencoder = None
        if config.autoencoder:
            decoder = networks.decoder.init(key_decoder)
            learner = init_learner(
                autoencoder_tx, autoencoder_params(critic_params, decoder), hparams.autoencoder_lr
            )
            autoencoder = AutoencoderState(decoder=decoder, opt_state=learner.opt_state)
        log_alpha = jnp.log(jnp.asarray(hparams.init_temperature, jnp.float32))
        return PixelAgentState(
            actor=init_learner(actor_tx, networks.actor.init(key_actor), hparams.actor_lr),
            critic=init_learner(critic_tx, critic_params, hparams.critic_lr),
            critic_target=jax.tree.map(jnp.copy, critic_params),
            cost_critic=cost_critic,
            cost_critic_target=cost_critic_target,
            log_alpha=init_learner(alpha_tx, log_alpha, hparams.alpha_lr),
            lagrange=(
                safety.init_lagrange(hparams.init_lagrange)
                if config.cost_mode == "lagrangian"
                else None
            ),
            autoencoder=autoencoder,
            update_step=jnp.zeros((), jnp.int32),
        )

    def update(
        state: PixelAgentState, batch: Transition, hparams: PixelSACHyperparams, key: PRNGKey
    ) -> tuple[PixelAgentState, Metrics]:
        """One gradient step (augment, cost critic, critic, actor + alpha, targets, AE).

        Args:
            state: the agent state.
            batch: a :class:`Transition` with leaves ``[B, ...]``; ``obs`` / ``next_obs``
                are dicts with ``pixels`` uint8[B, H, W, C] (and ``robot`` float32[B, R]),
                as stored (un-augmented).
            hparams: the run's :class:`PixelSACHyperparams`.
            key: PRNG key, split as ``key_augment, key_cost_critic, key_critic,
                key_actor, key_autoencoder``.

        Returns:
            ``(new_state, metrics)``: float32 scalars ``loss/*`` and ``train/*``.
        """
        key_augment, key_cost_critic, key_critic, key_actor, key_ae = jax.random.split(key, 5)
        obs_views, next_views = make_views(config, batch, key_augment)
        alpha = jax.lax.stop_gradient(state.alpha)
        not_done = 1.0 - batch.terminated.astype(jnp.float32)
        action = batch.action.astype(jnp.float32)
        metrics: dict[str, jax.Array] = {}

        # 1. Cost critic (reads the pre-update encoder, like the reward critic).
        cost_critic = state.cost_critic
        if use_cost_critic:
            cost_critic = apply_critic_step(
                cost_critic_tx,
                cost_critic,
                cost_critic_loss,
                (
                    state.cost_critic_target,
                    state.critic.params,
                    state.critic_target,
                    state.actor.params,
                    alpha,
                    obs_views,
                    next_views,
                    action,
                    batch.cost.astype(jnp.float32),
                    batch.terminated,
                    hparams.gamma,
                    key_cost_critic,
                ),
                hparams.critic_lr,
                metric_names=COST_CRITIC_METRICS,
                metrics=metrics,
            )
            metrics["train/cost_mean"] = jnp.mean(batch.cost.astype(jnp.float32))

        # 2. Reward critic (trains the shared encoder).
        reward = training_reward(config, batch, hparams)
        critic = apply_critic_step(
            critic_tx,
            state.critic,
            critic_loss,
            (
                state.critic_target,
                state.actor.params,
                alpha,
                obs_views,
                next_views,
                action,
                reward,
                not_done,
                hparams.gamma,
                key_critic,
            ),
            hparams.critic_lr,
            metric_names=REWARD_CRITIC_METRICS,
            metrics=metrics,
        )
        metrics["train/reward_mean"] = jnp.mean(reward)

        # 3. Actor, temperature (and Lagrange multiplier) on the first obs view.
        multiplier = (
            state.lagrange.multiplier if state.lagrange is not None else jnp.zeros((), jnp.float32)
        )
        (loss, actor_aux), grads = jax.value_and_grad(actor_loss, has_aux=True)(
            state.actor.params,
            critic.params,
            cost_critic.params if cost_critic is not None else None,
            alpha,
            jax.lax.stop_gradient(multiplier),
            obs_views.pixels[0],
            None if obs_views.robot is None else obs_views.robot[0],
            key_actor,
        )
        actor, log_alpha, lagrange = apply_actor_step(
            config,
            state,
            actor_tx=actor_tx,
            alpha_tx=alpha_tx,
            alpha_loss=alpha_loss,
            grads=grads,
            loss=loss,
            actor_aux=actor_aux,
            alpha=alpha,
            hparams=hparams,
            use_cost_critic=use_cost_critic,
            metrics=metrics,
        )
        # 4. Soft target updates: encoder and projections encoder_tau, Q heads critic_tau.
        critic_target = {
            "encoder": _soft(
                hparams.encoder_tau, critic.params["encoder"], state.critic_target["encoder"]
            ),
            "head": polyak_update(
                critic.params["head"], state.critic_target["head"], **target_taus(hparams)
            ),
        }
        critic_target, cost_critic_target = apply_target_step(
            config, state, critic_target, cost_critic, hparams, use_cost_critic
        )

        # 5. SAC-AE: the critic encoder + decoder, own Adam, un-augmented obs.
        autoencoder = state.autoencoder
        if config.autoencoder:
            learner = Learner(
                params=autoencoder_params(critic.params, autoencoder.decoder),
                opt_state=autoencoder.opt_state,
            )
            (loss, ae_aux), grads = jax.value_and_grad(autoencoder_loss, has_aux=True)(
                learner.params, _obs_pixels(config, batch.obs), key_ae
            )
            learner = apply_gradients(autoencoder_tx, learner, grads, hparams.autoencoder_lr)
            new_params = learner.params
            head = critic.params["head"]
            head = {**head, "params": {**head["params"], "projection": new_params["projection"]}}
            encoder = {**critic.params["encoder"], "cnn": new_params["cnn"]}
            ae_critic = critic.replace(params={"encoder": encoder, "head": head})
            ae_state = AutoencoderState(decoder=new_params["decoder"], opt_state=learner.opt_state)
            if config.autoencoder_update_freq > 1:
                do_ae = state.update_step % config.autoencoder_update_freq == 0
                ae_critic, ae_state = _select(do_ae, (ae_critic, ae_state), (critic, autoencoder))
            critic, autoencoder = ae_critic, ae_state
            metrics["loss/autoencoder"] = loss
            metrics["train/reconstruction_mse"] = ae_aux["reconstruction"]

        new_state = PixelAgentState(
            actor=actor,
            critic=critic,
            critic_target=critic_target,
            cost_critic=cost_critic,
            cost_critic_target=cost_critic_target,
            log_alpha=log_alpha,
            lagrange=lagrange,
            autoencoder=autoencoder,
            update_step=state.update_step + 1,
        )
        return new_state, {k: jnp.asarray(v, jnp.float32) for k, v in metrics.items()}

    def features(state: PixelAgentState, obs: Mapping[str, jax.Array]):
        return encode(
            state.critic.params["encoder"], _obs_pixels(config, obs), _obs_robot(config, obs)
        )

    def act(
        state: PixelAgentState,
        obs: Mapping[str, jax.Array],
        key: PRNGKey,
        deterministic: bool = False,
    ) -> jax.Array:
        """Exploration / deterministic action from un-augmented pixels.

        Args:
            state: the agent state.
            obs: ``{"pixels": uint8[..., H, W, C], "robot": float32[..., R]}``.
            key: PRNG key (unused when deterministic).
            deterministic: static; ``tanh(mu)`` if True, else a tanh-Gaussian sample.

        Returns:
            float32[..., A].
        """
        mu, log_std = actor_apply(state.actor.params, *features(state, obs))
        if deterministic:
            return jnp.tanh(mu)
        action, _ = nets.sample_tanh_gaussian(mu, log_std, key)
        return action

    def _select_one(state, image_features, robot_features, key, threshold):
        n = config.safety_eval_samples
        image_features = jnp.broadcast_to(image_features, (n,) + image_features.shape)
        if robot_features is not None:
            robot_features = jnp.broadcast_to(robot_features, (n,) + robot_features.shape)
        mu, log_std = actor_apply(state.actor.params, image_features, robot_features)
        actions, _ = nets.sample_tanh_gaussian(mu, log_std, key)
        q = jnp.min(
            critic_apply(state.critic.params["head"], image_features, robot_features, actions), 0
        )
        cost_q = jnp.max(
            critic_apply(state.cost_critic.params, image_features, robot_features, actions), 0
        )
        return safety.select_low_cost_action(actions, q, cost_q, threshold)

    def eval_act(
        state: PixelAgentState,
        obs: Mapping[str, jax.Array],
        key: PRNGKey,
        hparams: PixelSACHyperparams,
    ) -> jax.Array:
        """Evaluation action: ``tanh(mu)``, or the safety-evaluation selector (SPEC C.3).

        The encoder runs once per observation; its features are shared by the N
        candidates. Shapes: ``obs [...] -> float32[..., A]``.
        """
        if config.cost_mode != "safety_evaluation":
            return act(state, obs, key, True)
        image_features, robot_features = features(state, obs)
        lead = image_features.shape[:-1]
        flat_image = image_features.reshape((-1, image_features.shape[-1]))
        flat_robot = (
            None
            if robot_features is None
            else robot_features.reshape((-1, robot_features.shape[-1]))
        )
        keys = jax.random.split(key, flat_image.shape[0])
        actions = jax.vmap(_select_one, in_axes=(None, 0, 0, 0, None))(
            state, flat_image, flat_robot, keys, hparams.safety_threshold
        )
        return actions.reshape(lead + (config.action_dim,))

    return Agent(
        init=init,
        update=update,
        act=act,
        eval_act=eval_act,
        networks=networks,
        losses=losses,
        config=config,
    )


__all__ = [
    "AUGMENTATIONS",
    "AutoencoderState",
    "PixelAgentState",
    "PixelLosses",
    "PixelSACConfig",
    "PixelSACHyperparams",
    "PixelViews",
    "default_hyperparams",
    "make_pixel_sac",
    "make_views",
    "pixel_observation",
]
