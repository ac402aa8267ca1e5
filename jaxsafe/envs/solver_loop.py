"""The constraint solver's iteration loop inside ``mjx.step``: MJX's while loop or a fixed one.

MJX's JAX implementation runs the Newton solver of every substep as a
``jax.lax.while_loop`` that ends when the cost stops improving, or after
``opt.iterations`` trips. XLA cannot know that loop's trip count. On XLA:GPU such a loop
copies its condition back to the host after every trip and waits for it. A FetchPush env
step has 20 substeps, each with a loop of up to 4 trips, so one env step waits for the
host up to about 100 times, however many envs it steps (docs/performance.md, "Loops
that wait for the host").

``solver_loop="fixed"`` (``FetchConfig.solver_loop``) runs the same solver as a loop of
exactly ``opt.iterations`` trips. A world whose solve has ended keeps its values. A
vmapped while loop computes the same: it runs until the last world is done and keeps the
others' values by a select. So the physics is MJX's, and the loop has a known trip count.
``tests/envs/test_solver_loop.py`` checks both.
The cost: every world always computes ``opt.iterations`` trips. That is no extra work
under a vmap of many envs, where some world almost always needs them all.

How: while a step asks for ``fixed`` (a context variable, so per thread), MJX's solver
module sees a ``jax.lax`` whose ``while_loop`` turns the Newton loop, and only that one
(its condition is ``solve``'s local ``cond``), into :func:`masked_loop`. Every other loop,
and every step that does not ask, gets ``jax.lax.while_loop`` itself. The hook is
installed on first use; a mujoco-mjx whose solver no longer has that loop makes
:func:`fixed` raise when the step is traced instead of silently changing nothing.
"""

from __future__ import annotations

import contextlib
import contextvars
from typing import Literal, get_args

import jax
import jax.numpy as jnp

from jaxsafe import quiet

SolverLoop = Literal["while", "fixed"]
SOLVER_LOOPS: tuple[str, ...] = get_args(SolverLoop)

NEWTON_COND = "solve.<locals>.cond"
"""``__qualname__`` of the condition of MJX's Newton loop (mujoco.mjx._src.solver.solve)."""

_TRIPS: contextvars.ContextVar[list | None] = contextvars.ContextVar(
    "jaxsafe_solver_loop", default=None
)


def check_solver_loop(loop: str, physics_impl: str) -> None:
    """Raises ValueError for an unknown ``loop``, and for ``fixed`` with MuJoCo Warp."""
    if loop not in SOLVER_LOOPS:
        raise ValueError(f"solver_loop={loop!r} is not allowed; choose one of {list(SOLVER_LOOPS)}.")
    if loop == "fixed" and physics_impl != "jax":
        raise ValueError(
            f"solver_loop='fixed' needs physics_impl='jax' (got {physics_impl!r}): it changes "
            "the loop of MJX's JAX solver; MuJoCo Warp has its own."
        )


def masked_loop(cond_fun, body_fun, init_val, trips: int):
    """``jax.lax.while_loop(cond_fun, body_fun, init_val)`` as exactly ``trips`` trips.

    Once ``cond_fun`` is false the value stays as it was, so the result is the while
    loop's whenever it would have ended within ``trips`` trips.
    """

    def trip(_, carry):
        val, active = carry
        new = body_fun(val)
        val = jax.tree.map(lambda a, b: jnp.where(active, a, b), new, val)
        return val, active & cond_fun(val)

    return jax.lax.fori_loop(0, trips, trip, (init_val, cond_fun(init_val)))[0]


class _Lax:
    """``jax.lax`` as MJX's solver module sees it once the hook is in."""

    def __getattr__(self, name):
        return getattr(jax.lax, name)

    @staticmethod
    def while_loop(cond_fun, body_fun, init_val):
        request = _TRIPS.get()
        if request is None or getattr(cond_fun, "__qualname__", "") != NEWTON_COND:
            return jax.lax.while_loop(cond_fun, body_fun, init_val)
        request[1] += 1  # the Newton loop was found and fixed
        return masked_loop(cond_fun, body_fun, init_val, request[0])


class _Jax:
    """``jax`` as MJX's solver module sees it once the hook is in: only ``lax`` differs."""

    lax = _Lax()

    def __getattr__(self, name):
        return getattr(jax, name)


def _install() -> None:
    quiet.import_mjx()
    from mujoco.mjx._src import solver

    if not isinstance(solver.jax, _Jax):
        solver.jax = _Jax()


@contextlib.contextmanager
def fixed(trips: int):
    """Traces the ``mjx.step`` calls inside with the Newton loop fixed at ``trips`` trips.

    ``trips`` must be the model's ``opt.iterations``. Raises RuntimeError on leaving when
    no Newton loop was traced inside (a step with ``opt.iterations == 1`` has none).
    """
    _install()
    request = [int(trips), 0]
    token = _TRIPS.set(request)
    try:
        yield
    finally:
        _TRIPS.reset(token)
    if trips > 1 and request[1] == 0:
        raise RuntimeError(
            "solver_loop='fixed' found no Newton loop in the traced mjx.step: this mujoco-mjx "
            f"has no while loop with the condition {NEWTON_COND!r}; use solver_loop='while'."
        )


def context(loop: str, trips: int):
    """The context for tracing a step with ``loop`` (a no-op for ``while``)."""
    return fixed(trips) if loop == "fixed" else contextlib.nullcontext()
