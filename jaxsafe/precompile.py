"""Compiles jitted programs in a background thread (``--eval-precompile``): the periodic
and final evaluations compile beside the training chunk's compile, and are compiled when
the trainer first calls them instead of inside the timed training loop.

The arguments are abstract (:func:`abstract`: shape, dtype, weak type and, for committed
arrays, sharding), built in the calling thread before the training chunk donates the
state's buffers; a later call with arrays of those types finds the compiled program in
JAX's in-memory cache (the same program: nothing is compiled again). Host code, NOT
jittable.
"""

from __future__ import annotations

import sys
import threading
from collections.abc import Callable
from typing import Any

import jax

from jaxsafe.config_checks import check_eval_precompile


def enabled(choice: str) -> bool:
    """Whether ``--eval-precompile`` ``choice`` compiles in the background: ``auto`` is
    on except on the CPU backend, where the compile would take cores from training."""
    check_eval_precompile(choice)
    if choice == "auto":
        return jax.default_backend() != "cpu"
    return choice == "on"


def _abstract_leaf(x: Any) -> jax.ShapeDtypeStruct:
    # An uncommitted array (e.g. from jnp.stack) lowers without a sharding, as a call
    # with it does; with its (default) sharding the call would miss the cache.
    committed = getattr(x, "committed", True)
    return jax.ShapeDtypeStruct(
        x.shape,
        x.dtype,
        sharding=x.sharding if committed else None,
        weak_type=jax.typeof(x).weak_type,
    )


def abstract(tree: Any) -> Any:
    """``tree``'s arrays as ``ShapeDtypeStruct`` that lower to the program of a call."""
    return jax.tree.map(_abstract_leaf, tree)


class _Job:
    def __init__(self, fn: Callable, name: str, args: Any):
        self.fn, self.name, self.args = fn, name, args
        self.done = threading.Event()
        self.error: BaseException | None = None


class Precompiler:
    """Compiles ``fn.lower(*args).compile()`` jobs one after another in one thread.

    :meth:`submit` only for functions with ``lower`` (a ``jax.jit``); others compile when
    called. :meth:`wait` before calling a submitted function, so that it is not compiled
    twice at once. The thread is not a daemon: an interpreter exit waits for a compile
    in progress (XLA cannot be stopped mid-compile safely).
    """

    def __init__(self):
        self._jobs: list[_Job] = []
        self._thread: threading.Thread | None = None

    def submit(self, fn: Callable, name: str, *args: Any) -> bool:
        """Queues ``fn``'s compile for arguments like ``args`` (made abstract here, in the
        caller's thread), before :meth:`start`. Returns whether it was queued (``fn``
        has ``lower``)."""
        if not hasattr(fn, "lower") or self._thread is not None:
            return False
        self._jobs.append(_Job(fn, name, abstract(args)))
        return True

    def start(self) -> None:
        """Starts compiling the queued jobs in the background."""
        if self._thread is None and self._jobs:
            self._thread = threading.Thread(target=self._work, name="precompile")
            self._thread.start()

    def _work(self) -> None:
        for job in self._jobs:
            try:
                job.fn.lower(*job.args).compile()
            except Exception as error:  # the call compiles itself instead
                job.error = error
            job.args = None
            job.done.set()

    def wait(self, fn: Callable) -> None:
        """Returns once ``fn``'s background compiles are done (at once if none was
        started); a failed one is named in one note on stderr (once)."""
        if self._thread is None:
            return
        for job in self._jobs:
            if job.fn is not fn:
                continue
            job.done.wait()
            if job.error is not None:
                lines = str(job.error).strip().splitlines()
                print(
                    f"note: compiling the {job.name} in the background failed "
                    f"({type(job.error).__name__}: {lines[0] if lines else ''}); "
                    "it compiles when called",
                    file=sys.stderr,
                )
                job.error = None
