"""The static config and the state pytree of state SAC (:mod:`jaxsafe.algos.sac`).

:class:`SACConfig` (hashable, closed over by :func:`jaxsafe.algos.sac.make_sac`),
:class:`AgentState` (what one state agent carries) and :class:`SACLosses` (its pure loss
functions, exposed for tests).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp
from flax import struct

from jaxsafe import networks as nets
from jaxsafe import normalization
from jaxsafe.algos import distributional, safety
from jaxsafe.algos.common import ActorAux, Learner, check_cost_mode, check_positive_ints
from jaxsafe.algos.hyperparams import COST_CRITIC_MODES, LAGRANGE_MODES
from jaxsafe.types import Params


@dataclass(frozen=True)
class SACConfig:
    """Static (hashable) SAC configuration: shapes and graph structure.

    Attributes:
        obs_dim: ``O``, flat state-observation size (``flatten_obs``: 16/31/37).
        action_dim: ``A`` (4 for Fetch).
        network: network preset, ``"thesis"`` (SPEC C.1) or ``"modern"``.
        feature_dim: projection width ``F`` (``encoder_feature_dim``; thesis state
            runs: 1024).
        hidden_dims: trunk widths (thesis state runs: (1024, 512, 256)).
        cost_mode: one of ``COST_MODES`` (``per_run``: see the module docstring).
        entropy_in_cost_target: the cost target includes ``-alpha log pi`` (the
            original does, SPEC C.3).
        safety_eval_samples: ``n`` candidates of the safety-evaluation selector
            (``cost_samples``, default 10).
        actor_update_freq: actor/alpha step every this many updates.
        target_update_freq: soft target update every this many updates.
        use_teacher_reward: train on the Preference Reward of the transitions'
            ``teacher_reward`` and ``teacher_alpha`` (see
            :func:`jaxsafe.algos.safety.compose_reward`).
        lagrange_normalize: divide the ``lagrangian`` actor loss by ``1 + lambda``
            (not with ``per_run``, whose ``safety_training`` runs need the
            unnormalised weight-1 loss of SPEC C.3).
        layer_norm: LayerNorm between each hidden Linear and its ReLU in actor and
            critics, projection included (SPEC C.1; False: plain MLPs).
        obs_norm: normalise the flat observation with running statistics
            (:mod:`jaxsafe.normalization`) kept in ``AgentState.obs_norm``; the loop
            updates them from the collected observations (``Agent.observe``), and
            ``update``, ``act`` and ``eval_act`` read them.
        obs_norm_clip: bound of a normalised value, in standard deviations.
        obs_norm_eps: smallest standard deviation the normaliser divides by.
        num_atoms: 0 for the scalar reward critic, else ``N >= 2``: a categorical (C51)
            reward critic on ``N`` atoms in ``[v_min, v_max]``
            (:mod:`jaxsafe.algos.distributional`). The cost critic stays scalar.
        v_min: lowest atom of the support (``num_atoms > 0``).
        v_max: highest atom of the support (``num_atoms > 0``).
        target_entropy: the temperature's entropy target; None: ``-action_dim`` (SPEC
            C.2). The field holds the resolved value after construction.
        flat_optimizer: every Adam on one flat parameter vector
            (:func:`jaxsafe.algos.common.make_adam`).
    """

    obs_dim: int
    action_dim: int
    network: str = "thesis"
    feature_dim: int = 1024
    hidden_dims: tuple[int, ...] = (1024, 512, 256)
    cost_mode: str = "none"
    entropy_in_cost_target: bool = True
    safety_eval_samples: int = 10
    actor_update_freq: int = 1
    target_update_freq: int = 1
    use_teacher_reward: bool = False
    lagrange_normalize: bool = False
    layer_norm: bool = True
    obs_norm: bool = False
    obs_norm_clip: float = normalization.DEFAULT_CLIP
    obs_norm_eps: float = normalization.DEFAULT_EPS
    num_atoms: int = 0
    v_min: float = -50.0
    v_max: float = 50.0
    target_entropy: float | None = None
    flat_optimizer: bool = False

    def __post_init__(self):
        object.__setattr__(self, "hidden_dims", tuple(int(h) for h in self.hidden_dims))
        if self.target_entropy is None:  # -|A| (SPEC C.2)
            object.__setattr__(self, "target_entropy", -float(self.action_dim))
        check_target_entropy(self.target_entropy)
        check_cost_mode(self)
        if self.network not in nets.PRESETS:
            raise ValueError(f"unknown network {self.network!r}; expected one of {nets.PRESETS}")
        check_positive_ints(
            self,
            "obs_dim",
            "action_dim",
            "feature_dim",
            "safety_eval_samples",
            "actor_update_freq",
            "target_update_freq",
        )
        if not self.hidden_dims or any(h < 1 for h in self.hidden_dims):
            raise ValueError(
                f"SACConfig.hidden_dims must be non-empty positive ints, got {self.hidden_dims}"
            )
        for name in ("layer_norm", "obs_norm", "flat_optimizer"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(
                    f"SACConfig.{name} must be True or False, got {getattr(self, name)!r}"
                )
        normalization.check_options(self.obs_norm_clip, self.obs_norm_eps)
        distributional.check_support(self.num_atoms, self.v_min, self.v_max)

    @property
    def use_cost_critic(self) -> bool:
        """Whether this cost mode trains a cost critic."""
        return self.cost_mode in COST_CRITIC_MODES

    @property
    def use_lagrange(self) -> bool:
        """Whether the agent state carries a Lagrange multiplier."""
        return self.cost_mode in LAGRANGE_MODES



def check_target_entropy(value: float | None) -> None:
    """None (the default -|A|) or a finite number. Raises ValueError naming the value."""
    if value is not None and not math.isfinite(value):
        raise ValueError(f"target_entropy must be a finite number, got {value}")


@struct.dataclass
class AgentState:
    """All SAC state of one run.

    Attributes:
        actor: actor parameters + Adam state.
        critic: twin reward critic + Adam state.
        critic_target: target parameters of the reward critic.
        cost_critic: twin cost critic + Adam state (None without a cost critic).
        cost_critic_target: its target parameters (None without a cost critic).
        log_alpha: ``log alpha`` (float32[]) + Adam state.
        lagrange: the Lagrange multiplier (None unless the cost mode is ``lagrangian``
            or ``per_run``).
        update_step: int32[], number of updates done.
        obs_norm: the running observation statistics (``SACConfig.obs_norm``), else
            None.
    """

    actor: Learner
    critic: Learner
    critic_target: Params
    cost_critic: Learner | None
    cost_critic_target: Params | None
    log_alpha: Learner
    lagrange: safety.LagrangeState | None
    update_step: jax.Array
    obs_norm: normalization.RunningStats | None = None

    @property
    def alpha(self) -> jax.Array:
        """float32[], the temperature ``exp(log_alpha)``."""
        return jnp.exp(self.log_alpha.params)


class SACLosses(NamedTuple):
    """The pure loss functions of :func:`make_sac` (exposed for tests/diagnostics).

    Attributes:
        critic: ``(critic_params, critic_target_params, actor_params, alpha,
            batch, reward [B], gamma, key) -> (loss, aux)``; ``key`` draws the
            next-action noise ``normal(key, [B, A])``.
        cost_critic: ``(cost_params, cost_target_params, actor_params, alpha,
            batch, gamma, key) -> (loss, aux)``; same key use.
        actor: ``(actor_params, critic_params, cost_critic_params, alpha,
            multiplier, obs [B, O], key) -> (loss, ActorAux)``; ``key`` draws
            ``normal(key, [B, A])``.
        alpha: ``(log_alpha, log_prob [B]) -> loss``.
    """

    critic: Callable[..., tuple[jax.Array, dict[str, jax.Array]]]
    cost_critic: Callable[..., tuple[jax.Array, dict[str, jax.Array]]]
    actor: Callable[..., tuple[jax.Array, ActorAux]]
    alpha: Callable[..., jax.Array]


__all__ = ["AgentState", "SACConfig", "SACLosses"]
