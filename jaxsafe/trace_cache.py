"""Exported training programs, so that a repeated run skips tracing (``--trace-cache``).

Every process start traces and lowers its training chunk in Python before XLA compiles it
or reads it from the compilation cache. For ``push_her_wide`` on one H200 host that took
10.9 to 13.5 s of a warm start's 14.6 to 18.0 s of compile (docs/performance.md,
"Tracing on a warm start"). With ``--trace-cache on`` (and a ``--compilation-cache``),
the first run of a program exports it with ``jax.export`` into
``CACHE/jaxsafe_traces/KEY.exported``. A
later run with the same key deserialises it instead of tracing. The program is called
through ``jax.jit(exported.call)`` in both runs, so a run that wrote the entry and one
that read it compute the same. ``tests/test_trace_cache.py`` checks that, and checks that
the exported program computes what the traced one does.

The key is a SHA-256 of everything the traced program depends on:
- the run's config (``config.json``'s contents but the few fields that only the host
  reads between chunks, :data:`HOST_ONLY`) and the state's shapes, dtypes and tree;
- the source of every module of the ``jaxsafe`` package;
- the versions of jax, jaxlib, mujoco, mujoco-mjx, flax and optax;
- the backend and its device kind;
- the jax settings that change tracing (x64, default matmul precision, PRNG).

A change to any of them is a new entry. Old entries stay until the directory is
deleted.

The evaluation programs go through it too (:func:`cached`, in
``jaxsafe.program.make_evaluator``): each compiles on its first call (or ahead, in
``--compile-only`` and ``--eval-precompile``), from the entry when there is one.

Not cached (traced as before):
- a run with a teacher, whose weights are constants of the program read from files
  that the key does not cover;
- a state spread over several devices or processes;
- where ``jax.export`` cannot serialise (without the ``flatbuffers`` package, a
  dependency of jaxsafe), or cannot take the program (a host callback), or the entry
  cannot be written: one line says so.
"""

from __future__ import annotations

import functools
import hashlib
import importlib.metadata
import json
import os
import pickle
import re
import sys
import tempfile
from collections.abc import Callable
from typing import Any, Literal

import jax
import jax.numpy as jnp
import numpy as np

SUBDIR = "jaxsafe_traces"
TraceCache = Literal["off", "on"]
"""``--trace-cache``'s values."""
NOTES = {
    "off": "",
    "written": "; exported to the trace cache",
    "read": ", read from the trace cache",
}
"""What the compile line adds for each status of :func:`lower`."""
PACKAGES = ("jax", "jaxlib", "mujoco", "mujoco-mjx", "flax", "optax")
JAX_FLAGS = ("jax_enable_x64", "jax_default_matmul_precision", "jax_default_prng_impl",
             "jax_threefry_partitionable")  # fmt: skip

HOST_ONLY: dict[str, Any] = {
    "schedule": ("max_train_seconds", "target_success", "eval_at_time_limit"),
    "checkpoint": "*",
}
"""Config fields that no traced program reads (the trainer checks them between chunks),
left out of the key, so that a chained ``--resume`` with another time budget reads the
entry; ``"*"``: the whole group."""

_directory: str | None = None


def configure(directory: str | None) -> None:
    """Sets where exported programs are kept (None: no trace cache)."""
    global _directory
    _directory = None if directory is None else os.path.join(directory, SUBDIR)


@functools.cache
def source_digest() -> str:
    """SHA-256 of the ``jaxsafe`` package's Python files (their paths and contents)."""
    root = os.path.dirname(os.path.abspath(__file__))
    digest = hashlib.sha256()
    for folder, dirs, files in sorted(os.walk(root)):
        dirs.sort()
        for name in sorted(files):
            if name.endswith(".py"):
                path = os.path.join(folder, name)
                digest.update(os.path.relpath(path, root).encode())
                with open(path, "rb") as f:
                    digest.update(f.read())
    return digest.hexdigest()


@functools.cache
def _version(package: str) -> str | None:
    try:
        return importlib.metadata.version(package)
    except importlib.metadata.PackageNotFoundError:
        return None


def key(name: str, config: dict[str, Any], args: tuple) -> str:
    """The cache key of program ``name`` of a run of ``config`` called with ``args``."""
    return hashlib.sha256(_key_json(name, config, args).encode()).hexdigest()


def traced_config(config: dict[str, Any]) -> dict[str, Any]:
    """``config`` without what only steers the host between chunks (:data:`HOST_ONLY`)."""
    kept = {k: v for k, v in config.items() if k not in HOST_ONLY or HOST_ONLY[k] != "*"}
    for group, fields in HOST_ONLY.items():
        if fields != "*" and isinstance(kept.get(group), dict):
            kept[group] = {k: v for k, v in kept[group].items() if k not in fields}
    return kept


def _key_json(name: str, config: dict[str, Any], args: tuple) -> str:
    """What the key hashes (written beside each entry as ``KEY.json``)."""
    leaves, tree = jax.tree.flatten(args)
    parts = {
        "name": name,
        "config": traced_config(config),
        "avals": [[list(np.shape(x)), str(jnp.result_type(x))] for x in leaves],
        # static parts of MJX's Data print as objects "at 0x...": the address differs
        # in every process; what they hold follows from the config and the source
        "tree": re.sub(r" at 0x[0-9a-f]+", "", str(tree)),
        "jaxsafe": source_digest(),
        "packages": {p: _version(p) for p in PACKAGES},
        "backend": jax.default_backend(),
        "device_kind": jax.local_devices()[0].device_kind,
        "jax_flags": {flag: str(getattr(jax.config, flag, None)) for flag in JAX_FLAGS},
    }
    return json.dumps(parts, sort_keys=True, indent=1, default=str)


def eligible(config: dict[str, Any], args: tuple) -> bool:
    """Whether a program of ``config`` on ``args`` may be cached (see the module doc)."""
    if _directory is None or jax.process_count() != 1:
        return False
    if (config.get("teacher") or {}).get("run") is not None:
        return False
    for leaf in jax.tree.leaves(args):
        sharding = getattr(leaf, "sharding", None)
        if sharding is not None and len(sharding.device_set) != 1:
            return False
    return _serialisation_available()


@functools.cache
def _serialisation_available() -> bool:
    try:
        from jax._src.export import serialization  # noqa: F401  (needs flatbuffers)
    except ImportError as error:
        print(f"  trace cache off: jax.export cannot serialise here ({error})", file=sys.stderr)
        return False
    return True


class _Compiled:
    """The compiled exported program, called with the pytree ``fn`` took."""

    def __init__(self, compiled, out_tree):
        self._compiled, self._out_tree = compiled, out_tree

    def __call__(self, *args):
        return jax.tree.unflatten(self._out_tree, self._compiled(*jax.tree.leaves(args)))


class _Lowered:
    """The lowered exported program; ``entry`` is its key. ``keep``: a dict in which
    ``compile()`` also puts the compiled program under ``entry``."""

    def __init__(self, lowered, out_tree, entry: str):
        self._lowered, self._out_tree, self.entry = lowered, out_tree, entry
        self.keep: dict[str, Callable] | None = None

    def compile(self) -> Callable:
        compiled = _Compiled(self._lowered.compile(), self._out_tree)
        if self.keep is not None:
            self.keep[self.entry] = compiled
        return compiled


def _write(path: str, payload: bytes) -> None:
    """Atomically (a finished file or none: several processes may write one key)."""
    os.makedirs(os.path.dirname(path), exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=os.path.dirname(path), suffix=".tmp")
    with os.fdopen(fd, "wb") as f:
        f.write(payload)
    os.replace(tmp, path)


def _export(fn: Callable, args: tuple):
    """``fn`` exported as a function of the flat leaves of ``args``; returns it with
    the output's tree."""
    leaves, in_tree = jax.tree.flatten(args)
    out_trees = []

    def flat(*xs):
        out = fn(*jax.tree.unflatten(in_tree, xs))
        out_leaves, out_tree = jax.tree.flatten(out)
        out_trees.append(out_tree)
        return out_leaves

    avals = [jax.ShapeDtypeStruct(np.shape(x), jnp.result_type(x)) for x in leaves]
    exported = jax.export.export(jax.jit(flat))(*avals)
    return exported, out_trees[0]


def lower(fn: Callable, args: tuple, *, name: str, config: dict[str, Any], donate: bool):
    """``fn.lower(*args)``, or the same program through the trace cache.

    Returns ``(lowered, status)``: ``lowered.compile()`` gives a callable of ``args``'
    pytree; ``status`` is ``"off"`` (not cached: ``fn.lower``), ``"written"`` (traced and
    exported now) or ``"read"`` (deserialised, not traced).
    """
    if not eligible(config, args):
        return fn.lower(*args), "off"
    described = _key_json(name, config, args)
    entry = hashlib.sha256(described.encode()).hexdigest()
    path = os.path.join(_directory, entry + ".exported")
    exported = None
    if os.path.exists(path):
        try:
            with open(path, "rb") as f:
                blob, out_tree = pickle.load(f)
            exported = jax.export.deserialize(blob)
        except Exception as error:  # unreadable (cut short, another jax): trace anew
            print(f"  trace cache: {path} is unreadable ({error!r}); tracing", file=sys.stderr)
    status = "read"
    if exported is None:
        try:
            exported, out_tree = _export(fn, args)
            _write(path, pickle.dumps((exported.serialize(), out_tree)))
            _write(path[: -len(".exported")] + ".json", described.encode())
        except Exception as error:  # a program jax.export cannot take, a full disk: trace
            print(f"  trace cache: not exported ({error!r}); tracing", file=sys.stderr)
            return fn.lower(*args), "off"
        status = "written"
    leaves = jax.tree.leaves(args)
    donated = tuple(range(len(leaves))) if donate else ()
    lowered = jax.jit(exported.call, donate_argnums=donated).lower(*leaves)
    return _Lowered(lowered, out_tree, entry), status


class Cached:
    """``fn`` (a jitted function of pytrees) called through the trace cache: each shape
    of its arguments is compiled once, from the cache's entry when it has one. Calls that
    are not :func:`eligible` go to ``fn`` itself."""

    def __init__(self, fn: Callable, name: str, config: dict[str, Any]):
        self._fn, self._name, self._config = fn, name, config
        self._compiled: dict[str, Callable] = {}

    def __call__(self, *args):
        if not eligible(self._config, args):
            return self._fn(*args)
        entry = key(self._name, self._config, args)
        if entry not in self._compiled:
            self.lower(*args).compile()
        return self._compiled[entry](*args)

    def lower(self, *args):
        """Like ``jax.jit``'s ``lower`` (arguments or their shapes): its ``compile()``
        also keeps the program for the calls with arguments of these shapes (what
        ``--compile-only`` and the background compile of ``--eval-precompile`` use)."""
        if not eligible(self._config, args):
            return self._fn.lower(*args)
        lowered, status = lower(self._fn, args, name=self._name, config=self._config, donate=False)
        if status != "off":  # "off": not exportable, fn's own lowering
            lowered.keep = self._compiled
        return lowered


def cached(fn: Callable, name: str, config: dict[str, Any]) -> Callable:
    """``fn`` through the trace cache when one is configured, else ``fn`` itself."""
    return fn if _directory is None else Cached(fn, name, config)
