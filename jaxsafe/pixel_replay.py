"""Pixel replay buffer that stores every frame once (STYLE 10, SPEC C.4).

A pixel transition's ``obs["pixels"]`` and ``next_obs["pixels"]`` are k-frame stacks
(:mod:`jaxsafe.envs.pixels`: uint8[H, W, 3k], oldest to newest, the reset frame
repeated). Consecutive stacks share k - 1 frames and ``next_obs`` repeats ``obs``, so
storing them costs ``2k`` frames per transition. This buffer stores **one frame per env
step**, plus one extra frame per finished episode, and rebuilds both stacks on sampling:

    replay = make_pixel_replay(capacity, example, num_envs=E, min_episode_length=L)
    state = replay.init()
    state = replay.add(state, transitions)          # leaves [E, ...], one env step
    batch = replay.sample(state, key, batch_size)   # leaves [B, ...], stacks rebuilt

Layout (``C_T = capacity // E`` time rows, ``F`` frame slots per env):

- ``frames: uint8[E, F, H, W, 3]``: a ring of frames per env, addressed by an absolute
  per-env frame counter (slot = index mod F). Each ``add`` writes the newest frame of
  ``obs`` at ``head`` and the newest frame of ``next_obs`` (the true s_{t+1}, the
  ``final_obs`` frame at an episode end) at ``head + 1``, then advances ``head`` by 1,
  or by 2 after an episode end, so the next episode's reset frame (written by the next
  ``add``) does not overwrite the final frame. Away from episode ends, the frame at
  ``head + 1`` *is* the next obs's frame and is rewritten with the same value.
- ``data``: every other field (action, reward, cost, teacher_reward, terminated,
  truncated, teacher_alpha with a teacher, the non-pixel obs entries such as ``robot`` for obs and next_obs) with
  leaves ``[C_T, E, ...]``, plus per transition ``frame_index`` (int32, the absolute index
  of obs_t's newest frame) and ``history`` (uint8, ``min(steps since the episode start,
  k - 1)``).
- A transition's stacks are ``frames[max(i - j, i - h)]`` (obs) and ``frames[max(i + 1 -
  j, i - h)]`` (next_obs) for ``j = k - 1 .. 0``, ``i`` = frame_index, ``h`` = history:
  frames before the episode start are replaced by its first frame, exactly like the
  env's reset stack.
- Episode starts come from the ``terminated | truncated`` flags of the previous
  ``add``. The first ``add`` into an empty buffer (at the start, or after a resume
  without the buffer in the middle of episodes) also writes the k - 1 older frames of the
  obs stack, so its stacks are exact too.

This assumes consecutive ``add`` calls are consecutive env steps of the same ``E`` envs
(as in :mod:`jaxsafe.loop`); ``add`` refuses another ``E``.

Frame-ring size: ``F = C_T + ceil(C_T / L) + k`` with ``L = min_episode_length``, enough
for ``C_T`` steps of episodes of at least ``L`` steps. Episodes shorter than that would
overwrite frames of live transitions; ``add`` then sets the sticky flag
``frame_overflow`` (reported by the loop as ``train/replay_frame_overflow``; the CLI
stops with an error). ``L = 1`` is always safe (about 2 frames per transition).

Memory (84 x 84 x 3 frames, k = 3, 10 robot floats, 4 actions; :func:`pixel_replay_bytes`):
about ``21168 (1 + 1/L) + 115`` bytes per transition, i.e. 21,424 bytes for L = 150
(FetchPushBarrier), 3.73 M transitions in 80 GB; the naive layout (both stacks) needs
127,114 bytes (629 k transitions). :func:`make_pixel_replay` refuses a buffer that does
not fit in free device memory, as :func:`jaxsafe.replay.make_replay` does.

Sampling is uniform with replacement over the stored transitions (the buffer evicts per
transition, FIFO, not per episode as the original; SPEC C.4).

Shapes: ``C_T`` time rows, ``E`` envs, ``F`` frame slots, ``B`` batch, ``k`` frames per
stack, ``H``/``W`` image rows/columns.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from jaxsafe.replay import _gib, _leaf_spec, free_device_memory
from jaxsafe.types import PRNGKey, Transition

PIXELS_KEY = "pixels"
FRAME_CHANNELS = 3


@struct.dataclass
class PixelReplayState:
    """Contents and pointers of a :func:`make_pixel_replay` buffer.

    Attributes:
        data: a Transition with ``obs``/``next_obs`` *without* ``pixels``; leaves
            ``[C_T, E, ...]``.
        frame_index: int32[C_T, E], absolute frame index of obs_t's newest frame.
        history: uint8[C_T, E], ``min(steps since the episode start, k - 1)`` of obs_t.
        frames: uint8[E, F, H, W, 3], the frame rings.
        head: int32[E], absolute index where the next obs's newest frame goes.
        since: int32[E], ``history`` of the next obs.
        insert_position: int32[], the next time row to write.
        size: int32[], stored transitions (filled rows x E, ``<= C_T E``).
        frame_overflow: bool[], sticky: frames of live transitions were overwritten
            (episodes shorter than ``min_episode_length``).
    """

    data: Any
    frame_index: jax.Array
    history: jax.Array
    frames: jax.Array
    head: jax.Array
    since: jax.Array
    insert_position: jax.Array
    size: jax.Array
    frame_overflow: jax.Array


class PixelReplay(NamedTuple):
    """Pure functions of a pixel buffer (the :class:`jaxsafe.replay.Replay` API plus reads).

    Attributes:
        init: ``() -> PixelReplayState`` (empty).
        add: ``(state, transitions [E, ...]) -> state``; one env step of all E envs.
        sample: ``(state, key, batch_size) -> transitions [B, ...]``, stacks rebuilt;
            uniform with replacement over the stored transitions.
        can_sample: ``(state, batch_size) -> bool[]``.
        gather: ``(state, indices int[B]) -> transitions [B, ...]``; flat index
            ``row * E + env``. The only reader (``sample`` uses it).
        capacity: transitions kept, ``C_T * E``.
        nbytes: bytes of one buffer.
        frame_slots: ``F``, frame slots per env.
        num_envs: ``E``.
        frame_stack: ``k``.
    """

    init: Callable[[], PixelReplayState]
    add: Callable[[PixelReplayState, Transition], PixelReplayState]
    sample: Callable[[PixelReplayState, PRNGKey, int], Transition]
    can_sample: Callable[[PixelReplayState, int], jax.Array]
    gather: Callable[[PixelReplayState, jax.Array], Transition]
    capacity: int
    nbytes: int
    frame_slots: int
    num_envs: int
    frame_stack: int


def _split_example(example: Transition):
    """(pixel spec [H, W, 3k], example without pixels) of an unbatched transition."""
    if not isinstance(example.obs, dict) or PIXELS_KEY not in example.obs:
        raise ValueError(
            f"the pixel replay needs obs dicts with a {PIXELS_KEY!r} entry, got "
            f"{type(example.obs).__name__}"
        )
    spec = _leaf_spec(example.obs[PIXELS_KEY])
    next_spec = _leaf_spec(example.next_obs[PIXELS_KEY])
    if spec != next_spec:
        raise ValueError(f"obs/next_obs pixels differ: {spec} vs {next_spec}")
    if len(spec.shape) != 3 or spec.shape[-1] % FRAME_CHANNELS or spec.dtype != np.uint8:
        raise ValueError(
            f"obs[{PIXELS_KEY!r}] must be uint8[H, W, 3k] (channels-last stack), got "
            f"{spec.dtype}{list(spec.shape)}"
        )
    rest = example._replace(
        obs={k: v for k, v in example.obs.items() if k != PIXELS_KEY},
        next_obs={k: v for k, v in example.next_obs.items() if k != PIXELS_KEY},
    )
    return spec, jax.tree.map(_leaf_spec, rest)


def frame_slots(rows: int, frame_stack: int, min_episode_length: int) -> int:
    """``F = C_T + ceil(C_T / L) + k``: frame slots per env (module docstring)."""
    return rows + math.ceil(rows / min_episode_length) + frame_stack


def pixel_replay_bytes(
    capacity: int, example: Transition, *, num_envs: int = 1, min_episode_length: int = 1
) -> dict[str, float]:
    """Bytes of a :func:`make_pixel_replay` buffer, and per transition.

    Args:
        capacity: requested transitions (rounded down to a multiple of ``num_envs``).
        example: one unbatched pixel transition (arrays or ShapeDtypeStructs).
        num_envs: ``E``.
        min_episode_length: ``L``.

    Returns:
        ``{"total", "per_transition", "frames", "other_per_transition", "capacity",
        "frame_slots"}`` (bytes, except the last two).
    """
    spec, rest = _split_example(example)
    rows = int(capacity) // int(num_envs)
    k = spec.shape[-1] // FRAME_CHANNELS
    frame = int(np.prod(spec.shape[:2])) * FRAME_CHANNELS
    slots = frame_slots(rows, k, min_episode_length)
    other = sum(
        int(np.prod(s.shape, dtype=np.int64)) * s.dtype.itemsize for s in jax.tree.leaves(rest)
    )
    other += 4 + 1  # frame_index int32, history uint8
    frames = num_envs * slots * frame
    total = frames + rows * num_envs * other + num_envs * 8 + 16
    stored = max(rows * num_envs, 1)
    return {
        "total": float(total),
        "per_transition": total / stored,
        "frames": float(frames),
        "other_per_transition": float(other),
        "capacity": float(rows * num_envs),
        "frame_slots": float(slots),
    }


def check_pixel_replay_memory(
    nbytes: int, per_transition: float, capacity: int, *, num_buffers: int = 1
) -> int:
    """Raises ValueError if ``num_buffers`` buffers of ``nbytes`` do not fit (NOT jittable)."""
    needed = num_buffers * nbytes
    free, where = free_device_memory()
    if free is not None and needed > free:
        fitting = int(free // max(per_transition * num_buffers, 1))
        raise ValueError(
            f"pixel replay buffer does not fit: it needs {_gib(needed)} ({num_buffers} "
            f"buffer(s) x capacity {capacity} x {per_transition:.0f} bytes per transition, "
            f"frames stored once), but {where} has only {_gib(free)} free. Lower "
            f"--replay-capacity (at most ~{fitting} here, less to leave room for the "
            f"networks and renderer), run fewer seeds per device, or use smaller images. "
            f"Pass check_memory=False to skip this check."
        )
    return needed


def make_pixel_replay(
    capacity: int,
    example: Transition,
    *,
    num_envs: int,
    min_episode_length: int = 1,
    check_memory: bool = True,
    num_buffers: int = 1,
) -> PixelReplay:
    """Builds a pixel buffer that stores each frame once (module docstring).

    Args:
        capacity: transitions to keep; rounded down to a multiple of ``num_envs``.
        example: one unbatched transition; ``obs``/``next_obs`` are dicts with
            ``pixels`` uint8[H, W, 3k] (other entries are stored as they are).
        num_envs: ``E``, the envs of every ``add``.
        min_episode_length: ``L``, the shortest episode the envs produce (sizes the frame
            rings; 1 is always safe; the env's time limit if it never terminates early).
        check_memory: raise before allocating if the buffer cannot fit.
        num_buffers: buffers of this shape that will coexist (vmapped seeds).

    Returns:
        A :class:`PixelReplay`.

    Raises:
        ValueError: for bad arguments or a buffer that cannot fit.
    """
    for name, value in (
        ("num_envs", num_envs),
        ("min_episode_length", min_episode_length),
        ("num_buffers", num_buffers),
    ):
        if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 1:
            raise ValueError(f"{name} must be an int >= 1, got {value!r}")
    if isinstance(capacity, bool) or not isinstance(capacity, int | np.integer):
        raise ValueError(f"replay capacity must be an int, got {capacity!r}")
    if capacity < num_envs:
        raise ValueError(f"replay capacity ({capacity}) must be >= num_envs ({num_envs})")
    pixel_spec, rest_specs = _split_example(example)
    height, width, channels = pixel_spec.shape
    k = channels // FRAME_CHANNELS
    num_envs = int(num_envs)
    rows = int(capacity) // num_envs
    slots = frame_slots(rows, k, int(min_episode_length))
    if rows * num_envs > np.iinfo(np.int32).max or slots * num_envs > np.iinfo(np.int32).max:
        raise ValueError(f"replay capacity {capacity} is too large for int32 indices")
    sizes = pixel_replay_bytes(
        capacity, example, num_envs=num_envs, min_episode_length=int(min_episode_length)
    )
    nbytes = int(sizes["total"])
    if check_memory:
        check_pixel_replay_memory(
            nbytes, sizes["per_transition"], rows * num_envs, num_buffers=num_buffers
        )
    rest_leaves, rest_treedef = jax.tree.flatten(rest_specs)
    env_ids = jnp.arange(num_envs, dtype=jnp.int32)
    offsets = jnp.arange(k - 1, -1, -1, dtype=jnp.int32)  # oldest first

    def init() -> PixelReplayState:
        """Empty buffer (zeros)."""
        data = jax.tree.map(lambda s: jnp.zeros((rows, num_envs) + s.shape, s.dtype), rest_specs)
        return PixelReplayState(
            data=data,
            frame_index=jnp.zeros((rows, num_envs), jnp.int32),
            history=jnp.zeros((rows, num_envs), jnp.uint8),
            frames=jnp.zeros((num_envs, slots, height, width, FRAME_CHANNELS), jnp.uint8),
            head=jnp.full((num_envs,), k - 1, jnp.int32),
            since=jnp.zeros((num_envs,), jnp.int32),
            insert_position=jnp.zeros((), jnp.int32),
            size=jnp.zeros((), jnp.int32),
            frame_overflow=jnp.zeros((), bool),
        )

    def _split(transitions: Transition):
        obs, next_obs = transitions.obs, transitions.next_obs
        if not isinstance(obs, dict) or PIXELS_KEY not in obs or PIXELS_KEY not in next_obs:
            raise ValueError(f"pixel transitions need obs/next_obs dicts with {PIXELS_KEY!r}")
        pixels, next_pixels = obs[PIXELS_KEY], next_obs[PIXELS_KEY]
        for name, leaf in (("obs", pixels), ("next_obs", next_pixels)):
            if tuple(leaf.shape) != (num_envs,) + pixel_spec.shape or leaf.dtype != jnp.uint8:
                raise ValueError(
                    f"{name}[{PIXELS_KEY!r}]: expected uint8{[num_envs, *pixel_spec.shape]}, "
                    f"got {leaf.dtype}{list(leaf.shape)}"
                )
        rest = transitions._replace(
            obs={k_: v for k_, v in obs.items() if k_ != PIXELS_KEY},
            next_obs={k_: v for k_, v in next_obs.items() if k_ != PIXELS_KEY},
        )
        leaves, treedef = jax.tree.flatten(rest)
        if treedef != rest_treedef:
            raise ValueError(
                f"transition structure {treedef} differs from the buffer's {rest_treedef}"
            )
        for i, (leaf, spec) in enumerate(zip(leaves, rest_leaves, strict=True)):
            if tuple(leaf.shape) != (num_envs,) + spec.shape or np.dtype(leaf.dtype) != spec.dtype:
                raise ValueError(
                    f"leaf {i}: expected {spec.dtype}{[num_envs, *spec.shape]}, got "
                    f"{leaf.dtype}{list(leaf.shape)} (add() takes one step of all E envs)"
                )
        return pixels, next_pixels, rest

    def add(state: PixelReplayState, transitions: Transition) -> PixelReplayState:
        """Stores one env step of all E envs (module docstring for the frame writes).

        Args:
            state: the buffer.
            transitions: leaves ``[E, ...]``; ``obs["pixels"]``/``next_obs["pixels"]``
                uint8[E, H, W, 3k]; the next ``add`` must be the following env step.

        Returns:
            The new buffer.
        """
        pixels, next_pixels, rest = _split(transitions)
        fresh = state.size == 0
        head = state.head
        since = jnp.where(fresh, k - 1, state.since).astype(jnp.int32)
        frames = state.frames
        # An empty buffer: write the obs stack's older frames too (exact stacks on resume).
        for j in range(1, k):
            slot = jnp.where(fresh, (head - j) % slots, slots)  # slots -> dropped
            older = pixels[..., (k - 1 - j) * FRAME_CHANNELS : (k - j) * FRAME_CHANNELS]
            frames = frames.at[env_ids, slot].set(older, mode="drop")
        frames = frames.at[env_ids, head % slots].set(pixels[..., -FRAME_CHANNELS:])
        frames = frames.at[env_ids, (head + 1) % slots].set(next_pixels[..., -FRAME_CHANNELS:])

        row = state.insert_position
        data = jax.tree.map(lambda buf, x: buf.at[row].set(x), state.data, rest)
        frame_index = state.frame_index.at[row].set(head)
        history = state.history.at[row].set(since.astype(jnp.uint8))

        done = jnp.logical_or(transitions.terminated, transitions.truncated).astype(jnp.int32)
        new_head = head + 1 + done
        new_since = jnp.where(done > 0, 0, jnp.minimum(since + 1, k - 1)).astype(jnp.int32)
        new_size = jnp.minimum(state.size + num_envs, rows * num_envs).astype(jnp.int32)
        new_position = ((row + 1) % rows).astype(jnp.int32)
        # The oldest live transition of every env must still find all its frames.
        oldest = jnp.where(new_size >= rows * num_envs, new_position, 0)
        needed_from = frame_index[oldest] - history[oldest].astype(jnp.int32)
        overflow = jnp.any(head + 1 - needed_from >= slots)
        return PixelReplayState(
            data=data,
            frame_index=frame_index,
            history=history,
            frames=frames,
            head=new_head.astype(jnp.int32),
            since=new_since,
            insert_position=new_position,
            size=new_size,
            frame_overflow=jnp.logical_or(state.frame_overflow, overflow),
        )

    def _stack(frames: jax.Array, env: jax.Array, indices: jax.Array) -> jax.Array:
        picked = frames[env[:, None], indices % slots]  # [B, k, H, W, 3]
        picked = jnp.moveaxis(picked, 1, -2)  # [B, H, W, k, 3]
        return picked.reshape(picked.shape[:-2] + (k * FRAME_CHANNELS,))

    def gather(state: PixelReplayState, indices: jax.Array) -> Transition:
        """Transitions at flat indices ``row * E + env``, both stacks rebuilt.

        Shapes: ``int[B] -> leaves [B, ...]`` (pixels uint8[B, H, W, 3k]).
        """
        indices = jnp.asarray(indices, jnp.int32)
        row, env = indices // num_envs, indices % num_envs
        rest = jax.tree.map(lambda leaf: leaf[row, env], state.data)
        newest = state.frame_index[row, env][:, None]
        start = newest - state.history[row, env].astype(jnp.int32)[:, None]
        obs_indices = jnp.maximum(newest - offsets, start)
        next_indices = jnp.maximum(newest + 1 - offsets, start)
        obs = {**rest.obs, PIXELS_KEY: _stack(state.frames, env, obs_indices)}
        next_obs = {**rest.next_obs, PIXELS_KEY: _stack(state.frames, env, next_indices)}
        return rest._replace(obs=obs, next_obs=next_obs)

    def sample(state: PixelReplayState, key: PRNGKey, batch_size: int) -> Transition:
        """Uniform sample with replacement of ``batch_size`` (static) stored transitions."""
        if (
            isinstance(batch_size, bool)
            or not isinstance(batch_size, int | np.integer)
            or batch_size < 1
        ):
            raise ValueError(f"batch_size must be a static int >= 1, got {batch_size!r}")
        high = jnp.maximum(state.size, 1)
        indices = jax.random.randint(key, (int(batch_size),), 0, high, dtype=jnp.int32)
        return gather(state, indices)

    def can_sample(state: PixelReplayState, batch_size: int) -> jax.Array:
        """bool[]: at least ``batch_size`` transitions are stored."""
        return state.size >= batch_size

    return PixelReplay(
        init=init,
        add=add,
        sample=sample,
        can_sample=can_sample,
        gather=gather,
        capacity=rows * num_envs,
        nbytes=nbytes,
        frame_slots=slots,
        num_envs=num_envs,
        frame_stack=k,
    )


__all__ = [
    "PixelReplay",
    "PixelReplayState",
    "check_pixel_replay_memory",
    "frame_slots",
    "make_pixel_replay",
    "pixel_replay_bytes",
]
