"""The program builder (host side): config -> env -> agent -> sweep -> compiled parts.

Every host entry point builds its program here: the training CLI (:mod:`jaxsafe.train`),
the evaluation CLI (:mod:`jaxsafe.evaluate`), teacher loading, tests and benchmarks.

- :func:`make_env`: the env of a config (a registry name or ``module:factory``, wrapped
  for pixels);
- :func:`make_train_parts`: the algorithm from :mod:`jaxsafe.algos.registry`, the teacher
  (:func:`load_teacher`) and the pure single-agent functions of :mod:`jaxsafe.loop`;
- :func:`build`: all of it for every run of the config (:mod:`jaxsafe.sweep`: seeds x
  grid, split over devices) as a :class:`Program`;
- :func:`restore_run`: the program of a finished run directory with its checkpoint;
- :func:`make_evaluator`, :func:`final_evaluation` (from :mod:`jaxsafe.final_eval`): the
  evaluation of all runs (SPEC F).

Data flow of one training run: ``TrainConfig`` -> :func:`build` (env, ``AlgoSpec``,
agent, replay, teacher, ``TrainParts``, ``Sweep``, run keys and hyper-parameters) ->
``Program.sweep.init`` -> ``Program.sweep.train_chunk`` per chunk (the one compiled
boundary; the host logs, evaluates and checkpoints between chunks, :mod:`jaxsafe.train`)
-> :func:`final_evaluation`.
"""

from __future__ import annotations

import dataclasses
import functools
import importlib
import os
from collections.abc import Callable, Sequence
from typing import Any, Literal, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxsafe import envs, loop, rundir, sweep, trace_cache
from jaxsafe.algos import registry
from jaxsafe.algos.common import AlgoSpec, policy_params
from jaxsafe.best_actors import BestActors
from jaxsafe.checkpoint import Checkpointer
from jaxsafe.config import TrainConfig, from_dict, to_dict
from jaxsafe.config_checks import resolve_run_map
from jaxsafe.envs.pixels import PixelObsWrapper
from jaxsafe.eval_state import EvaluationState
from jaxsafe.evaluation import make_evaluate
from jaxsafe.final_eval import final_evaluation as final_evaluation  # re-exported
from jaxsafe.logging import RunFileError, read_json
from jaxsafe.teacher import EnsembleTeacher, TeacherModel
from jaxsafe.train_state import TrainState


def make_env(config: TrainConfig):
    """The single env of ``config``: a registry name or ``module:factory``.

    With ``config.pixels.enabled`` the env is wrapped with :class:`jaxsafe.envs.pixels.
    PixelObsWrapper` (pure-JAX renderer, ``config.pixels.frame_stack`` frames), unless its
    observation already has ``pixels`` (e.g. a test env).

    Raises:
        ValueError: unknown env (listing the registered ones) or bad option.
    """
    options = config.env.option_dict
    if config.env.physics_impl == "warp":
        # MuJoCo Warp's contact buffer is shared by every world of a vmapped call.
        runs = len(sweep.make_runs(config))
        widest = max(config.env.num_envs, config.evaluation.num_eval_envs)
        options.setdefault("warp_max_worlds", runs * widest)
    if ":" in config.env.name:
        module_name, attr = config.env.name.split(":", 1)
        try:
            factory = getattr(importlib.import_module(module_name), attr)
        except (ImportError, AttributeError) as error:
            raise ValueError(f"cannot load env factory {config.env.name!r}: {error}") from error
        env = factory(**options)
    else:
        env = envs.make(config.env.name, **options)
    if config.pixels.enabled and "pixels" not in loop.observation_spec(env, lambda obs: obs):
        env = PixelObsWrapper(env, frame_stack=config.pixels.frame_stack)
    return env


def make_train_parts(
    config: TrainConfig, env, *, agent=None, replay=None, teacher=None
) -> loop.TrainParts:
    """The pure functions of one agent's program (:func:`jaxsafe.loop.make_train_parts`).

    Looks ``config.agent.algo`` up in the registry, checks its cost modes and loads
    ``config.teacher.run`` (:func:`load_teacher`) unless ``teacher`` is given.

    Args:
        config: the run config.
        env: the single env (:func:`make_env`).
        agent: optional ``Agent`` instead of the registry's (tests).
        replay: optional ``Replay`` (default :func:`jaxsafe.loop.build_replay`).
        teacher: optional ``(TeacherModel, EnsembleTeacher)`` instead of loading
            ``config.teacher.run``.

    Raises:
        ValueError: unknown algo, unsupported cost mode or bad teacher.
        FileNotFoundError: the teacher's run directory has no config or checkpoint.
    """
    spec = algo_spec(config)
    if config.teacher.run is not None and teacher is None:
        teacher = load_teacher(
            config.teacher.run,
            members=config.teacher.teacher_members or None,
            env=config.env.name,
            checkpoint=config.teacher.teacher_checkpoint,
        )
    return loop.make_train_parts(config, env, spec, agent=agent, replay=replay, teacher=teacher)


def algo_spec(config: TrainConfig) -> AlgoSpec:
    """The registry entry of ``config`` after checking its cost modes. Raises ValueError."""
    spec = registry.get_algo(config.agent.algo, config.pixels.enabled)
    registry.check_cost_modes(config, spec)
    return spec


def make_train(config: TrainConfig, env, agent=None) -> tuple[Callable, Callable]:
    """``(init, train_chunk)`` of one agent (:mod:`jaxsafe.loop`), pure and unjitted.

    Args:
        config: static configuration.
        env: single-env task (``reset(key)``, ``step(state, action)``).
        agent: optional ``Agent`` replacing the registry's.

    Returns:
        ``init(key uint32[2], hparams) -> TrainState`` and
        ``train_chunk(TrainState) -> (TrainState, Metrics)``.
    """
    parts = make_train_parts(config, env, agent=agent)
    return parts.init, parts.train_chunk


class Program(NamedTuple):
    """Everything the host needs to run (or restore) all runs of a config.

    Attributes:
        config: the run config.
        env: the single-env task.
        spec: the algorithm's registry entry.
        runs: the run table (seeds x cost modes x grid).
        keys: uint32[S, 2], the runs' PRNG keys.
        hparams: the runs' traced hyper-parameters ``[S]``.
        replay: the replay functions (sized per device).
        parts: the single-agent pure functions (``parts.agent``: the agent).
        sweep: the vmapped, jitted (and device-split) program of all runs.
        num_devices: the devices the runs are split over.
        run_map: how the runs are mapped on each device (``config.run_map`` resolved:
            vmap or sequential).
    """

    config: TrainConfig
    env: Any
    spec: AlgoSpec
    runs: list[sweep.Run]
    keys: jax.Array
    hparams: Any
    replay: Any
    parts: loop.TrainParts
    sweep: sweep.Sweep
    num_devices: int
    run_map: str


def build(
    config: TrainConfig, *, devices: int = 1, check_memory: bool = True, local: bool = False
) -> Program:
    """Builds the program of every run of ``config`` (host function; compiles nothing).

    Args:
        config: the run config.
        devices: local devices (of each process, :mod:`jaxsafe.distributed`) to split the
            runs over (0: all); the run count must be a multiple of their total.
        check_memory: check that the replay buffers fit in free device memory (each
            device holds the buffers of its own runs).
        local: this process's devices only, even with several processes (a program
            that every process holds whole, e.g. a teacher).

    Raises:
        ValueError: bad config for the algorithm, runs that do not split over the
            devices, or buffers that do not fit.
    """
    spec = algo_spec(config)
    env = make_env(config)
    runs = sweep.make_runs(config)
    device_list = sweep.devices_for_runs(devices, len(runs), local=local)
    runs_per_device = len(runs) // len(device_list)
    run_map = resolve_run_map(config.run_map, config.pixels.enabled, runs_per_device)
    replay = loop.build_replay(
        config,
        env,
        spec,
        # --run-map sequential holds one run's state (its replay too) as the loop's
        # working copy: XLA's memory analysis shows it as temporaries (docs/reference.md).
        num_buffers=runs_per_device + int(run_map == "sequential"),
        check_memory=check_memory,
    )
    parts = make_train_parts(config, env, replay=replay)
    program = sweep.make_sweep(
        parts.init, parts.train_chunk, devices=device_list, run_map=run_map
    )
    hparams = sweep.make_run_hyperparams(config, runs, spec)
    return Program(
        config=config,
        env=env,
        spec=spec,
        runs=runs,
        keys=sweep.run_keys(runs),
        hparams=hparams,
        replay=replay,
        parts=parts,
        sweep=program,
        num_devices=len(device_list),
        run_map=run_map,
    )


def load_run_config(out: str) -> TrainConfig:
    """The ``TrainConfig`` a run wrote to ``out/config.json``.

    Raises:
        FileNotFoundError: no config.json.
        RunFileError: config.json is damaged (one line naming the file and the problem).
    """
    path = os.path.join(out, "config.json")
    if not os.path.exists(path):
        raise FileNotFoundError(
            f"{path} not found: pass the --out directory of a jaxsafe.train run"
        )
    data = read_json(path)
    if not isinstance(data, dict) or not isinstance(data.get("config"), dict):
        raise RunFileError(f"{path} has no 'config' object; it is not a jaxsafe run's")
    try:
        return from_dict(data["config"])
    except (TypeError, ValueError) as error:
        raise RunFileError(f"{path}: {error}") from None


class RestoredRun(NamedTuple):
    """A finished training run rebuilt from its ``config.json`` and a checkpoint.

    Attributes:
        program: the rebuilt :class:`Program` (``program.config`` with the overrides).
        state: the restored ``TrainState`` with ``replay=None``; leaves carry the run axis.
        step: the checkpoint step (env steps).
    """

    program: Program
    state: TrainState
    step: int

    @property
    def config(self) -> TrainConfig:
        return self.program.config

    @property
    def runs(self) -> list[sweep.Run]:
        return self.program.runs

    @property
    def parts(self) -> loop.TrainParts:
        return self.program.parts


def restore_run(
    run_dir: str,
    *,
    step: int | None = None,
    devices: int = 1,
    overrides: dict[str, Any] | None = None,
    local: bool = False,
) -> RestoredRun:
    """Rebuilds the program of ``run_dir`` and restores a checkpoint without the buffer.

    Args:
        run_dir: the run's ``--out``.
        step: checkpoint step (default: the newest readable one).
        devices: local devices to split the runs over (0: all).
        overrides: ``TrainConfig`` fields to replace (evaluation settings only; the
            layout must stay the checkpoint's).
        local: restore on this process's devices only (see :func:`build`).

    Raises:
        FileNotFoundError: no config.json, no checkpoint, or none at ``step`` (the
            message lists the steps there are).
        CheckpointMismatchError: the checkpoint does not fit the rebuilt program.
        CheckpointReadError: no checkpoint (or not ``step``) can be read.
    """
    trained = load_run_config(run_dir)
    config = trained.replace(**(overrides or {}))
    program = build(config, devices=devices, check_memory=False, local=local)
    checkpointer = Checkpointer(os.path.join(run_dir, "checkpoints"), read_only=True)
    try:
        # Without ``step``: the newest readable checkpoint (a damaged newer one is named).
        state, _ = checkpointer.restore(
            program.sweep.abstract_state(program.keys, program.hparams),
            step,
            config=to_dict(trained),
            skip_replay=True,
            hparams=program.hparams,
        )
        step = checkpointer.restored_step
    finally:
        checkpointer.close()
    return RestoredRun(program, state, int(step))


def best_actors_only_run(
    run_dir: str,
    *,
    devices: int = 1,
    overrides: dict[str, Any] | None = None,
    local: bool = False,
    concrete: bool = True,
    require_best: bool = True,
) -> RestoredRun:
    """The program of a run kept as ``config.json`` + ``best_actors/`` only (host).

    Such a directory (a teacher committed to the repository, a few MB) has no checkpoint.
    The state is the checkpoint layout without the buffer, step -1: zeros (``concrete``)
    or ``ShapeDtypeStruct`` leaves, with the run's own hyper-parameters. Only the policy
    part is meant to be used, after :meth:`BestActors.restore` has filled it in; the
    critics are zeros, so the safety-evaluation selector cannot act from it.

    ``require_best=False`` builds the zero state without best actors (for an
    :class:`EvaluationState` to fill in).

    Raises:
        FileNotFoundError: no config.json, or no best actors there (``require_best``).
    """
    config = load_run_config(run_dir).replace(**(overrides or {}))
    if require_best and not BestActors(run_dir).exists():
        raise FileNotFoundError(
            f"{run_dir} has neither checkpoints/ nor best_actors/ (train with "
            "--save-best-actors to keep the best actors)"
        )
    program = build(config, devices=devices, check_memory=False, local=local)
    abstract = program.sweep.abstract_state(program.keys, program.hparams).replace(replay=None)
    if not concrete:
        return RestoredRun(program, abstract, -1)
    zeros = jax.tree.map(lambda leaf: jnp.zeros(leaf.shape, leaf.dtype), abstract)
    state = program.sweep.place(zeros.replace(hparams=program.hparams))
    return RestoredRun(program, state, -1)


def restore_for_actors(
    run_dir: str,
    *,
    best_actors: bool,
    step: int | None = None,
    devices: int = 1,
    overrides: dict[str, Any] | None = None,
    local: bool = False,
) -> RestoredRun:
    """:func:`restore_run`; for a run directory without checkpoints, its
    :class:`EvaluationState` (``jaxsafe.export --evaluation-only``) in a zero state, or,
    to act with its best actors (no ``step``), :func:`best_actors_only_run` (step -1)."""
    checkpointed = rundir.has_checkpoint(run_dir)
    store = EvaluationState(run_dir)
    if not checkpointed and store.exists():
        saved = store.step()
        if step is not None and step != saved:
            raise FileNotFoundError(
                f"{run_dir} holds only the evaluation state of env step {saved}, not {step}"
            )
        zero = best_actors_only_run(
            run_dir, devices=devices, overrides=overrides, local=local, require_best=False
        )
        state = zero.program.sweep.place(store.restore_into(zero.state))
        return RestoredRun(zero.program, state, saved)
    if best_actors and step is None and not checkpointed:
        return best_actors_only_run(run_dir, devices=devices, overrides=overrides, local=local)
    return restore_run(run_dir, step=step, devices=devices, overrides=overrides, local=local)


def check_selector_has_critics(
    run_dir: str, restored: RestoredRun, runs: Sequence[sweep.Run]
) -> None:
    """Raises ValueError if ``restored`` has no checkpoint (:func:`best_actors_only_run`)
    and some of ``runs``, which will act through the safety-evaluation selector, need the
    critics that only a checkpoint holds."""
    names = [r.name for r in runs if r.cost == "safety_evaluation"]
    if restored.step < 0 and names:
        raise ValueError(
            f"{run_dir} has no checkpoints/, only best_actors/, and its runs {names} act "
            "through the safety-evaluation selector, which needs the critics of a checkpoint; "
            "pass --policy deterministic to evaluate tanh(mu) of the best actors"
        )


def selector_everywhere(run_dir: str, restored: RestoredRun, runs: Sequence[sweep.Run], hparams):
    """``--policy selector``: ``hparams`` with the selector switched on in every run.

    Raises ValueError unless ``restored``'s evaluation can select per run (a traced
    switch: a program of several cost modes, ``--sweep.cost``, or of
    ``safety_evaluation``) and holds the critics the selector of ``runs`` needs.
    """
    config = restored.config
    if config.agent_cost_mode not in ("per_run", "safety_evaluation"):
        raise ValueError(
            f"--policy selector: {run_dir} is a single-mode {config.agent.cost!r} program, "
            "whose compiled evaluation has no selector; it applies to programs of several "
            "cost modes (--sweep.cost) or of safety_evaluation"
        )
    selecting = [dataclasses.replace(r, cost="safety_evaluation") for r in runs]
    check_selector_has_critics(run_dir, restored, selecting)
    return hparams.replace(safety_selector=jnp.ones_like(hparams.safety_selector))


def load_teacher(
    run_dir: str,
    *,
    members: Sequence[int] | None = None,
    step: int | None = None,
    env: str | None = None,
    checkpoint: Literal["latest", "best"] = "latest",
) -> tuple[TeacherModel, EnsembleTeacher]:
    """The ensemble of a finished ``python -m jaxsafe.train`` run of state SAC (host).

    Every run of the program (seed x setting) is a member unless ``members`` picks some.

    Args:
        run_dir: the run's ``--out`` (config.json, checkpoints/), or a copy written by
            ``jaxsafe.export`` (with ``--evaluation-only`` too).
        members: run indices to use (default: all).
        step: checkpoint step (default: the latest).
        env: the student's env; if given, it must be the env the members were trained
            on (the observation layouts differ between tasks).
        checkpoint: ``latest`` (the checkpoint ``step``), or ``best``: each member's actor
            of its best periodic evaluation (``run_dir/best_actors``, written with
            ``--save-best-actors``; the thesis' teachers are these, SPEC E). With ``best``,
            a run directory without checkpoints (config.json and best_actors/ only, a
            few MB to carry) is enough.

    Raises:
        ValueError: the run is not state SAC, ``members`` is out of range or repeats,
            or ``env`` differs from the teacher's.
        FileNotFoundError: no config.json or checkpoint.
    """
    if checkpoint == "best" and step is None and not rundir.has_checkpoint(run_dir):
        # A teacher copied as config.json + best_actors/ only: the actors' layout comes
        # from the rebuilt program (abstract, nothing is initialised), no checkpoint is read.
        restored = best_actors_only_run(run_dir, local=True, concrete=False)
    else:  # a checkpoint, or an export's evaluation state; each process holds it whole
        restored = restore_for_actors(run_dir, best_actors=False, step=step, local=True)
    config = restored.config
    if config.agent.algo != "sac" or config.pixels.enabled:
        raise ValueError(
            f"a teacher must be a state SAC run (algo 'sac' without pixels); {run_dir} has "
            f"algo {config.agent.algo!r}, pixels={config.pixels.enabled}"
        )
    if env is not None and env != config.env.name:
        raise ValueError(
            f"teacher {run_dir} was trained on {config.env.name}, not on the student's env {env}"
        )
    num_runs = len(restored.runs)
    chosen = list(range(num_runs)) if members is None else [int(m) for m in members]
    if not chosen or len(set(chosen)) != len(chosen) or not all(0 <= m < num_runs for m in chosen):
        raise ValueError(
            f"members {list(members or [])} must be distinct run indices of {run_dir}, "
            f"which has runs 0..{num_runs - 1}: "
            + ", ".join(f"{r.index}={r.name}" for r in restored.runs)
        )
    source = policy_params(restored.state.agent)  # with --obs-norm: and its statistics
    if checkpoint == "best":
        source = BestActors(run_dir).restore(source, required=chosen)
    elif checkpoint != "latest":
        raise ValueError(f"unknown teacher checkpoint {checkpoint!r}; choose 'latest' or 'best'")
    index = np.asarray(chosen)
    actor_params = jax.tree.map(
        lambda leaf: jnp.asarray(np.asarray(jax.device_get(leaf))[index]), source
    )
    agent = restored.parts.agent
    model = TeacherModel(
        actor_apply=agent.policy_apply,
        num_members=len(chosen),
        obs_dim=agent.config.obs_dim,
        action_dim=agent.config.action_dim,
        env=config.env.name,
        source=run_dir,
    )
    return model, EnsembleTeacher(actor_params=actor_params)


def make_evaluator(
    config: TrainConfig, env, parts, map_runs: Callable | None = None
) -> Callable[[int, str, str], Callable]:
    """``evaluator(episodes, policy, prefix)``: a jitted evaluation of all runs at once.

    The returned function maps ``(agent_state [S], hparams [S], keys [S, 2])`` to metrics
    ``{prefix/...: [S]}`` (:func:`jaxsafe.evaluation.make_evaluate` vmapped over runs, by
    ``map_runs``: the program's :attr:`jaxsafe.sweep.Sweep.map_runs`, default
    ``jit(vmap(f))`` on one device). The jitted function of each ``(episodes, policy,
    prefix)`` is made once and reused, so repeated evaluations (a threshold grid, the
    final evaluation after the periodic ones) compile once.
    """
    map_runs = map_runs or (lambda fn: jax.jit(jax.vmap(fn)))
    config_dict = to_dict(config)

    @functools.cache
    def evaluator(episodes: int, policy: str, prefix: str):
        evaluate = make_evaluate(
            env,
            parts.agent,
            num_episodes=episodes,
            num_envs=config.evaluation.num_eval_envs,
            policy=policy,
            observation_fn=parts.observation_fn,
            prefix=prefix,
        )
        name = f"evaluate_{episodes}_{policy}_{prefix}"  # --trace-cache: one entry each
        return trace_cache.cached(map_runs(evaluate), name, config_dict)

    return evaluator
