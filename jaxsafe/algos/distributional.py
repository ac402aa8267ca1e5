"""A categorical (C51) reward critic for state SAC (``--num-atoms N``).

The critic's value is a distribution over a fixed support of ``N`` evenly spaced atoms
``z_j = v_min + j * dz`` with ``dz = (v_max - v_min) / (N - 1)``, given by ``N`` logits
per twin head (Bellemare, Dabney and Munos 2017; FastTD3 uses the same critic).

The soft Bellman target of SAC moves every atom of the next distribution:
``r + d * (z_j - alpha log pi(a'|s'))``, ``d = gamma (1 - terminated)`` (or a per-sample
discount, e.g. ``gamma^n`` of an n-step return). :func:`categorical_projection` puts the
probability of each moved atom back onto the support: the moved value is clipped to
``[v_min, v_max]`` and its mass split between the two neighbouring atoms in proportion
to closeness, ``w_j = max(0, 1 - |b - j|)`` with ``b = (value - v_min) / dz`` (a
scatter-add, O(B N) memory, so batches of many thousands stay cheap). A value
that lands exactly on an atom gives all of its mass to that atom, and the mass of a
distribution is kept (it sums to 1).

Twin heads (:func:`twin_target`): each target head's next distribution is projected,
and every sample takes the projected distribution of the head whose expected value is
the smaller (FastTD3's clipped double Q on distributions); both online heads are
trained towards it with the cross-entropy (:func:`twin_cross_entropy`, the sum over the
two heads of the batch mean). The actor and the safety-evaluation selector use the
heads' expected values (``min`` over the two), as with the scalar critic.

Shapes: ``B`` batch, ``N`` atoms.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp


def check_support(num_atoms: int, v_min: float, v_max: float) -> None:
    """Raises ValueError unless ``num_atoms`` is 0 (scalar critic) or >= 2 and
    ``v_min < v_max`` are finite."""
    if isinstance(num_atoms, bool) or not isinstance(num_atoms, int) or num_atoms < 0:
        raise ValueError(f"num_atoms must be 0 (scalar critic) or an int >= 2, got {num_atoms!r}")
    if num_atoms == 1:
        raise ValueError(
            "num_atoms=1 is not a distribution; use 0 (scalar critic) or >= 2 atoms "
            "(FastTD3 uses 101)"
        )
    if num_atoms == 0:
        return
    for name, value in (("v_min", v_min), ("v_max", v_max)):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ValueError(f"{name} must be a number, got {value!r}")
        if not math.isfinite(value):
            raise ValueError(f"{name} must be finite, got {value!r}")
    if not v_min < v_max:
        raise ValueError(f"the support needs v_min < v_max, got v_min={v_min}, v_max={v_max}")


def support(v_min: float, v_max: float, num_atoms: int) -> jax.Array:
    """float32[N], the atoms ``v_min, v_min + dz, ..., v_max``."""
    check_support(num_atoms, v_min, v_max)
    if num_atoms == 0:
        raise ValueError("a support needs num_atoms >= 2")
    return jnp.linspace(v_min, v_max, num_atoms, dtype=jnp.float32)


def expected_value(probs: jax.Array, atoms: jax.Array) -> jax.Array:
    """``sum_j p_j z_j``: float32[..., N], float32[N] -> float32[...]."""
    return jnp.sum(probs * atoms, axis=-1)


def categorical_projection(
    next_probs: jax.Array,
    reward: jax.Array,
    discount: jax.Array | float,
    v_min: float,
    v_max: float,
    next_offset: jax.Array | float = 0.0,
) -> jax.Array:
    """Projects ``r + discount * (z_j + next_offset)`` onto the support.

    Args:
        next_probs: float32[B, N], the next state's distribution over the atoms.
        reward: float32[B].
        discount: float32[B] or a scalar: the factor of the next value (``gamma (1 -
            terminated)``, or ``gamma^n`` with ``n`` the steps of an n-step return; 0
            where the episode terminated).
        v_min, v_max: the ends of the support (``N`` atoms from ``next_probs``).
        next_offset: float32[B] or a scalar added to every atom of the next
            distribution before discounting (SAC: ``-alpha log pi(a'|s')``).

    Returns:
        float32[B, N], each row a distribution over the same support (rows of
        ``next_probs`` that sum to 1 give rows that sum to 1).
    """
    num_atoms = next_probs.shape[-1]
    atoms = support(v_min, v_max, num_atoms)
    delta = (v_max - v_min) / (num_atoms - 1)
    batch = next_probs.shape[0]
    reward = jnp.broadcast_to(jnp.asarray(reward, jnp.float32), (batch,))
    discount = jnp.broadcast_to(jnp.asarray(discount, jnp.float32), (batch,))
    next_offset = jnp.broadcast_to(jnp.asarray(next_offset, jnp.float32), (batch,))
    moved = reward[:, None] + discount[:, None] * (atoms[None, :] + next_offset[:, None])
    position = jnp.clip((jnp.clip(moved, v_min, v_max) - v_min) / delta, 0.0, num_atoms - 1)
    # Source atom i gives (1 - frac) of its mass to atom floor(position) and frac to the
    # next one: max(0, 1 - |position - j|) for every j, so an exact hit (frac 0) keeps
    # all of it on one atom. A scatter-add keeps this O(B N) in memory.
    lower = jnp.floor(position)
    frac = position - lower
    lower = lower.astype(jnp.int32)
    upper = jnp.minimum(lower + 1, num_atoms - 1)
    rows = jnp.broadcast_to(jnp.arange(batch)[:, None], lower.shape)
    projected = jnp.zeros_like(next_probs, dtype=jnp.float32)
    projected = projected.at[rows, lower].add(next_probs * (1.0 - frac))
    return projected.at[rows, upper].add(next_probs * frac)


def twin_target(projected: jax.Array, atoms: jax.Array) -> jax.Array:
    """Per sample, the projected distribution of the head with the smaller mean.

    Args:
        projected: float32[2, B, N], both target heads' projected distributions.
        atoms: float32[N], the support.

    Returns:
        float32[B, N]: head 0's row where its expected value is strictly smaller than
        head 1's, else head 1's (FastTD3's comparison).
    """
    values = expected_value(projected, atoms)  # [2, B]
    return jnp.where((values[0] < values[1])[:, None], projected[0], projected[1])


def twin_target_distribution(
    next_logits: jax.Array,
    reward: jax.Array,
    discount: jax.Array | float,
    v_min: float,
    v_max: float,
    next_offset: jax.Array | float = 0.0,
) -> jax.Array:
    """The critic target: both target heads projected, per sample the smaller mean's.

    Args:
        next_logits: float32[2, B, N], the target heads' logits at ``(s', a')``.
        reward, discount, v_min, v_max, next_offset: as :func:`categorical_projection`.

    Returns:
        float32[B, N], without gradient.
    """
    projected = jax.vmap(
        lambda probs: categorical_projection(probs, reward, discount, v_min, v_max, next_offset)
    )(jax.nn.softmax(next_logits, axis=-1))
    atoms = support(v_min, v_max, next_logits.shape[-1])
    return jax.lax.stop_gradient(twin_target(projected, atoms))


def mean_value(logits: jax.Array, v_min: float, v_max: float) -> jax.Array:
    """Expected value of ``softmax(logits)`` on the support: float32[..., N] -> [...]."""
    atoms = support(v_min, v_max, logits.shape[-1])
    return expected_value(jax.nn.softmax(logits, axis=-1), atoms)


def twin_cross_entropy(logits: jax.Array, target: jax.Array) -> jax.Array:
    """``sum_heads mean_B (-sum_j target_j log softmax(logits)_j)``.

    Shapes: ``[2, B, N], [B, N] -> []`` (the target gets no gradient).
    """
    log_probs = jax.nn.log_softmax(logits, axis=-1)
    target = jax.lax.stop_gradient(target)
    return jnp.sum(jnp.mean(-jnp.sum(target[None] * log_probs, axis=-1), axis=-1))


def categorical_critic_loss(
    critic_apply,
    critic_params,
    critic_target_params,
    batch,
    reward: jax.Array,
    gamma: jax.Array,
    alpha: jax.Array,
    next_action: jax.Array,
    next_log_prob: jax.Array,
    *,
    v_min: float,
    v_max: float,
    num_atoms: int,
):
    """State SAC's twin categorical critic loss (SAC's ``critic_loss`` with ``num_atoms``).

    The cross-entropy of both online heads to :func:`twin_target` of the projected
    ``r + d (z - alpha log pi')``, ``d = gamma (1 - terminated)``.

    Args:
        critic_apply: ``(params, obs [B, O], action [B, A]) -> logits [2, B, N]``.
        critic_params, critic_target_params: the online and target critic parameters.
        batch: the (normalised) batch: ``obs``, ``action``, ``next_obs``, ``terminated``.
        reward: float32[B], the training reward.
        gamma: float32[] or float32[B] (an n-step batch's ``gamma^n``).
        alpha: float32[], the temperature.
        next_action, next_log_prob: ``a' ~ pi(.|s')`` [B, A] and ``log pi(a'|s')`` [B].

    Returns:
        ``(loss, {"q": expected values [2, B], "target": expected target [B]})``.
    """
    atoms = support(v_min, v_max, num_atoms)
    discount = gamma * (1.0 - batch.terminated.astype(jnp.float32))  # [B]
    next_probs = jax.nn.softmax(
        critic_apply(critic_target_params, batch.next_obs, next_action), axis=-1
    )  # [2, B, N]
    projected = jax.vmap(
        lambda probs: categorical_projection(
            probs, reward, discount, v_min, v_max, -alpha * next_log_prob
        )
    )(next_probs)
    target_probs = jax.lax.stop_gradient(twin_target(projected, atoms))
    logits = critic_apply(critic_params, batch.obs, batch.action)
    q = expected_value(jax.nn.softmax(logits, axis=-1), atoms)
    target = expected_value(target_probs, atoms)
    loss = twin_cross_entropy(logits, target_probs)
    return loss, {"q": q, "target": target}


__all__ = [
    "categorical_critic_loss",
    "categorical_projection",
    "check_support",
    "expected_value",
    "mean_value",
    "support",
    "twin_cross_entropy",
    "twin_target",
    "twin_target_distribution",
]
