"""DrQ (SPEC C.2 "DrQ"): averaged targets over K augmentations, a loss over M views.

DrQ is the pixel SAC agent of :mod:`jaxsafe.algos.pixel_sac` with ``augmentation="crop"``
(replicate padding ``image_pad = 4`` + a random 84 x 84 crop per image,
:mod:`jaxsafe.algos.augment`), ``target_augmentations = K = 2`` and
``q_augmentations = M = 2``:

- each sampled transition gives M augmented copies of ``obs`` and K of ``next_obs``,
  all with independent crops (obs and next_obs with different keys);
- the target is the mean of the K per-view targets (:func:`drq_target`); each view draws
  its own next action ``a'_k ~ pi(.|s'_k)``;
- the critic loss sums the twin MSEs of all M views against that one target
  (:func:`multi_view_twin_mse`): ``MSE(Q1(o), y) + MSE(Q2(o), y) + MSE(Q1(o_aug), y) +
  MSE(Q2(o_aug), y)`` for M = 2;
- the actor and the temperature use the first augmented ``obs`` view;
- the cost critic uses the same K/M structure (its target: :func:`drq_cost_target`).

Differences to the original (SPEC H.4, H.5), both documented in
:mod:`jaxsafe.algos.pixel_sac`: the cost critic's augmented branch reads the shared CNN
through ``stop_gradient`` (the original trains the CNN with it), and the second target
uses ``next_obs`` (``reproduce_drq_robot_bug=True`` restores the original's use of the
current obs when a robot vector is used).

The views of a batch (:func:`make_views`) and the targets and losses over them are here;
:func:`jaxsafe.algos.pixel_sac.make_pixel_sac` uses them for every pixel agent (plain pixel
SAC and SAC-AE have one un-augmented view, K = M = 1) and
:func:`jaxsafe.algos.pixel_sac.make_drq` builds DrQ.

Shapes: ``K`` target views, ``M`` Q views, ``B`` batch.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxsafe.algos import augment, safety
from jaxsafe.algos.common import obs_pixels, obs_robot
from jaxsafe.types import PRNGKey, Transition


def drq_target(
    reward: jax.Array,
    not_done: jax.Array,
    next_q: jax.Array,
    next_log_prob: jax.Array,
    *,
    alpha: jax.Array,
    gamma: jax.Array,
) -> jax.Array:
    """Reward-critic target averaged over K next-state views (no gradient).

    ``y = 1/K sum_k [r + gamma (1 - d) (min(Q1', Q2')(s'_k, a'_k) - alpha log pi(a'_k|s'_k))]``.
    K = 1 is the plain SAC target of :mod:`jaxsafe.algos.sac`.

    Args:
        reward: float32[B].
        not_done: float32[B], ``1 - terminated``.
        next_q: float32[2, K, B], target heads at ``(s'_k, a'_k)``.
        next_log_prob: float32[K, B].
        alpha: float32[], temperature.
        gamma: float32[], discount.

    Returns:
        float32[B].
    """
    per_view = reward + gamma * not_done * (jnp.min(next_q, axis=0) - alpha * next_log_prob)
    return jax.lax.stop_gradient(jnp.mean(per_view, axis=0))


def drq_cost_target(
    cost: jax.Array,
    terminated: jax.Array,
    next_cost_q: jax.Array,
    next_log_prob: jax.Array,
    *,
    alpha: jax.Array,
    gamma: jax.Array,
    entropy_in_cost_target: bool = True,
) -> jax.Array:
    """Cost-critic target (eq. 4.4, max over the heads) averaged over K views.

    The mean over k of :func:`jaxsafe.algos.safety.cost_critic_target` per view.

    Args:
        cost: float32[B].
        terminated: bool[B].
        next_cost_q: float32[2, K, B], target cost heads at ``(s'_k, a'_k)``.
        next_log_prob: float32[K, B].
        alpha, gamma: float32[].
        entropy_in_cost_target: static; include ``-alpha log pi``.

    Returns:
        float32[B].
    """
    per_view = safety.cost_critic_target(
        cost,
        terminated,
        next_cost_q,
        next_log_prob,
        alpha=alpha,
        gamma=gamma,
        entropy_in_cost_target=entropy_in_cost_target,
    )
    return jnp.mean(per_view, axis=0)


def multi_view_twin_mse(q: jax.Array, target: jax.Array) -> jax.Array:
    """``sum_m [MSE(Q1(o_m), y) + MSE(Q2(o_m), y)]``: the DrQ critic loss over M views.

    Shapes: ``[2, M, B], [B] -> []``.
    """
    return jnp.sum(jnp.mean(jnp.square(q - target), axis=-1))


class PixelViews(NamedTuple):
    """V views of a batch of pixel observations.

    Attributes:
        pixels: [V, B, H, W, C] (uint8, possibly augmented).
        robot: float32[V, B, R], or None without a robot vector.
    """

    pixels: jax.Array
    robot: jax.Array | None


def make_views(config, batch: Transition, key: PRNGKey) -> tuple[PixelViews, PixelViews]:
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
    pixels, next_pixels = obs_pixels(config, batch.obs), obs_pixels(config, batch.next_obs)
    robot, next_robot = obs_robot(config, batch.obs), obs_robot(config, batch.next_obs)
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
        q_view_pixels = augment.random_crop_views(key_obs, pixels, num_q_views, pad)
        if buggy:  # SPEC H.5: views k >= 1 are augmented copies of the current obs.
            first = augment.random_crop_views(key_next, next_pixels, 1, pad)
            rest = augment.random_crop_views(key_bug, pixels, num_target_views - 1, pad)
            next_views_pixels = jnp.concatenate([first, rest], axis=0)
        else:
            next_views_pixels = augment.random_crop_views(
                key_next, next_pixels, num_target_views, pad
            )
    else:
        q_view_pixels, next_views_pixels = pixels[None], next_pixels[None]
    q_view_robot = next_views_robot = None
    if config.use_robot:
        q_view_robot = jnp.broadcast_to(robot, (num_q_views,) + robot.shape)
        if buggy:
            rest = jnp.broadcast_to(robot, (num_target_views - 1,) + robot.shape)
            next_views_robot = jnp.concatenate([next_robot[None], rest], axis=0)
        else:
            next_views_robot = jnp.broadcast_to(next_robot, (num_target_views,) + robot.shape)
    return PixelViews(q_view_pixels, q_view_robot), PixelViews(next_views_pixels, next_views_robot)


__all__ = ["PixelViews", "drq_cost_target", "drq_target", "make_views", "multi_view_twin_mse"]
