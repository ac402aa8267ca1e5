"""The physics implementation behind ``mjx.step``: MJX's JAX pipeline or MuJoCo Warp.

mujoco-mjx 3.x runs one model with either of two implementations, chosen when the model
is put on the device (``mjx.put_model(m, impl=...)``):

* ``jax`` (the default): MJX's pure-JAX pipeline. Works on every backend; every
  physics and parity test of jaxsafe was measured with it.
* ``warp``: MuJoCo Warp, called from JAX through Warp's FFI. Needs NVIDIA Warp
  (``pip install -e ".[warp]"``, i.e. ``warp-lang``); it runs on CUDA GPUs and, slowly, on
  the CPU (on the 2-core CPU it is slower than ``jax``: docs/performance.md).

Choose it per env with ``--env-options physics_impl=warp`` (``FetchConfig.physics_impl``).

One difference matters to code that handles ``mjx.Data``: a Warp ``Data`` keeps some
buffers *shared by all worlds of a vmap* (the contact list and its counters,
``mujoco.mjx.warp.types.DATA_NON_VMAP``). Under ``jax.vmap`` they carry no batch axis, so
a per-env select such as ``jnp.where(done, fresh, old)`` over every leaf would give them
one and leak a tracer out of the vmap (``UnexpectedTracerError``). :func:`select_data`
is that select with the shared buffers taken from ``old``; every auto-reset in jaxsafe
uses it. The shared contact list is rebuilt by the collision stage of every ``mjx.step``,
so keeping the stepped world's copy across a reset changes no result.
"""

from __future__ import annotations

from typing import Literal, get_args

import jax
import jax.numpy as jnp
import mujoco

from jaxsafe import quiet

PhysicsImpl = Literal["jax", "warp"]
PHYSICS_IMPLS: tuple[str, ...] = get_args(PhysicsImpl)

WARP_INSTALL_HINT = (
    "physics_impl='warp' needs NVIDIA Warp, which is not installed: run "
    "`pip install -e \".[warp]\"` (warp-lang), or use physics_impl='jax'."
)


def check_physics_impl(impl: str) -> None:
    """Raises ValueError for an unknown ``impl`` and for ``warp`` without ``warp-lang``."""
    if impl not in PHYSICS_IMPLS:
        raise ValueError(
            f"physics_impl={impl!r} is not allowed; choose one of {list(PHYSICS_IMPLS)}."
        )
    if impl == "warp" and not quiet.warp_available():
        raise ValueError(WARP_INSTALL_HINT)


def put_model(m: mujoco.MjModel, impl: str):
    """``mjx.put_model`` with the chosen implementation (checked first)."""
    check_physics_impl(impl)
    mjx = quiet.import_mjx()
    return mjx.put_model(m, impl=impl)


def contacts_per_world(m: mujoco.MjModel) -> int:
    """Contact slots one world of ``m`` gets in MuJoCo Warp's shared buffer.

    The larger of MJX-JAX's static contact count for the model (every contact its
    collision functions can produce) and MuJoCo Warp's own default per world.
    """
    mjx = quiet.import_mjx()
    jax_contacts = int(mjx.make_data(m, impl="jax")._impl.contact.dist.shape[0])
    return max(jax_contacts, WARP_MIN_CONTACTS_PER_WORLD)


WARP_MIN_CONTACTS_PER_WORLD = 48
"""MuJoCo Warp's default ``nconmax`` for a model without height fields, flex or SDF."""


def put_data(m: mujoco.MjModel, d: mujoco.MjData, impl: str, *, max_worlds: int = 1):
    """``mjx.put_data`` with the chosen implementation (checked first).

    Args:
        max_worlds: warp only: the most worlds (envs) one vmapped call holds. MuJoCo
            Warp's contact list is one buffer for all of them; it gets
            ``max_worlds * contacts_per_world(m)`` slots, so no contact is dropped (a
            full buffer drops contacts and prints "narrowphase overflow").
    """
    check_physics_impl(impl)
    mjx = quiet.import_mjx()
    if impl != "warp":
        return mjx.put_data(m, d, impl=impl)
    return mjx.put_data(m, d, impl=impl, naconmax=max_worlds * contacts_per_world(m))


def _shared_fields(impl_data) -> frozenset[str]:
    """Names of the fields of ``data._impl`` that all worlds of a vmap share."""
    if type(impl_data).__name__ != "DataWarp":
        return frozenset()
    from mujoco.mjx.warp import types as warp_types

    return frozenset(warp_types.DATA_NON_VMAP)


def select_data(pred: jax.Array, new, old, where=None):
    """``where(pred, new, old)`` leaf by leaf over two ``mjx.Data``, shared buffers from ``old``.

    Args:
        pred: bool[] inside a vmap over envs (or any shape ``where`` broadcasts).
        new, old: ``mjx.Data`` of the same implementation and structure.
        where: the select, ``(pred, a, b) -> array`` (default ``jnp.where``); a batched
            caller passes one that reshapes ``pred`` to each leaf.

    Returns:
        The selected ``mjx.Data``. For the ``jax`` implementation this is the plain
        ``jax.tree.map`` select; for ``warp`` the fields in
        ``mujoco.mjx.warp.types.DATA_NON_VMAP`` are ``old``'s.
    """
    where = jnp.where if where is None else where

    def pick(a, b):
        return where(pred, a, b)

    shared = _shared_fields(old._impl)
    if not shared:
        return jax.tree.map(pick, new, old)
    public = {
        name: jax.tree.map(pick, getattr(new, name), getattr(old, name))
        for name in type(old).__dataclass_fields__
        if name != "_impl"
    }
    impl_new, impl_old = new._impl, old._impl
    impl = {
        name: (
            getattr(impl_old, name)
            if name in shared
            else jax.tree.map(pick, getattr(impl_new, name), getattr(impl_old, name))
        )
        for name in type(impl_old).__dataclass_fields__
    }
    return old.replace(**public, _impl=type(impl_old)(**impl))
