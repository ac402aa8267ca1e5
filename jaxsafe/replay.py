"""Dtype-preserving, on-device pytree ring buffer (uniform sampling).

``make_replay(capacity, example)`` closes over the static capacity and the
structure of one transition and returns a :class:`Replay` of pure functions:

    state = replay.init()                         # leaves [C, ...], zeros
    state = replay.add(state, transitions)        # transitions: leaves [E, ...]
    batch = replay.sample(state, key, batch_size) # leaves [B, ...]

Semantics:

* every leaf keeps the dtype of the example (uint8 pixels stay uint8, bools
  stay bool); ``add`` refuses a batch with another structure, trailing shape or
  dtype instead of silently casting;
* ``add`` writes ``E <= C`` transitions at ``insert_position, ...,
  insert_position + E - 1`` modulo ``C``, overwriting the oldest entries
  (FIFO per transition, unlike the original's per-episode eviction, SPEC C.4);
* ``sample`` draws ``B`` indices uniformly *with replacement* from the filled
  part ``[0, size)``; on an empty buffer it returns the zero entries (check
  :attr:`Replay.can_sample` first).

Memory: :func:`make_replay` estimates the buffer size with :func:`replay_bytes`
and, by default, refuses a buffer that cannot fit in the free memory of the
default JAX device, before anything is allocated.

Pixel variants: the reader is :func:`gather` only, so a later variant can keep
frames once (e.g. an episode-major layout where ``next_obs`` is read from slot
``i + 1``, or flashbax-style length-2 sequences) behind the same ``Replay``
interface.

Shapes use ``C`` capacity, ``E`` transitions per ``add`` (usually the number of
envs) and ``B`` batch size.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from jaxsafe.types import PRNGKey, Transition


@struct.dataclass
class ReplayState:
    """The buffer contents and write pointer.

    Attributes:
        data: a Transition-like pytree with leaves ``[C, ...]``.
        insert_position: int32[], the next slot to write.
        size: int32[], the number of filled slots (``<= C``).
    """

    data: Any
    insert_position: jax.Array
    size: jax.Array


class Replay(NamedTuple):
    """Pure buffer functions of a fixed capacity and transition structure.

    Attributes:
        init: ``() -> ReplayState`` (zero-filled).
        add: ``(state, transitions [E, ...]) -> state``; ring-buffer overwrite.
        sample: ``(state, key, batch_size) -> transitions [B, ...]``; uniform over
            the filled part; ``batch_size`` is static.
        can_sample: ``(state, batch_size) -> bool[]``, ``size >= batch_size``.
        capacity: ``C``.
        nbytes: bytes of one buffer (:func:`replay_bytes`).
    """

    init: Callable[[], ReplayState]
    add: Callable[[ReplayState, Transition], ReplayState]
    sample: Callable[[ReplayState, PRNGKey, int], Transition]
    can_sample: Callable[[ReplayState, int], jax.Array]
    capacity: int
    nbytes: int


def _leaf_spec(leaf: Any) -> jax.ShapeDtypeStruct:
    if not hasattr(leaf, "shape") or not hasattr(leaf, "dtype"):
        leaf = np.asarray(leaf)
    # Canonical dtype: a float64 numpy example becomes float32 unless x64 is on.
    return jax.ShapeDtypeStruct(tuple(leaf.shape), jax.dtypes.canonicalize_dtype(leaf.dtype))


def _check_capacity(capacity: Any) -> int:
    if isinstance(capacity, bool) or not isinstance(capacity, int | np.integer):
        raise ValueError(
            f"replay capacity must be an int, got {capacity!r} ({type(capacity).__name__})"
        )
    if capacity < 1:
        raise ValueError(f"replay capacity must be >= 1, got {capacity}")
    if capacity > np.iinfo(np.int32).max:
        raise ValueError(
            f"replay capacity must fit in int32 (<= {np.iinfo(np.int32).max}), got {capacity}"
        )
    return int(capacity)


def replay_bytes(capacity: int, example: Transition) -> int:
    """Bytes of a buffer holding ``capacity`` copies of ``example``.

    Args:
        capacity: ``C``.
        example: one *unbatched* transition (arrays or ``jax.ShapeDtypeStruct``).

    Returns:
        ``C * sum(leaf.size * leaf.itemsize)`` (exact; bools count 1 byte).
    """
    per_transition = sum(
        int(np.prod(spec.shape, dtype=np.int64)) * spec.dtype.itemsize
        for spec in map(_leaf_spec, jax.tree.leaves(example))
    )
    return int(capacity) * per_transition


def free_device_memory(device: jax.Device | None = None) -> tuple[int | None, str]:
    """Best estimate of the free memory where the buffer will live.

    Accelerators: ``bytes_limit - bytes_in_use`` from ``device.memory_stats()``.
    CPU (or no stats): available host RAM (psutil, else ``sysconf``).

    Args:
        device: the device (default: this process's first, ``jax.local_devices()[0]``).

    Returns:
        ``(free_bytes or None if unknown, description)``. NOT jittable.
    """
    device = device if device is not None else jax.local_devices()[0]
    stats = None
    try:
        stats = device.memory_stats()
    except Exception:  # noqa: BLE001 - some backends raise instead of returning None
        stats = None
    if stats and "bytes_limit" in stats:
        free = int(stats["bytes_limit"]) - int(stats.get("bytes_in_use", 0))
        return free, f"{device.platform} device {device.id} ({device.device_kind})"
    try:
        import psutil

        return int(psutil.virtual_memory().available), "host RAM (psutil available)"
    except ImportError:
        pass
    try:
        return int(os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")), "host RAM (sysconf)"
    except (ValueError, OSError, AttributeError):
        return None, "unknown"


def _gib(n: int) -> str:
    return f"{n / 2**30:.3f} GiB"


def check_replay_memory(capacity: int, example: Transition, *, num_buffers: int = 1) -> int:
    """Raises if ``num_buffers`` buffers cannot fit in free device memory.

    Args:
        capacity: ``C``.
        example: one unbatched transition.
        num_buffers: how many such buffers will exist (e.g. vmapped seeds).

    Returns:
        The bytes needed.

    Raises:
        ValueError: if the estimate exceeds the free memory. NOT jittable.
    """
    needed = num_buffers * replay_bytes(capacity, example)
    free, where = free_device_memory()
    if free is not None and needed > free:
        per_transition = replay_bytes(1, example)
        fitting = max(free // max(per_transition * num_buffers, 1), 0)
        raise ValueError(
            f"replay buffer does not fit: it needs {_gib(needed)} ({num_buffers} buffer(s) x capacity "
            f"{capacity} x {per_transition} bytes per transition), but {where} has only {_gib(free)} "
            f"free. Lower --replay-capacity (at most ~{fitting} here, less to leave room for the "
            f"networks and environments), run fewer seeds per device, or store smaller observations. "
            f"Pass check_memory=False to skip this check."
        )
    return needed


def gather(data: Any, indices: jax.Array) -> Any:
    """Reads entries ``indices`` of every leaf. Shapes: ``[C, ...], [B] -> [B, ...]``."""
    return jax.tree.map(lambda leaf: jnp.take(leaf, indices, axis=0), data)


def make_replay(
    capacity: int, example: Transition, *, check_memory: bool = True, num_buffers: int = 1
) -> Replay:
    """Builds a uniform ring buffer for transitions shaped like ``example``.

    Args:
        capacity: ``C``, the number of transitions kept.
        example: one unbatched transition (arrays or ``jax.ShapeDtypeStruct``);
            only its structure, shapes and dtypes are used.
        check_memory: estimate the size and raise before allocating if it cannot
            fit in free device memory.
        num_buffers: number of buffers of this shape that will coexist (e.g. the
            number of vmapped seeds); only used by the memory check.

    Returns:
        A :class:`Replay`.

    Raises:
        ValueError: for a bad capacity / example or a buffer that cannot fit.
    """
    capacity = _check_capacity(capacity)
    if isinstance(num_buffers, bool) or not isinstance(num_buffers, int) or num_buffers < 1:
        raise ValueError(f"num_buffers must be an int >= 1, got {num_buffers!r}")
    specs = jax.tree.map(_leaf_spec, example)
    spec_leaves, treedef = jax.tree.flatten(specs)
    if not spec_leaves:
        raise ValueError("the example transition has no array leaves")
    nbytes = replay_bytes(capacity, specs)
    if check_memory:
        check_replay_memory(capacity, specs, num_buffers=num_buffers)

    def init() -> ReplayState:
        """Zero-filled buffer. Shapes: leaves ``[C, ...]``."""
        data = jax.tree.map(lambda s: jnp.zeros((capacity,) + s.shape, s.dtype), specs)
        return ReplayState(
            data=data,
            insert_position=jnp.zeros((), jnp.int32),
            size=jnp.zeros((), jnp.int32),
        )

    def _check_batch(transitions: Any) -> int:
        leaves, batch_treedef = jax.tree.flatten(transitions)
        if batch_treedef != treedef:
            raise ValueError(
                f"transition structure {batch_treedef} differs from the buffer's {treedef}"
            )
        num = None
        for i, (leaf, spec) in enumerate(zip(leaves, spec_leaves, strict=True)):
            if leaf.ndim != len(spec.shape) + 1 or tuple(leaf.shape[1:]) != spec.shape:
                raise ValueError(
                    f"leaf {i}: expected shape [E, *{spec.shape}], got {tuple(leaf.shape)}"
                )
            if np.dtype(leaf.dtype) != spec.dtype:
                raise ValueError(
                    f"leaf {i}: dtype {leaf.dtype} differs from the buffer's {spec.dtype} "
                    f"(cast explicitly before adding)"
                )
            if num is None:
                num = leaf.shape[0]
            elif leaf.shape[0] != num:
                raise ValueError(f"leaf {i}: leading axis {leaf.shape[0]} differs from {num}")
        if num < 1 or num > capacity:
            raise ValueError(f"add() takes 1 <= E <= capacity={capacity} transitions, got E={num}")
        return num

    def add(state: ReplayState, transitions: Transition) -> ReplayState:
        """Writes ``E`` transitions at the insert position, wrapping around.

        Args:
            state: the buffer.
            transitions: leaves ``[E, ...]``, ``1 <= E <= C``, same dtypes as the
                example.

        Returns:
            The new buffer; ``insert_position`` advanced by E (mod C), ``size``
            ``min(size + E, C)``.
        """
        num = _check_batch(transitions)
        indices = (state.insert_position + jnp.arange(num, dtype=jnp.int32)) % capacity
        data = jax.tree.map(
            lambda buf, x: buf.at[indices].set(x, unique_indices=True), state.data, transitions
        )
        return ReplayState(
            data=data,
            insert_position=((state.insert_position + num) % capacity).astype(jnp.int32),
            size=jnp.minimum(state.size + num, capacity).astype(jnp.int32),
        )

    def sample(state: ReplayState, key: PRNGKey, batch_size: int) -> Transition:
        """Uniform sample with replacement from the filled part.

        Args:
            state: the buffer.
            key: PRNG key.
            batch_size: ``B`` (static Python int >= 1).

        Returns:
            Transitions with leaves ``[B, ...]``.
        """
        if (
            isinstance(batch_size, bool)
            or not isinstance(batch_size, int | np.integer)
            or batch_size < 1
        ):
            raise ValueError(f"batch_size must be a static int >= 1, got {batch_size!r}")
        high = jnp.maximum(state.size, 1)
        indices = jax.random.randint(key, (int(batch_size),), 0, high, dtype=jnp.int32)
        return gather(state.data, indices)

    def can_sample(state: ReplayState, batch_size: int) -> jax.Array:
        """bool[]: the buffer holds at least ``batch_size`` transitions."""
        return state.size >= batch_size

    return Replay(
        init=init, add=add, sample=sample, can_sample=can_sample, capacity=capacity, nbytes=nbytes
    )
