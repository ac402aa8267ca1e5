"""The seed / hyper-parameter axis ``S``: added here and nowhere else (STYLE 4).

A run table is ``seeds x grid`` flattened seed-major (run ``r = seed_index * G +
grid_index``); every run gets the key ``PRNGKey(seed)`` (``TrainConfig.run_seeds``) (runs with
the same seed index share it: common random numbers across the grid) and its own
hyper-parameters. With ``--sweep.cost`` the grid is ``cost modes x hyper-parameter grid``
(cost the slowest axis, ``grid_index = cost_index * G_h + h``; with ``--sweep.zip`` the
lists are paired instead, :func:`grid_points`); the agent then runs its
``per_run`` cost mode, and each run's mode enters as the traced hyper-parameters of
``AlgoSpec.cost_mode_hyperparams`` (for the state and pixel agents:
``jaxsafe.algos.hyperparams.COST_MODE_HYPERPARAMS``). :func:`make_sweep` wraps ``init``/``train_chunk`` of
:mod:`jaxsafe.loop` in ``jax.vmap`` over ``S`` and ``jax.jit`` (train state donated);
with ``run_map="sequential"`` (``--run-map``) the chunk is a loop over the runs instead
(:func:`sequential_chunk`: each run's unbatched chunk in turn, on the same stacked state).

Shared leaves: ``TrainState.iteration`` and ``TrainState.env_steps`` are identical for
all runs and stay *unbatched* (``in_axes``/``out_axes`` None), which keeps the
iteration-dependent schedule a real ``lax.cond``/``switch`` under the vmap.

Several devices (``make_sweep(..., devices=...)``, ``--devices`` of the CLIs): the runs
are independent, so the ``S`` axis is split evenly over a one-axis mesh (``"runs"``) with
``jax.shard_map``: every device runs the same vmapped program on its ``S / D`` runs, with
no communication; the shared counters are replicated. Run ``r`` computes exactly what it
computes on one device (``tests/test_multi_device.py``).

Several processes (:mod:`jaxsafe.distributed`, e.g. one per host): the mesh holds every
process's devices (:func:`run_devices`), each process runs the chunks of the runs on its
own devices, and the host gathers the per-run metrics from all of them between chunks
(:func:`per_run_metrics`).
"""

from __future__ import annotations

import dataclasses
import itertools
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, SingleDeviceSharding
from jax.sharding import PartitionSpec as P

from jaxsafe import distributed
from jaxsafe.algos.common import AlgoSpec
from jaxsafe.algos.hyperparams import cost_mode_defaults
from jaxsafe.config import TrainConfig
from jaxsafe.config_checks import RUN_MAPS
from jaxsafe.train_state import TrainState


@dataclasses.dataclass(frozen=True)
class Run:
    """One entry of the run table.

    Attributes:
        index: position on the ``S`` axis.
        seed: the run's seed.
        seed_index: index of the seed (0 .. seeds - 1).
        grid: the swept hyper-parameters of this run (empty without a sweep).
        cost: the run's cost mode (``TrainConfig.agent.cost``, or its entry of ``sweep.cost``).
        cost_swept: the cost mode is a sweep axis (``--sweep.cost``): the program's agent
            runs the ``per_run`` cost mode and ``name`` includes ``cost=<mode>``.
    """

    index: int
    seed: int
    seed_index: int
    grid: dict[str, float]
    cost: str = "none"
    cost_swept: bool = False

    @property
    def name(self) -> str:
        """``seed<seed>[,cost=<mode>][,<hparam>=<value>...]``."""
        parts = [f"seed{self.seed}"]
        if self.cost_swept:
            parts.append(f"cost={self.cost}")
        parts += [f"{k}={v:g}" for k, v in self.grid.items()]
        return ",".join(parts)

    @property
    def setting(self) -> str:
        """The name without the seed: runs with equal settings differ only in the seed."""
        return setting_of(self.name)


def setting_of(run_name: str) -> str:
    """A run name (``Run.name``, as stored in ``config.json``) without its seed."""
    return run_name.partition(",")[2]


def grid_points(config: TrainConfig) -> list[tuple[str, dict[str, float]]]:
    """The settings of one seed, in run order: ``(cost mode, swept values)`` each.

    Crossed (the default): cost modes x the product of the hyper-parameter lists, cost the
    slowest axis. With ``--sweep.zip``: entry i of every list is setting i (the lengths are
    checked by :func:`jaxsafe.config_checks.validate_flat`).
    """
    axes = config.sweep.axes()
    names = list(axes)
    swept = bool(config.sweep.cost)
    if config.sweep.zip:
        length = len(config.sweep.cost) if swept else len(next(iter(axes.values())))
        costs = config.sweep.cost if swept else (config.agent.cost,) * length
        columns = list(zip(*axes.values(), strict=True)) if axes else [()] * length
        return [
            (cost, dict(zip(names, values, strict=True)))
            for cost, values in zip(costs, columns, strict=True)
        ]
    grid = [dict(zip(names, values, strict=True)) for values in itertools.product(*axes.values())]
    costs = config.sweep.cost if swept else (config.agent.cost,)
    return [(cost, point) for cost in costs for point in grid]


def make_runs(config: TrainConfig) -> list[Run]:
    """The run table of ``config`` (seeds x settings of :func:`grid_points`, seed-major)."""
    swept = bool(config.sweep.cost)
    runs = []
    for seed_index, seed in enumerate(config.run_seeds):
        for cost, point in grid_points(config):
            runs.append(Run(len(runs), seed, seed_index, point, cost, swept))
    return runs


def make_run_hyperparams(config: TrainConfig, runs: list[Run], spec: AlgoSpec):
    """Stacked traced hyper-parameters ``[S]`` (float32, not weak-typed).

    A run's values are, by precedence: its cost mode's fixed values (swept cost only),
    its grid point (which may repeat a fixed value, not change it), ``config.hparams``,
    its cost mode's defaults
    (:data:`jaxsafe.algos.hyperparams.COST_MODE_DEFAULTS`), the agent's defaults.

    Args:
        config: gives the base values (``config.hparams``).
        runs: the run table.
        spec: the algorithm (:func:`jaxsafe.algos.registry.get_algo`):
            ``spec.make_hyperparams(**overrides)`` and, for runs with a swept cost mode,
            ``spec.cost_mode_hyperparams``.

    Raises:
        ValueError: the agent cannot train several cost modes in one program, or the grid
            sweeps a hyper-parameter that a run's cost mode fixes (the run would not have
            the value its name says).
    """
    cost_mode_hyperparams = spec.cost_mode_hyperparams
    if any(run.cost_swept for run in runs) and cost_mode_hyperparams is None:
        raise ValueError(
            f"--sweep.cost {' '.join(config.sweep.cost)}: algo {config.agent.algo!r} cannot train "
            "several cost modes in one program (see jaxsafe.algos.registry.check_cost_modes)"
        )
    per_run = []
    for run in runs:
        values = {**cost_mode_defaults(run.cost), **config.hparams.overrides(), **run.grid}
        if run.cost_swept:
            fixed = cost_mode_hyperparams(run.cost)
            clash = sorted(k for k in set(run.grid) & set(fixed) if run.grid[k] != fixed[k])
            if clash:
                raise ValueError(
                    f"--sweep.{clash[0].replace('_', '-')} cannot be combined with "
                    f"--sweep.cost {run.cost}: that cost mode fixes {clash} "
                    f"({', '.join(f'{k}={fixed[k]:g}' for k in clash)}); sweep it in a "
                    "separate program or leave that mode out"
                )
            values |= fixed
        per_run.append(spec.make_hyperparams(**values))
    return jax.tree.map(lambda *xs: jnp.asarray(np.stack([np.asarray(x) for x in xs])), *per_run)


def run_keys(runs: list[Run]) -> jax.Array:
    """uint32[S, 2]: ``PRNGKey(run.seed)`` per run."""
    return jnp.stack([jax.random.PRNGKey(run.seed) for run in runs])


def state_axes(batched: Any = 0) -> TrainState:
    """The vmap axis spec of a :class:`TrainState`: S on all leaves except the counters."""
    return TrainState(
        agent=batched,
        env=batched,
        replay=batched,
        hparams=batched,
        key=batched,
        iteration=None,
        env_steps=None,
        episodes=batched,
        teacher=batched,  # per run: its envs' alphas (and a copy of the ensemble)
    )


RUN_AXIS = "runs"
"""Name of the mesh axis that the runs are split over."""


def local_devices(count: int = 1) -> list[jax.Device]:
    """The first ``count`` local devices of the default backend (0: all of them).

    Raises:
        ValueError: ``count`` is negative or more than the machine has.
    """
    available = jax.local_devices()
    if isinstance(count, bool) or not isinstance(count, int) or count < 0:
        raise ValueError(f"devices must be an int >= 0 (0: all), got {count!r}")
    if count > len(available):
        raise ValueError(
            f"devices={count}, but this machine has {len(available)} "
            f"{available[0].platform} device(s); choose 1..{len(available)} (0: all)"
        )
    return available if count == 0 else available[:count]


def run_devices(count: int = 1) -> list[jax.Device]:
    """The devices the runs are split over: every process's first ``count`` (0: all).

    One process (the usual case): :func:`local_devices` of ``count``. Several processes
    (:mod:`jaxsafe.distributed`): process 0's first ``count`` devices, then process 1's,
    ... (each in id order), the same list on every process; run blocks are placed on
    them in this order, so process ``p`` holds a contiguous block of runs.

    Raises:
        ValueError: ``count`` is negative or more than a process has.
    """
    if jax.process_count() == 1:
        return local_devices(count)
    local_devices(count)  # this process has them (same message as one process)
    per_process: dict[int, list[jax.Device]] = {}
    for device in sorted(jax.devices(), key=lambda d: d.id):
        per_process.setdefault(device.process_index, []).append(device)
    owner = min(per_process, key=lambda p: len(per_process[p]))
    if count > len(per_process[owner]):
        raise ValueError(
            f"devices={count} per process, but process {owner} has "
            f"{len(per_process[owner])} device(s); choose 1..{len(per_process[owner])} (0: all)"
        )
    return [d for p in sorted(per_process) for d in per_process[p][: count or None]]


def devices_for_runs(count: int, num_runs: int, *, local: bool = False) -> list[jax.Device]:
    """:func:`run_devices` of ``count`` after checking that ``num_runs`` split evenly.

    ``local``: this process's devices only (:func:`local_devices`), e.g. for a program
    that every process runs whole (a teacher's restore).
    """
    devices = local_devices(count) if local else run_devices(count)
    check_run_split(num_runs, len(devices))
    return devices


def check_run_split(num_runs: int, num_devices: int) -> None:
    """Raises if ``num_runs`` runs cannot be split evenly over ``num_devices`` devices."""
    if num_runs % num_devices:
        divisors = [d for d in range(1, num_runs + 1) if num_runs % d == 0]
        where = f" of {jax.process_count()} processes" if jax.process_count() > 1 else ""
        raise ValueError(
            f"{num_runs} run(s) cannot be split evenly over {num_devices} devices{where}; use a "
            f"number of devices that divides {num_runs} ({divisors}) or change "
            "--seeds/--sweep.* so that the run count is a multiple of the devices"
        )


def state_specs() -> TrainState:
    """The mesh partition of a swept :class:`TrainState`: runs split, counters replicated."""
    runs, shared = P(RUN_AXIS), P()
    return TrainState(
        agent=runs,
        env=runs,
        replay=runs,
        hparams=runs,
        key=runs,
        iteration=shared,
        env_steps=shared,
        episodes=runs,
        teacher=runs,
    )


class Sweep(NamedTuple):
    """Compiled functions over all runs.

    Attributes:
        init: ``(keys uint32[S, 2], hparams [S]) -> TrainState[S]`` (jitted).
        train_chunk: ``TrainState[S] -> (TrainState[S], metrics {k: [S]})`` (jitted, the
            state is donated: do not reuse the argument).
        abstract_state: ``(keys, hparams) -> TrainState`` of ShapeDtypeStructs (with their
            shardings on several devices), the restore target of a checkpoint.
        place: ``TrainState[S] -> TrainState[S]`` on the program's devices (e.g. after a
            restore or after replacing a field with a host-made value).
        map_runs: ``f -> jitted vmap(f)`` over the leading (run) axis of every argument
            and output, split over the devices like the state when that axis divides
            evenly (e.g. the evaluation of all runs), else left to XLA's partitioner.
    """

    init: Callable
    train_chunk: Callable
    abstract_state: Callable
    place: Callable
    map_runs: Callable


def _rows_and_counters(state: TrainState) -> tuple[TrainState, dict[str, Any]]:
    """``state`` without its shared counters (the per-run rows), and the counters."""
    counters = {"iteration": state.iteration, "env_steps": state.env_steps}
    return state.replace(iteration=None, env_steps=None), counters


def sequential_chunk(train_chunk: Callable) -> Callable:
    """``train_chunk`` of every run in turn: ``TrainState[S] -> (TrainState[S], metrics [S])``.

    The stacked state is the carry of a ``lax.scan`` over the run indices; step ``i``
    reads run ``i``'s rows (with the shared counters), runs the unbatched chunk and writes
    the rows back in place; the scan stacks the metrics. Run ``i`` computes what the
    single-agent program computes (no operation is batched over runs), so its numbers
    agree with the vmapped program's up to float rounding. The counters advance as in
    every run (they are shared).
    """

    def chunk_all(state: TrainState):
        stacked, counters = _rows_and_counters(state)

        def body(stacked, i):
            run = jax.tree.map(lambda x: jax.lax.dynamic_index_in_dim(x, i, 0, False), stacked)
            new, metrics = train_chunk(run.replace(**counters))
            rows, _ = _rows_and_counters(new)
            stacked = jax.tree.map(
                lambda all_rows, row: jax.lax.dynamic_update_index_in_dim(all_rows, row, i, 0),
                stacked,
                rows,
            )
            return stacked, (metrics, {k: getattr(new, k) for k in counters})

        num_runs = jax.tree.leaves(stacked)[0].shape[0]
        stacked, (metrics, shared) = jax.lax.scan(body, stacked, jnp.arange(num_runs))
        return stacked.replace(**jax.tree.map(lambda x: x[-1], shared)), metrics

    return chunk_all


def sequential_map(fn: Callable) -> Callable:
    """``fn`` over the leading (run) axis of every argument, one run after another."""
    return lambda *args: jax.lax.map(lambda one: fn(*one), args)


def _squeeze(tree: Any) -> Any:
    return jax.tree.map(lambda x: x[0], tree)


def _unsqueeze(tree: Any) -> Any:
    return jax.tree.map(lambda x: x[None], tree)


def single_chunk(train_chunk: Callable) -> Callable:
    """``train_chunk`` of the one run of a ``TrainState[1]``: the run axis is squeezed out
    of every leaf but the counters, and put back on the new state and the metrics.

    The program is the single-agent one (no operation batched, no loop over runs); a
    leading axis of size 1 is only a reshape, so the donated state is still updated in
    place. It raises ValueError for a state of several runs.
    """

    def chunk_one(state: TrainState):
        rows, counters = _rows_and_counters(state)
        if _run_sizes(rows) != {1}:
            raise ValueError(
                f"run_map 'single' maps one run per device; got run axes of {_run_sizes(rows)}"
            )
        new, metrics = train_chunk(_squeeze(rows).replace(**counters))
        rows, counters = _rows_and_counters(new)
        return _unsqueeze(rows).replace(**counters), _unsqueeze(metrics)

    return chunk_one


def single_map(fn: Callable) -> Callable:
    """``fn`` on the one run of arguments with a leading (run) axis of size 1 (vmapped
    over arguments of several runs, such as a table of several runs' actors)."""

    def mapped(*args):
        if _run_sizes(args) == {1}:
            return _unsqueeze(fn(*_squeeze(args)))
        return jax.vmap(fn)(*args)

    return mapped


def _run_sizes(tree: Any) -> set[int]:
    """The sizes of the leading (run) axis of ``tree``'s leaves."""
    return {int(x.shape[0]) for x in jax.tree.leaves(tree)}


def make_sweep(
    init: Callable,
    train_chunk: Callable,
    *,
    devices: list[jax.Device] | None = None,
    run_map: str = "vmap",
) -> Sweep:
    """vmaps and jits the single-agent ``init``/``train_chunk`` over the ``S`` axis.

    Args:
        init: single-agent ``(key, hparams) -> TrainState``.
        train_chunk: single-agent ``TrainState -> (TrainState, metrics)``.
        devices: split the runs over these devices (:func:`run_devices`, those of every
            process); None or one device: everything on the default device.
        run_map: ``vmap`` (one batched program), ``sequential``: ``train_chunk`` and
            ``map_runs`` go through the runs one at a time (:func:`sequential_chunk`), or
            ``single``: one run per device, the single-agent programs themselves
            (:func:`single_chunk`); ``init`` is vmapped in every case (it runs once).
    """
    if run_map not in RUN_MAPS:
        raise ValueError(f"unknown run_map {run_map!r}; choose one of {list(RUN_MAPS)}")
    axes = state_axes()
    init_many = jax.vmap(init, in_axes=(0, 0), out_axes=axes)
    if run_map == "sequential":
        chunk_many, map_many = sequential_chunk(train_chunk), sequential_map
    elif run_map == "single":
        chunk_many, map_many = single_chunk(train_chunk), single_map
    else:
        chunk_many = jax.vmap(train_chunk, in_axes=(axes,), out_axes=(axes, 0))
        map_many = jax.vmap

    def abstract(keys, hparams):
        return jax.eval_shape(init_many, keys, hparams)

    if devices is None or len(devices) <= 1:
        # The state is committed to its device whether fresh or restored: a checkpoint's
        # arrays come back committed, and a program lowered for uncommitted ones differs
        # (no sharding annotations), so a resumed run missed the compilation cache of its
        # fresh start and compiled again.
        one = SingleDeviceSharding(devices[0] if devices else jax.local_devices()[0])
        return Sweep(
            init=jax.jit(init_many, out_shardings=one),
            train_chunk=jax.jit(chunk_many, donate_argnums=0),
            abstract_state=abstract,
            place=lambda state: jax.device_put(state, one),
            map_runs=lambda fn: jax.jit(map_many(fn)),
        )

    mesh = Mesh(np.asarray(devices), (RUN_AXIS,))
    specs = state_specs()
    # check_vma=False: the loop's lax.cond branches mix constants with per-run values,
    # which the varying-axes check rejects; no value crosses devices (there are no
    # collectives), and the replicated counters depend on no run's data.
    runs = P(RUN_AXIS)

    def per_leaf(make: Callable, tree: Any) -> Any:
        """``make(spec, leaf)`` for every leaf of ``tree`` (a TrainState or its shapes)."""
        return jax.tree.map(
            lambda spec, sub: jax.tree.map(lambda leaf: make(spec, leaf), sub),
            specs,
            tree,
            is_leaf=lambda x: isinstance(x, P),
        )

    def split_check(keys) -> None:
        check_run_split(int(keys.shape[0]), len(devices))

    sharded_init = jax.jit(
        jax.shard_map(
            init_many, mesh=mesh, in_specs=(runs, runs), out_specs=specs, check_vma=False
        )
    )

    def sharding(spec: P, leaf) -> NamedSharding:
        # shard_map returns a zero-size leaf (MJX's actuator activations ``act``,
        # [S, E, 0]) replicated; a restored or placed state matches it, so that fresh,
        # restored and trained states all lower to the one compiled program.
        return NamedSharding(mesh, P() if 0 in leaf.shape else spec)

    def place(state):
        return jax.device_put(state, per_leaf(sharding, state))

    def init_split(keys, hparams):
        split_check(keys)
        return sharded_init(keys, hparams)

    def abstract_split(keys, hparams):
        split_check(keys)
        return per_leaf(
            lambda spec, leaf: jax.ShapeDtypeStruct(
                leaf.shape, leaf.dtype, sharding=sharding(spec, leaf)
            ),
            abstract(keys, hparams),
        )

    def map_runs(fn: Callable) -> Callable:
        split = jax.jit(
            jax.shard_map(
                map_many(fn), mesh=mesh, in_specs=runs, out_specs=runs, check_vma=False
            )
        )
        whole = jax.jit(map_many(fn))  # a subset of the runs that does not split evenly

        def choose(args) -> Callable:
            size = int(jax.tree.leaves(args)[0].shape[0])
            return split if size % len(devices) == 0 else whole

        def mapped(*args):
            return choose(args)(*args)

        mapped.lower = lambda *args: choose(args).lower(*args)  # jaxsafe.precompile
        return mapped

    return Sweep(
        init=init_split,
        train_chunk=jax.jit(
            jax.shard_map(
                chunk_many,
                mesh=mesh,
                in_specs=(specs,),
                out_specs=(specs, runs),
                check_vma=False,
            ),
            donate_argnums=0,
        ),
        abstract_state=abstract_split,
        place=place,
        map_runs=map_runs,
    )


def select_run(state: TrainState, index: int) -> TrainState:
    """Run ``index`` of a swept state, shaped like a single-agent state."""
    axes = state_axes(True)

    def take(batched, subtree):
        if batched is None:
            return subtree
        return jax.tree.map(lambda x: x[index], subtree)

    return jax.tree.map(take, axes, state, is_leaf=lambda x: x is None or x is True)


def per_run_metrics(metrics: dict[str, Any]) -> list[dict[str, float]]:
    """Host: ``{k: [S]}`` -> one ``{k: float}`` per run (gathered from every process)."""
    host = {k: np.asarray(v) for k, v in distributed.to_host(metrics).items()}
    size = len(next(iter(host.values()))) if host else 0
    return [{k: float(v[i]) for k, v in host.items()} for i in range(size)]
