"""Orbax checkpoints of the (swept) train state. Host code, NOT jittable.

A checkpoint (``<out>/checkpoints/<env_steps>/``) has two items:

- ``state``: the whole ``TrainState`` (all runs, leading ``S`` axis), saved with
  ``StandardSave``. With ``include_replay=False`` the replay buffer is left out
  (``replay=None``); the caller re-creates an empty buffer on restore.
- ``meta``: JSON with the config, the run table, host-side counters (e.g. the eval
  history) and the **layout**: path, shape and dtype of every saved leaf.

Restoring goes into an abstract target, ``jax.eval_shape`` of the swept ``init``
(STYLE 6). Before orbax reads anything, the saved layout is compared with the target's;
a checkpoint written by another configuration gives a ``CheckpointMismatchError`` that
names the differing leaves and the config fields that differ. One difference is bridged:
a hyper-parameter that the checkpoint lacks because it was written before it became one
(``pr_alpha``) is filled from the run's configured hyper-parameters, with a note.

Default: the buffer **is** included (``TrainConfig.checkpoint_replay=True``), so a resumed
state run is bit-identical to an uninterrupted one; state buffers are small (FetchPush:
~85 MB per agent at 300k transitions). Pixel runs should turn it off (STYLE 6 prefers
excluding buffers by default; jaxsafe deviates for exact resume of state runs).

Crash safety: orbax writes a step into ``<step>.orbax-checkpoint-tmp-<time>/`` and renames
it to ``<step>/`` only when every file is written, and lists only renamed steps, so a
save cut short (kill -9, out of memory) is never picked. A step that still cannot be read
(files truncated by a full disk or a copy cut short, or a directory that jaxsafe did not
write) gives a :class:`CheckpointReadError` naming the step and the file; without an
explicit ``step``, :meth:`Checkpointer.restore` then falls back to the newest readable
older step and says so on stderr.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import sys
import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp

from jaxsafe import distributed, quiet
from jaxsafe.algos.hyperparams import RESUME_VALUES

quiet.silence_orbax_read_only()


class CheckpointMismatchError(ValueError):
    """The checkpoint does not fit the current configuration."""


class CheckpointReadError(ValueError):
    """A checkpoint's files cannot be read (truncated, corrupt, or not written by jaxsafe)."""


def read_problem(error: BaseException) -> str:
    """One line on why reading failed: the file tensorstore names, else the message."""
    text = str(error)
    files = re.findall(r'local file "([^"]+)"', text)
    first = text.strip().splitlines()[0] if text.strip() else type(error).__name__
    if len(first) > 160:
        first = first[:157] + "..."
    if files:
        code = re.match(r"([A-Z_]{4,}):", text.strip())  # tensorstore's status, e.g. DATA_LOSS
        kind = code.group(1) if code else type(error).__name__
        return f"file {files[-1]} cannot be read (truncated or damaged: {kind})"
    return f"{type(error).__name__}: {first}"


def restore_tree(path: str, target: Any, what: str) -> Any:
    """The orbax tree at ``path`` restored into the layout of ``target`` (arrays or
    ShapeDtypeStructs; their shardings are kept), for a folder written with
    ``ocp.StandardCheckpointer``.

    Raises:
        CheckpointReadError: ``what`` (named in the message) cannot be read or does not fit.
    """
    abstract = jax.tree.map(
        lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=getattr(x, "sharding", None)),
        target,
    )
    checkpointer = ocp.StandardCheckpointer()
    try:
        return checkpointer.restore(path, abstract)
    except Exception as error:  # orbax/tensorstore: ValueError, OSError, ...
        raise CheckpointReadError(f"{what}: {read_problem(error)}") from error
    finally:
        checkpointer.close()


def _is_empty(leaf) -> bool:
    return int(np.prod(np.shape(leaf))) == 0


def _drop_empty(tree):
    """Zero-size leaves (e.g. ``mjx.Data.act`` of an actuator-less model) become None:
    orbax refuses to save them; :func:`_fill_empty` recreates them on restore."""
    return jax.tree.map(lambda leaf: None if _is_empty(leaf) else leaf, tree)


def _fill_empty(restored, target, added: dict[str, Any] | None = None):
    """``target``'s tree from the ``restored`` leaves: zeros for the empty leaves, and the
    leaves at the paths of ``added`` (which the checkpoint lacks) from its values."""
    added = added or {}
    flat, treedef = jax.tree_util.tree_flatten_with_path(target)
    stored = iter(jax.tree.leaves(restored))
    filled = []
    for path, leaf in flat:
        key = jax.tree_util.keystr(path)
        if key in added:
            filled.append(added[key])
        elif _is_empty(leaf):
            filled.append(jnp.zeros(leaf.shape, leaf.dtype))
        else:
            filled.append(next(stored))
    return jax.tree.unflatten(treedef, filled)


def _added_hparams(saved: dict[str, list], current: dict[str, list], hparams: Any) -> dict:
    """Target (layout ``current``) hyper-parameters that a checkpoint of layout ``saved``
    lacks (written before they were ones), with their values in ``hparams`` (those of
    ``RESUME_VALUES``: that value)."""
    if hparams is None:
        return {}
    values = {
        ".hparams" + jax.tree_util.keystr(path): leaf
        for path, leaf in jax.tree_util.tree_flatten_with_path(hparams)[0]
    }
    added = {path: values[path] for path in values if path in current and path not in saved}
    for path, leaf in added.items():
        name = path.removeprefix(".hparams.")
        if name in RESUME_VALUES:
            added[path] = jnp.full_like(leaf, RESUME_VALUES[name])
    return added


# The PID multiplier's memory (LagrangeState.integral, .cost_ema) came after checkpoints
# that hold only the multiplier: their integral is that multiplier (with zero gains the
# controller is the old projected ascent) and their cost average starts at 0.
_LAGRANGE_MEMORY = (".lagrange.integral", ".lagrange.cost_ema")


def _added_lagrange_memory(saved: dict[str, list], current: dict[str, list]) -> dict:
    """Target (layout ``current``) paths of the multiplier's memory that a checkpoint with
    the multiplier alone lacks, with zeros (the integral is set after the restore)."""
    added = {}
    for path, (shape, dtype) in current.items():
        for suffix in _LAGRANGE_MEMORY:
            multiplier = path.removesuffix(suffix) + ".lagrange.multiplier"
            if path.endswith(suffix) and path not in saved and multiplier in saved:
                added[path] = jnp.zeros(shape, dtype)
    return added


def _integral_from_multiplier(state, added: dict[str, Any]):
    """``state`` with each added ``.lagrange.integral`` set to its restored multiplier."""
    integrals = {path for path in added if path.endswith(_LAGRANGE_MEMORY[0])}
    if not integrals:
        return state
    flat = {
        jax.tree_util.keystr(path): leaf
        for path, leaf in jax.tree_util.tree_flatten_with_path(state)[0]
    }

    def fill(path, leaf):
        key = jax.tree_util.keystr(path)
        if key in integrals:
            return flat[key.removesuffix(_LAGRANGE_MEMORY[0]) + ".lagrange.multiplier"]
        return leaf

    return jax.tree_util.tree_map_with_path(fill, state)


def _placed(target):
    """``target`` with this process's first device for leaves that name no sharding (a
    checkpoint saved by several processes names theirs, which orbax would refuse)."""
    device = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])

    def place(leaf):
        if isinstance(leaf, jax.ShapeDtypeStruct) and leaf.sharding is None:
            return jax.ShapeDtypeStruct(leaf.shape, leaf.dtype, sharding=device)
        return leaf

    return jax.tree.map(place, target)


def layout(tree: Any) -> dict[str, list]:
    """``{path: [shape, dtype]}`` of every leaf (arrays or ShapeDtypeStructs)."""
    flat, _ = jax.tree_util.tree_flatten_with_path(tree)
    return {
        jax.tree_util.keystr(path): [list(np.shape(leaf)), str(np.dtype(leaf.dtype))]
        for path, leaf in flat
    }


def _diff_layouts(saved: dict[str, list], target: dict[str, list], limit: int = 8) -> list[str]:
    problems = []
    for path in sorted(set(saved) | set(target)):
        if path not in target:
            problems.append(f"{path}: in the checkpoint but not in the current state")
        elif path not in saved:
            problems.append(f"{path}: in the current state but not in the checkpoint")
        elif saved[path] != target[path]:
            problems.append(
                f"{path}: checkpoint shape/dtype {saved[path]} vs current {target[path]}"
            )
    if len(problems) > limit:
        problems = problems[:limit] + [f"... and {len(problems) - limit} more"]
    return problems


def _diff_configs(saved: dict, current: dict, prefix: str = "") -> list[str]:
    differences = []
    for key in sorted(set(saved) | set(current)):
        a, b = saved.get(key), current.get(key)
        if isinstance(a, dict) and isinstance(b, dict):
            differences += _diff_configs(a, b, f"{prefix}{key}.")
        elif a != b:
            differences.append(f"{prefix}{key}: checkpoint {a!r} vs current {b!r}")
    return differences


class Checkpointer:
    """Saves/restores ``TrainState`` pytrees under ``directory`` (host only).

    Args:
        directory: checkpoint root (created if missing).
        max_to_keep: checkpoints kept (oldest deleted first).
        include_replay: save the replay buffer with the state.
        read_only: only read (evaluation): the directory is not created.
        background: :meth:`save` returns once the arrays are copied to host memory and
            writes the files in a background thread (orbax's async checkpointing), so the
            next chunk computes while they are written. The state may then be donated or
            deleted; every read of the directory (and the next save, and :meth:`close`)
            waits for the write first, and a write cut short leaves only orbax's
            temporary directory, which no step lists.
    """

    def __init__(
        self,
        directory: str,
        *,
        max_to_keep: int = 2,
        include_replay: bool = True,
        read_only: bool = False,
        background: bool = False,
    ):
        self.directory = os.path.abspath(directory)
        self.include_replay = include_replay
        self.background = background and not read_only
        self.restored_step: int | None = None
        self.unreadable_steps: list[int] = []
        self._manager = ocp.CheckpointManager(
            self.directory,
            options=ocp.CheckpointManagerOptions(
                max_to_keep=None if read_only else max_to_keep,  # (orbax warns otherwise)
                save_interval_steps=0 if read_only else 1,
                create=not read_only,
                read_only=read_only,
                enable_async_checkpointing=self.background,
            ),
            item_names=("state", "meta"),
        )

    def _strip(self, state):
        return state if self.include_replay else state.replace(replay=None)

    def latest_step(self) -> int | None:
        self.wait()
        return self._manager.latest_step()

    def all_steps(self) -> list[int]:
        self.wait()
        return list(self._manager.all_steps())

    def wait(self) -> None:
        """Returns once the latest save is on disk (at once without a background save)."""
        self._manager.wait_until_finished()

    def save(self, step: int, state, meta: dict[str, Any]) -> None:
        """Writes checkpoint ``step``; ``meta`` must be JSON-serialisable. Blocking, or
        with ``background`` until the arrays are on the host (:meth:`wait` for the files)."""
        state = self._strip(state)
        # A copy: the background write must not see later changes of the caller's dicts.
        meta = json.loads(json.dumps(meta))
        meta |= {"layout": layout(state), "include_replay": self.include_replay}
        self._manager.save(
            int(step),
            args=ocp.args.Composite(
                state=ocp.args.StandardSave(_drop_empty(state)), meta=ocp.args.JsonSave(meta)
            ),
            force=True,
        )
        if not self.background:
            self._manager.wait_until_finished()

    def step_path(self, step: int) -> str:
        """The directory of checkpoint ``step``."""
        return os.path.join(self.directory, str(int(step)))

    def read_meta(self, step: int | None = None) -> dict[str, Any]:
        """The JSON metadata of checkpoint ``step`` (default: latest).

        Raises:
            FileNotFoundError: no checkpoint (at ``step``).
            CheckpointReadError: the metadata cannot be read or was not written by jaxsafe.
        """
        step = self._resolve(step)
        try:
            restored = self._manager.restore(
                step, args=ocp.args.Composite(meta=ocp.args.JsonRestore())
            )
            meta = restored["meta"]
        except Exception as error:  # orbax raises several types for damaged files
            raise CheckpointReadError(
                f"checkpoint step {step} ({self.step_path(step)}): metadata {read_problem(error)}"
            ) from error
        if not isinstance(meta, dict) or "layout" not in meta:
            raise CheckpointReadError(
                f"checkpoint step {step} ({self.step_path(step)}) was not written by "
                "jaxsafe (its meta item has no layout)"
            )
        return dict(meta)

    def _resolve(self, step: int | None) -> int:
        available = self.all_steps()
        if step is None:
            if not available:
                raise FileNotFoundError(f"no checkpoint in {self.directory}")
            return max(available)
        if int(step) not in available:
            raise FileNotFoundError(
                f"no checkpoint at step {step} in {self.directory}; "
                f"available steps: {sorted(available) or 'none'}"
            )
        return int(step)

    def restore(
        self,
        target,
        step: int | None = None,
        *,
        config: dict | None = None,
        skip_replay: bool = False,
        hparams: Any = None,
    ):
        """Restores into ``target`` (an abstract ``TrainState``, e.g. from ``eval_shape``).

        Without ``step``, the newest checkpoint is read; if its files cannot be read, a
        note naming it goes to stderr and the next older one is tried. The step read is
        ``self.restored_step`` afterwards, the steps skipped ``self.unreadable_steps``.

        Args:
            target: pytree of ``jax.ShapeDtypeStruct`` with the current layout.
            step: checkpoint step (default: the newest readable one).
            config: the current config dict, used to explain a mismatch.
            skip_replay: do not read (or allocate) the replay buffer even if the
                checkpoint has one (evaluation); ``state.replay`` is then None.
            hparams: the run's hyper-parameters (``TrainState.hparams``, concrete). A
                hyper-parameter that a checkpoint written before it became one lacks
                (``pr_alpha``, once a static teacher option) takes its value from here,
                with a note; without ``hparams`` the checkpoint does not match.

        Returns:
            ``(state, meta)``; ``state.replay`` is None if the checkpoint has no buffer
            or ``skip_replay`` is set.

        Raises:
            CheckpointMismatchError: the saved layout differs from ``target``'s.
            CheckpointReadError: no checkpoint (or not ``step``) can be read.
            FileNotFoundError: no checkpoint (at ``step``).
        """
        candidates = (
            [self._resolve(step)]
            if step is not None
            else sorted(self.all_steps(), reverse=True) or [self._resolve(None)]
        )
        problems: list[str] = []
        self.unreadable_steps = []
        for candidate in candidates:
            try:
                result = self._restore_step(target, candidate, config, skip_replay, hparams)
            except CheckpointReadError as error:
                problems.append(str(error))
                self.unreadable_steps.append(candidate)
                if step is None and candidate != candidates[-1]:
                    print(f"warning: {error}; trying the next older checkpoint", file=sys.stderr)
                continue
            if problems:
                print(
                    f"warning: using checkpoint step {candidate}, the newest readable one "
                    f"(skipped: {', '.join(map(str, self.unreadable_steps))})",
                    file=sys.stderr,
                )
            self.restored_step = candidate
            return result
        if len(problems) == 1:
            raise CheckpointReadError(problems[0])
        raise CheckpointReadError(
            f"no checkpoint in {self.directory} can be read:\n  " + "\n  ".join(problems)
        )

    def _restore_step(
        self, target, step: int, config: dict | None, skip_replay: bool, hparams: Any
    ):
        meta = self.read_meta(step)
        target = target if meta.get("include_replay", True) else target.replace(replay=None)
        saved = meta.get("layout", {})
        current = layout(target)
        added = _added_hparams(saved, current, hparams)
        memory = _added_lagrange_memory(saved, current)
        added.update(memory)
        problems = _diff_layouts(saved, {k: v for k, v in current.items() if k not in added})
        if problems:
            message = [f"checkpoint {self.step_path(step)} does not match the current setup:"]
            message += [f"  {p}" for p in problems]
            if config is not None and "config" in meta:
                differences = _diff_configs(meta["config"], config)
                if differences:
                    message.append("config fields that differ:")
                    message += [f"  {d}" for d in differences]
            raise CheckpointMismatchError("\n".join(message))
        new_hparams = [p.removeprefix(".hparams.") for p in added if p not in memory]
        if new_hparams:
            kept = [f"{n}={RESUME_VALUES[n]:g}" for n in new_hparams if n in RESUME_VALUES]
            print(
                f"note: checkpoint {self.step_path(step)} was written before "
                f"{', '.join(new_hparams)} became a hyper-parameter; it takes the run's "
                "configured value"
                + (f", except {', '.join(kept)}, what the run computed" if kept else ""),
                file=sys.stderr,
            )
        if memory:
            print(
                f"note: checkpoint {self.step_path(step)} was written before the PID "
                "multiplier; its integral starts at the saved multiplier, its cost average "
                "at 0",
                file=sys.stderr,
            )
        try:
            if skip_replay and target.replay is not None:
                return self._restore_partial(step, target.replace(replay=None), added), meta
            if added:  # orbax restores a tree with a leaf fewer only partially
                return self._restore_partial(step, target, added), meta
            restored = self._manager.restore(
                step,
                args=ocp.args.Composite(
                    state=ocp.args.StandardRestore(_placed(_drop_empty(target))),
                    meta=ocp.args.JsonRestore(),
                ),
            )
        except Exception as error:  # tensorstore/orbax: ValueError, OSError, ...
            raise CheckpointReadError(
                f"checkpoint step {step} ({self.step_path(step)}): {read_problem(error)}"
            ) from error
        return _fill_empty(restored["state"], target), dict(restored["meta"])

    def set_aside(self, steps: list[int]) -> list[str]:
        """Moves unreadable checkpoints to ``<directory>/unreadable/<step>`` (kept for a
        look, out of the way of the steps a resumed run writes again). Returns the new
        paths."""
        moved = [os.path.join(self.directory, "unreadable", str(int(step))) for step in steps]
        if not moved:
            return []
        if distributed.is_primary():  # every process calls it; process 0 moves the files
            for step, target in zip(steps, moved, strict=True):
                if os.path.exists(target):
                    shutil.rmtree(target)
                os.makedirs(os.path.dirname(target), exist_ok=True)
                os.replace(self.step_path(step), target)
        distributed.barrier("jaxsafe_unreadable_checkpoints_moved")
        self._manager.reload()
        return moved

    def _restore_partial(self, step: int, target, added: dict[str, Any]):
        """Partial restore of ``target`` without the leaves at ``added``'s paths (and without
        the buffer, if ``target`` has none), through a fresh read-only manager: orbax picks
        the item handler from the first call's arguments."""
        default = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])
        item = jax.tree_util.tree_map_with_path(  # None: the leaves the checkpoint lacks
            lambda path, leaf: None if jax.tree_util.keystr(path) in added else leaf, target
        )
        item = _drop_empty(item)
        restore_args = jax.tree.map(
            lambda leaf: ocp.ArrayRestoreArgs(
                global_shape=leaf.shape,
                dtype=leaf.dtype,
                sharding=getattr(leaf, "sharding", None) or default,
            ),
            item,
        )
        reader = ocp.CheckpointManager(
            self.directory,
            options=ocp.CheckpointManagerOptions(
                read_only=True, create=False, save_interval_steps=0
            ),
            item_names=("state",),
        )
        try:
            restored = reader.restore(
                step,
                args=ocp.args.Composite(
                    state=ocp.args.PyTreeRestore(
                        item=item, restore_args=restore_args, partial_restore=True
                    )
                ),
            )
        finally:
            reader.close()
        return _integral_from_multiplier(_fill_empty(restored["state"], target, added), added)

    def close(self) -> None:
        self._manager.close()


class SaveSchedule:
    """When the training loop writes a checkpoint (host bookkeeping, between chunks).

    A checkpoint is due after a chunk that reached a multiple of ``interval`` env steps,
    that ran a periodic evaluation (with ``at_eval``), or when ``minutes`` of wall-clock
    time have passed since the last checkpoint (or the start).

    Args:
        env_steps: the env steps at the start (0, or a resumed run's step).
        interval: env steps between checkpoints (0: none by steps).
        at_eval: a checkpoint after every periodic evaluation.
        minutes: wall-clock minutes between checkpoints (0: none by time).
        clock: seconds now (monotonic), for tests.
    """

    def __init__(self, env_steps: int, *, interval: int, at_eval: bool, minutes: float, clock=None):
        self.interval, self.at_eval, self.seconds = interval, at_eval, 60.0 * minutes
        self._clock = clock or time.monotonic
        self.saved(env_steps)

    def _next_multiple(self, env_steps: int) -> float:
        if self.interval <= 0:
            return float("inf")
        return (env_steps // self.interval + 1) * self.interval

    def due(self, env_steps: int, evaluated: bool) -> bool:
        """Whether the chunk that reached ``env_steps`` (and ran a periodic evaluation
        if ``evaluated``) should be followed by a checkpoint."""
        by_time = self.seconds > 0 and self._clock() >= self._last + self.seconds
        return env_steps >= self._next_step or (evaluated and self.at_eval) or by_time

    def saved(self, env_steps: int) -> None:
        """Notes a checkpoint at ``env_steps`` (now)."""
        self._next_step = self._next_multiple(env_steps)
        self._last = self._clock()
