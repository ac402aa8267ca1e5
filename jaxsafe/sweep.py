"""The seed / hyper-parameter axis ``S``: added here and nowhere else (STYLE 4.4).

A run table is ``seeds x grid`` flattened seed-major (run ``r = seed_index * G +
grid_index``); every run gets the key ``PRNGKey(seed)`` (``TrainConfig.run_seeds``) (runs with
the same seed index share it: common random numbers across the grid) and its own
hyper-parameters. With ``--sweep.cost`` the grid is ``cost modes x hyper-parameter grid``
(cost the slowest axis, ``grid_index = cost_index * G_h + h``); the agent then runs its
``per_run`` cost mode, and each run's mode enters as the traced hyper-parameters of
``AlgoSpec.cost_mode_hyperparams`` (for SAC: ``jaxsafe.algos.sac.COST_MODE_HYPERPARAMS``). :func:`make_sweep` wraps ``init``/``train_chunk`` of
:mod:`jaxsafe.loop` in ``jax.vmap`` over ``S`` and ``jax.jit`` (train state donated).

Shared leaves: ``TrainState.iteration`` and ``TrainState.env_steps`` are identical for
all runs and stay *unbatched* (``in_axes``/``out_axes`` None), which keeps the
iteration-dependent schedule a real ``lax.cond``/``switch`` under the vmap.
"""

from __future__ import annotations

import dataclasses
import itertools
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxsafe.config import TrainConfig
from jaxsafe.loop import TrainState


@dataclasses.dataclass(frozen=True)
class Run:
    """One entry of the run table.

    Attributes:
        index: position on the ``S`` axis.
        seed: the run's seed.
        seed_index: index of the seed (0 .. seeds - 1).
        grid: the swept hyper-parameters of this run (empty without a sweep).
        cost: the run's cost mode (``TrainConfig.cost``, or its entry of ``sweep.cost``).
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
        return self.name.partition(",")[2]


def make_runs(config: TrainConfig) -> list[Run]:
    """The run table of ``config`` (seeds x cost modes x grid, seed-major)."""
    axes = config.sweep.axes()
    names = list(axes)
    grid = [dict(zip(names, values, strict=True)) for values in itertools.product(*axes.values())]
    swept = bool(config.sweep.cost)
    costs = config.sweep.cost if swept else (config.cost,)
    runs = []
    for seed_index, seed in enumerate(config.run_seeds):
        for cost in costs:
            for point in grid:
                runs.append(Run(len(runs), seed, seed_index, point, cost, swept))
    return runs


def make_run_hyperparams(
    config: TrainConfig,
    runs: list[Run],
    make_hyperparams: Callable,
    cost_mode_hyperparams: Callable[[str], dict[str, float]] | None = None,
):
    """Stacked traced hyper-parameters ``[S]`` (float32, not weak-typed).

    A run's values are, by precedence: its cost mode's fixed values (swept cost only),
    its grid point, ``config.hparams``, the agent's defaults.

    Args:
        config: gives the base values (``config.hparams``).
        runs: the run table.
        make_hyperparams: ``(**overrides) -> hparams`` (e.g. ``default_hyperparams``).
        cost_mode_hyperparams: ``cost_mode -> {name: value}`` for runs with a swept cost
            mode; None: ``loop.get_algo(config.algo, config.pixels).cost_mode_hyperparams``.

    Raises:
        ValueError: the agent cannot train several cost modes in one program, or the grid
            sweeps a hyper-parameter that a run's cost mode fixes (the run would not have
            the value its name says).
    """
    if any(run.cost_swept for run in runs) and cost_mode_hyperparams is None:
        from jaxsafe.loop import check_cost_modes, get_algo

        spec = get_algo(config.algo, config.pixels)
        check_cost_modes(config, spec)
        cost_mode_hyperparams = spec.cost_mode_hyperparams
    per_run = []
    for run in runs:
        values = {**config.hparams.overrides(), **run.grid}
        if run.cost_swept:
            fixed = cost_mode_hyperparams(run.cost)
            clash = sorted(set(run.grid) & set(fixed))
            if clash:
                raise ValueError(
                    f"--sweep.{clash[0].replace('_', '-')} cannot be combined with "
                    f"--sweep.cost {run.cost}: that cost mode fixes {clash} "
                    f"({', '.join(f'{k}={fixed[k]:g}' for k in clash)}); sweep it in a "
                    "separate program or leave that mode out"
                )
            values |= fixed
        per_run.append(make_hyperparams(**values))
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
    )


class Sweep(NamedTuple):
    """Compiled functions over all runs.

    Attributes:
        init: ``(keys uint32[S, 2], hparams [S]) -> TrainState[S]`` (jitted).
        train_chunk: ``TrainState[S] -> (TrainState[S], metrics {k: [S]})`` (jitted, the
            state is donated: do not reuse the argument).
        abstract_state: ``(keys, hparams) -> TrainState`` of ShapeDtypeStructs, the
            restore target of a checkpoint.
    """

    init: Callable
    train_chunk: Callable
    abstract_state: Callable


def make_sweep(init: Callable, train_chunk: Callable) -> Sweep:
    """vmaps and jits the single-agent ``init``/``train_chunk`` over the ``S`` axis."""
    axes = state_axes()
    init_many = jax.vmap(init, in_axes=(0, 0), out_axes=axes)
    chunk_many = jax.vmap(train_chunk, in_axes=(axes,), out_axes=(axes, 0))
    return Sweep(
        init=jax.jit(init_many),
        train_chunk=jax.jit(chunk_many, donate_argnums=0),
        abstract_state=lambda keys, hparams: jax.eval_shape(init_many, keys, hparams),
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
    """Host: ``{k: [S]}`` -> one ``{k: float}`` per run."""
    host = {k: np.asarray(v) for k, v in jax.device_get(metrics).items()}
    size = len(next(iter(host.values()))) if host else 0
    return [{k: float(v[i]) for k, v in host.items()} for i in range(size)]
