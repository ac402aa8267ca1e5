"""``python -m jaxsafe.train``: the host driver (the only module with side effects).

Builds the env, agent and the compiled program of :mod:`jaxsafe.loop`, vmapped over all
runs (seeds x hyper-parameter grid, :mod:`jaxsafe.sweep`), then alternates compiled
chunks with host work: logging, evaluation, checkpointing, NaN checks.

Examples::

    python -m jaxsafe.train                                # fast FetchReach default
    python -m jaxsafe.train --preset barrier_state --cost safety_training --out runs/st
    python -m jaxsafe.train --seeds 4 --sweep.critic-lr 3e-4 1e-3 --out runs/grid
    python -m jaxsafe.train --preset barrier_state \
        --sweep.cost reward safety_training safety_evaluation lagrangian --out runs/table54
    python -m jaxsafe.train --out runs/st --resume         # continue from the last checkpoint
    python -m jaxsafe.train --env FetchPushBarrier --algo drq --pixels --cost safety_training \
        --network thesis --feature-dim 1024 --no-checkpoint-replay --out runs/drq

Output directory (``--out``):

- ``config.json``: the config, the run table, the resolved hyper-parameters per run;
- ``metrics.jsonl``: one JSON object per log interval: ``env_steps``, ``iteration``,
  ``train/episode_return``, ``train/episode_cost``, ``train/success_rate`` (last 100
  episodes), the agent's ``loss/*`` and ``train/*`` update metrics, ``train/updates``,
  ``env_steps_per_s`` (per agent, training only) and ``total_env_steps_per_s`` (all runs),
  ``time/elapsed_s``, ``time/compile_s``, ``time/eval_s``, ``time/checkpoint_s`` (seconds
  spent on evaluations and checkpoints since the last record, left out of the rates);
  at eval intervals also ``eval/success_rate``,
  ``eval/episode_return``, ``eval/episode_cost``. Values are means over runs; with
  several runs ``per_run`` holds ``{key: [value per run]}``;
- ``tb/``: TensorBoard events of the same scalars;
- ``checkpoints/<env_steps>/``: orbax checkpoints (:mod:`jaxsafe.checkpoint`);
- ``final.json``: the final evaluation (``final_eval_episodes`` episodes), per run and mean;
  with ``--sweep.cost`` also ``by_cost_mode`` (the mean over each mode's runs), with a
  hyper-parameter grid ``by_setting`` (the mean over each setting's seeds).

Run directories are never mixed: a new run into an ``--out`` that holds a run is refused
(``--resume`` continues it, ``--overwrite`` deletes it first), and ``--resume`` of a
directory without a run is an error. Checkpoints are written after every periodic
evaluation, every ``--checkpoint-minutes`` (5) of wall-clock time, every
``--checkpoint-interval`` env steps (if set) and at the end; each is labelled with the env
step of the state it holds. Ctrl-C (SIGINT) or SIGTERM lets the current chunk finish with
its records and evaluation, saves a checkpoint and exits with status 130 / 143; a second
signal stops at once, keeping the last checkpoint. ``--resume`` then continues from the
newest readable checkpoint and writes the same ``metrics.jsonl`` records and
``final.json`` as an uninterrupted run (timings aside; bit-identical while the replay
buffer is in the checkpoint). A non-finite loss, metric or parameter stops the run with
status 1 and a message naming it.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib
import os
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Annotated, Any

import jax
import jax.numpy as jnp
import numpy as np
import tyro

from jaxsafe import loop, rundir, sweep
from jaxsafe.algos.sac import policy_params
from jaxsafe.checkpoint import BestActors, Checkpointer, CheckpointMismatchError, SaveSchedule
from jaxsafe.config import TrainConfig, from_dict, to_dict
from jaxsafe.evaluation import default_policy, make_evaluate
from jaxsafe.logging import MetricsWriter, Progress, RunFileError, read_json, summarize, write_json
from jaxsafe.signals import StopRequests


class NonFiniteError(RuntimeError):
    """A loss, metric or parameter became NaN/inf."""


class ReplayOverflowError(RuntimeError):
    """The pixel replay overwrote frames of stored transitions (episodes too short)."""


@dataclass(frozen=True)
class Args:
    """Train jaxsafe agents (all seeds and grid points in one compiled program)."""

    config: Annotated[TrainConfig, tyro.conf.arg(name="")] = field(default_factory=TrainConfig)
    out: str = "runs/default"
    """Output directory (config.json, metrics.jsonl, tb/, checkpoints/, final.json)."""
    preset: str | None = None
    """Start from a preset of experiments/presets.py (reach_fast, barrier_state, ...);
    other flags override its fields."""
    resume: bool = False
    """Continue the run in --out from its newest readable checkpoint; its config.json
    gives the defaults. An error if --out holds no run."""
    overwrite: bool = False
    """Delete the run in --out (its config.json, metrics.jsonl, final.json, checkpoints/,
    tb/, best_actors/) before training; without it a new run into a directory that holds
    one is refused."""
    tensorboard: bool = True
    """Write TensorBoard event files."""
    progress: bool = True
    """Show a progress line on stderr."""
    devices: int = 1
    """Local devices (GPUs) to split the runs (seeds x sweep grid) over; 0: all.
    The run count must be a multiple of it; the results do not depend on it."""
    compilation_cache: str | None = "~/.cache/jaxsafe/jax_compilation_cache"
    """JAX persistent compilation cache directory (repeat runs skip compiling); None
    disables it."""


def make_env(config: TrainConfig):
    """The single env of ``config``: a registry name or ``module:factory``.

    With ``config.pixels`` the env is wrapped with :class:`jaxsafe.envs.pixels.
    PixelObsWrapper` (pure-JAX renderer, ``config.frame_stack`` frames), unless its
    observation already has ``pixels`` (e.g. a test env).

    Raises:
        ValueError: unknown env (listing the registered ones) or bad option.
    """
    options = config.env_option_dict
    if ":" in config.env:
        module_name, attr = config.env.split(":", 1)
        try:
            factory = getattr(importlib.import_module(module_name), attr)
        except (ImportError, AttributeError) as error:
            raise ValueError(f"cannot load env factory {config.env!r}: {error}") from error
        env = factory(**options)
    else:
        from jaxsafe import envs

        env = envs.make(config.env, **options)
    if config.pixels and "pixels" not in loop.observation_spec(env, lambda obs: obs):
        from jaxsafe.envs.pixels import PixelObsWrapper

        env = PixelObsWrapper(env, frame_stack=config.frame_stack)
    return env


SUCCESS_TOLERANCE = 1e-6


def reaches_target(success: float, target: float) -> bool:
    """``success >= target`` up to float32 rounding of the success rate.

    The evaluation's success rate is a float32 mean: 99 of 100 episodes give
    0.98999995, which must count as reaching a target of 0.99.
    """
    return success >= target - SUCCESS_TOLERANCE


def check_replay(metrics: list[dict[str, float]], runs, env_steps: int) -> None:
    """Raises ReplayOverflowError if a pixel replay lost frames of stored transitions."""
    for run, values in zip(runs, metrics, strict=True):
        if values.get("train/replay_frame_overflow", 0.0) > 0:
            raise ReplayOverflowError(
                f"the pixel replay of run {run.index} ({run.name}) overwrote frames of stored "
                f"transitions by env step {env_steps}: the env has episodes shorter than "
                f"--min-episode-length (default: the env's time limit). Set "
                f"--min-episode-length to the shortest episode (1 is always safe)."
            )


def make_nonfinite_check() -> Callable:
    """jitted ``tree -> tree of bool[S]``: per float leaf, 'has a NaN/inf' per run."""

    def check(tree):
        def leaf_check(x):
            if not jnp.issubdtype(x.dtype, jnp.inexact):
                return jnp.zeros(x.shape[:1], bool)
            return ~jnp.all(jnp.isfinite(x.reshape(x.shape[0], -1)), axis=1)

        return jax.tree.map(leaf_check, tree)

    return jax.jit(check)


def check_finite(metrics: list[dict[str, float]], agent_state, checker, runs, env_steps: int):
    """Raises NonFiniteError naming the first non-finite metric or parameter."""
    for run, values in zip(runs, metrics, strict=True):
        for key, value in values.items():
            if not np.isfinite(value):
                raise NonFiniteError(
                    f"non-finite metric {key!r} = {value} in run {run.index} ({run.name}) "
                    f"at env step {env_steps}"
                )
    flags = jax.device_get(checker(agent_state))
    bad = []
    for path, flag in jax.tree_util.tree_flatten_with_path(flags)[0]:
        for index in np.flatnonzero(np.asarray(flag)):
            bad.append((jax.tree_util.keystr(path), int(index)))
    if bad:
        names = ", ".join(f"agent{p} (run {i})" for p, i in bad[:5])
        raise NonFiniteError(f"non-finite parameter(s) at env step {env_steps}: {names}")


def make_evaluator(
    config: TrainConfig, env, parts, map_runs: Callable | None = None
) -> Callable[[int, str, str], Callable]:
    """``evaluator(episodes, policy, prefix)``: a jitted evaluation of all runs at once.

    The returned function maps ``(agent_state [S], hparams [S], keys [S, 2])`` to metrics
    ``{prefix/...: [S]}`` (:func:`jaxsafe.evaluation.make_evaluate` vmapped over runs, by
    ``map_runs``: the program's :attr:`jaxsafe.sweep.Sweep.map_runs`, default
    ``jit(vmap(f))`` on one device).
    """
    map_runs = map_runs or (lambda fn: jax.jit(jax.vmap(fn)))

    def evaluator(episodes: int, policy: str, prefix: str):
        evaluate = make_evaluate(
            env,
            parts.agent,
            num_episodes=episodes,
            num_envs=config.num_eval_envs,
            policy=policy,
            observation_fn=parts.observation_fn,
            prefix=prefix,
        )
        return map_runs(evaluate)

    return evaluator


def _state_deleted(state) -> bool:
    return any(getattr(leaf, "is_deleted", lambda: False)() for leaf in jax.tree.leaves(state))


def run(
    config: TrainConfig,
    out: str,
    *,
    resume: bool = False,
    overwrite: bool = False,
    tensorboard: bool = True,
    progress: bool = True,
    devices: int = 1,
    on_chunk: Callable[[int, Any, dict], None] | None = None,
) -> dict[str, Any]:
    """Trains all runs of ``config`` and writes the output directory (host function).

    Usable from a notebook or script as well: ``jaxsafe.train.run(config, "runs/x")``
    with a :class:`jaxsafe.config.TrainConfig` returns what ``final.json`` holds.

    Args:
        config: the run configuration.
        out: output directory; a new run is refused if it holds one (see ``overwrite``).
        resume: continue the run in ``out`` from its newest readable checkpoint.
        overwrite: remove the run in ``out`` first (:func:`jaxsafe.rundir.prepare`).
        tensorboard: write TensorBoard events.
        progress: progress bar on stderr (the lines naming each phase are printed anyway).
        devices: local devices to split the runs over (0: all); the run count must be a
            multiple. Results do not depend on it.
        on_chunk: test hook called after every chunk as ``on_chunk(env_steps, state,
            record)``; raising KeyboardInterrupt there acts like a second Ctrl-C.

    Returns:
        The contents of ``final.json``, or ``{"status": "interrupted", "env_steps",
        "exit_status"}`` after Ctrl-C/SIGTERM (exit status 130/143).

    Raises:
        RunDirError: ``out`` does not fit ``resume``/``overwrite``.
    """
    start_time = time.perf_counter()
    rundir.prepare(out, resume=resume, overwrite=overwrite)  # before anything is built
    if config.teacher is not None:  # config.json then finds it from any working directory
        config = dataclasses.replace(config, teacher=os.path.abspath(config.teacher))
    spec = loop.get_algo(config.algo, config.pixels)
    loop.check_cost_modes(config, spec)
    env = make_env(config)
    runs = sweep.make_runs(config)
    num_runs = len(runs)
    device_list = sweep.devices_for_runs(devices, num_runs)
    print(f"building the program of {num_runs} run(s) of {config.env} ({config.algo}) ...",
          file=sys.stderr, flush=True)  # fmt: skip

    # Each device holds the buffers of its own runs.
    replay = loop.build_replay(config, env, num_buffers=num_runs // len(device_list))
    parts = loop.make_train_parts(config, env, replay=replay)
    program = sweep.make_sweep(parts.init, parts.train_chunk, devices=device_list)
    keys = sweep.run_keys(runs)
    hparams = sweep.make_run_hyperparams(
        config, runs, spec.make_hyperparams, spec.cost_mode_hyperparams
    )

    policy = default_policy(config.agent_cost_mode)  # per_run: each run's own (eval_act)

    evaluator = make_evaluator(config, env, parts, program.map_runs)
    periodic_eval = (
        evaluator(config.eval_episodes, policy, "eval") if config.eval_interval else None
    )
    nonfinite = make_nonfinite_check()

    os.makedirs(out, exist_ok=True)
    checkpointer = Checkpointer(
        os.path.join(out, "checkpoints"),
        max_to_keep=config.keep_checkpoints,
        include_replay=config.checkpoint_replay,
    )
    config_dict = to_dict(config)
    host: dict[str, Any] = {"evals": 0}
    if resume and checkpointer.all_steps():
        target = program.abstract_state(keys, hparams)
        state, meta = checkpointer.restore(target, config=config_dict)  # newest readable
        for path in checkpointer.set_aside(checkpointer.unreadable_steps):
            print(f"note: moved the unreadable checkpoint to {path}", file=sys.stderr)
        if state.replay is None:  # checkpoint without buffer: start from an empty one
            # Made on the devices of its runs (not all on the first one).
            empty = program.map_runs(lambda _: replay.init())(jnp.arange(num_runs))
            state = state.replace(replay=empty)
        host.update(meta.get("host", {}))
        # The current --hparams win over the checkpoint's (e.g. a lower lr on resume).
        saved_hparams = jax.device_get(state.hparams)
        if any(
            not np.array_equal(a, b)
            for a, b in zip(
                jax.tree.leaves(saved_hparams),
                jax.tree.leaves(jax.device_get(hparams)),
                strict=True,
            )
        ):
            print(
                "note: hyper-parameters differ from the checkpoint's; using the current ones",
                file=sys.stderr,
            )
        state = program.place(state.replace(hparams=hparams))
        print(f"resumed from {checkpointer.step_path(checkpointer.restored_step)}", file=sys.stderr)
    else:
        if resume:
            print(
                f"note: {checkpointer.directory} holds no checkpoint yet (the run stopped "
                "before its first); starting it again from env step 0 with its config.json",
                file=sys.stderr,
            )
        resume = False
        state = program.init(keys, hparams)
    if os.path.exists(os.path.join(out, "final.json")):  # it describes an earlier end
        os.remove(os.path.join(out, "final.json"))
    env_steps = int(state.env_steps.value())

    resolved = sweep.per_run_metrics(
        {
            jax.tree_util.keystr(p).lstrip("."): v
            for p, v in jax.tree_util.tree_flatten_with_path(hparams)[0]
        }
    )
    write_json(
        os.path.join(out, "config.json"),
        {
            "config": config_dict,
            "runs": [dataclasses.asdict(r) | {"name": r.name} for r in runs],
            "hyperparams": resolved,
            "device": jax.devices()[0].device_kind,
            "num_devices": len(device_list),
            "jax_version": jax.__version__,
            "iterations_per_chunk": config.iterations_per_chunk,
            "env_steps_per_chunk": config.env_steps_per_chunk,
        },
    )
    writer = MetricsWriter(out, tensorboard=tensorboard, resume_step=env_steps if resume else None)

    best_actors = BestActors(out) if config.save_best_actors else None
    if best_actors is not None and not resume:
        best_actors.clear()

    def save(state) -> int:
        """A checkpoint of ``state``, labelled with the env step it holds (once per step)."""
        step = int(state.env_steps.value())
        if step not in checkpointer.all_steps():
            meta = {"config": config_dict, "host": host, "runs": [r.name for r in runs]}
            checkpointer.save(step, state, meta)
        schedule.saved(step)
        return step

    def next_multiple(value: int, interval: int) -> int | float:
        return (value // interval + 1) * interval if interval > 0 else float("inf")

    def say(text: str) -> None:  # a phase line, also without the bar
        (bar.phase if bar is not None else lambda t: print(f"{t} ...", file=sys.stderr))(text)

    bar = Progress(config.total_env_steps, start=env_steps) if progress else None
    say(
        f"compiling the training program ({num_runs} run(s) x {config.num_envs} envs, "
        f"{config.env_steps_per_chunk} env steps per chunk)"
    )
    compile_start = time.perf_counter()
    train_chunk = program.train_chunk.lower(state).compile()
    compile_s = time.perf_counter() - compile_start
    print(f"  compiled in {compile_s:.1f} s", file=sys.stderr)

    schedule = SaveSchedule(
        env_steps,
        interval=config.checkpoint_interval,
        at_eval=config.checkpoint_at_eval,
        minutes=config.checkpoint_minutes,
    )
    next_log = next_multiple(env_steps, config.log_interval)
    next_eval = next_multiple(env_steps, config.eval_interval)
    log_time, log_steps, eval_s, checkpoint_s = time.perf_counter(), env_steps, 0.0, 0.0
    last_eval_s = 0.0  # the latest periodic evaluation's seconds (for the ETA)
    completed = env_steps  # the env step whose records, evaluation and checks are done
    record: dict[str, Any] = {}
    stop_reason = "total_env_steps"
    reached: dict[str, Any] | None = None
    stop = StopRequests()
    try:
        with stop:
            while env_steps < config.total_env_steps:
                chunk_start = time.perf_counter()
                state, metrics = train_chunk(state)
                per_run = sweep.per_run_metrics(metrics)  # waits for the chunk
                env_steps = int(state.env_steps.value())
                chunk_s = time.perf_counter() - chunk_start
                check_finite(per_run, state.agent, nonfinite, runs, env_steps)
                check_replay(per_run, runs, env_steps)
                done = env_steps >= config.total_env_steps
                evaluated = env_steps >= next_eval and periodic_eval is not None
                if evaluated:
                    if bar is not None:
                        bar.status(f"periodic evaluation at env step {env_steps:,} ...")
                    eval_start = time.perf_counter()
                    eval_keys = jax.vmap(jax.random.fold_in, in_axes=(0, None))(
                        keys, host["evals"] + 1
                    )
                    eval_metrics = sweep.per_run_metrics(
                        periodic_eval(state.agent, state.hparams, eval_keys)
                    )
                    host["evals"] += 1
                    if best_actors is not None:
                        best_actors.update(
                            policy_params(state.agent), eval_scores(eval_metrics, runs), env_steps
                        )
                    per_run = [a | b for a, b in zip(per_run, eval_metrics, strict=True)]
                    success = float(np.mean([m["eval/success_rate"] for m in eval_metrics]))
                    if config.target_success is not None and reaches_target(
                        success, config.target_success
                    ):
                        reached = {
                            "target_success": config.target_success,
                            "eval_success_rate": success,
                            "env_steps": env_steps,
                            "seconds": time.perf_counter() - start_time,
                        }
                        done = True
                    next_eval = next_multiple(env_steps, config.eval_interval)
                    last_eval_s = time.perf_counter() - eval_start
                    eval_s += last_eval_s
                if env_steps >= next_log or done or "eval/success_rate" in per_run[0]:
                    now = time.perf_counter()
                    # Training throughput: evaluation and checkpoint time are left out.
                    busy = eval_s + checkpoint_s
                    rate = (env_steps - log_steps) / max(now - log_time - busy, 1e-9)
                    record = {"env_steps": env_steps, "iteration": int(state.iteration)}
                    record |= summarize(per_run)
                    record |= {
                        "env_steps_per_s": rate,
                        "total_env_steps_per_s": rate * num_runs,
                        "time/elapsed_s": now - start_time,
                        "time/compile_s": compile_s,
                        "time/eval_s": eval_s,
                        "time/checkpoint_s": checkpoint_s,
                    }
                    writer.write(record)
                    log_time, log_steps, eval_s, checkpoint_s = now, env_steps, 0.0, 0.0
                    next_log = next_multiple(env_steps, config.log_interval)
                if schedule.due(env_steps, evaluated):
                    save_start = time.perf_counter()
                    save(state)
                    checkpoint_s += time.perf_counter() - save_start
                completed = env_steps
                if bar is not None:
                    success = np.mean([m["train/success_rate"] for m in per_run])
                    evals_left = _evals_between(env_steps, config)
                    bar.update(
                        env_steps,
                        f"train success {success:.2f}",
                        chunk_seconds=chunk_s,
                        pending_seconds=evals_left * last_eval_s,
                    )
                if on_chunk is not None:
                    on_chunk(env_steps, state, record)
                if reached is not None:
                    stop_reason = "target_success"
                    break
                elapsed = time.perf_counter() - start_time
                if config.max_train_seconds is not None and elapsed >= config.max_train_seconds:
                    stop_reason = "max_train_seconds"
                    break
                if stop.requested:  # Ctrl-C / SIGTERM: this chunk is complete, so stop here
                    break
    except KeyboardInterrupt:  # a second signal (or a test hook): stop at once
        if bar is not None:
            bar.close()
        if not _state_deleted(state) and int(state.env_steps.value()) == completed:
            step = save(state)
            print(
                f"\ninterrupted: checkpoint saved at env step {step} in "
                f"{checkpointer.directory}; continue with --resume",
                file=sys.stderr,
            )
        else:  # mid-chunk: the state is gone or its records are not written
            step = checkpointer.latest_step()
            print(
                f"\ninterrupted during a chunk; the last checkpoint (env step {step}) is kept",
                file=sys.stderr,
            )
        writer.close()
        checkpointer.close()
        return {"status": "interrupted", "env_steps": step, "exit_status": 130}
    except BaseException:  # NonFiniteError, ReplayOverflowError, ...: close, then raise
        if bar is not None:
            bar.close()
        writer.close()
        checkpointer.close()
        raise
    if bar is not None:
        bar.close()
    writer.close()
    if stop.requested:
        step = save(state)
        checkpointer.close()
        print(
            f"stopped by {stop.name}: checkpoint saved at env step {step} in "
            f"{checkpointer.directory}; continue with --resume",
            file=sys.stderr,
        )
        return {"status": "interrupted", "env_steps": step, "exit_status": stop.exit_status}
    save(state)  # the last state (unless a checkpoint holds it already)

    say(f"final evaluation ({config.final_eval_episodes} episodes per run, {num_runs} run(s))")
    eval_start = time.perf_counter()
    try:
        final = final_evaluation(config, env, parts, state, runs, policy, evaluator)
    except KeyboardInterrupt:
        print(
            f"\ninterrupted during the final evaluation; the checkpoint at env step "
            f"{env_steps} is kept and --resume runs the final evaluation again",
            file=sys.stderr,
        )
        checkpointer.close()
        return {"status": "interrupted", "env_steps": env_steps, "exit_status": 130}
    print(f"  done in {time.perf_counter() - eval_start:.1f} s", file=sys.stderr)
    final |= {
        "stop_reason": stop_reason,
        "target_reached": reached,
        "env_steps": env_steps,
        "wall_time_s": time.perf_counter() - start_time,
        "compile_s": compile_s,
        "device": jax.devices()[0].device_kind,
        "num_devices": len(device_list),
    }
    write_json(os.path.join(out, "final.json"), final)
    checkpointer.close()
    print(_final_summary(final), file=sys.stderr)
    return final


def _evals_between(env_steps: int, config: TrainConfig) -> int:
    """Periodic evaluations still to come after ``env_steps`` (for the ETA)."""
    if config.eval_interval <= 0:
        return 0
    return config.total_env_steps // config.eval_interval - env_steps // config.eval_interval


def _mean_over(per_run: list[dict[str, float]]) -> dict[str, float]:
    """Means of the metrics that every one of ``per_run`` has."""
    keys = [k for k in per_run[0] if all(k in m for m in per_run)]
    return {k: float(np.mean([m[k] for m in per_run])) for k in keys}


def _groups(runs, per_run, key: Callable) -> dict[str, dict[str, Any]]:
    """``{key(run): {"runs", "seeds", "mean"}}``, in run order."""
    members: dict[str, list[int]] = {}
    for run in runs:
        members.setdefault(key(run), []).append(run.index)
    return {
        name: {
            "runs": indices,
            "seeds": [runs[i].seed for i in indices],
            "mean": _mean_over([per_run[i] for i in indices]),
        }
        for name, indices in members.items()
    }


def eval_scores(eval_metrics: list[dict[str, Any]], runs) -> list[float]:
    """Per run, the score of a periodic evaluation for ``--save-best-actors``: the mean
    return, minus the mean cost for cost mode ``reward`` (the original's eval reward of
    those runs is r - c, SPEC F)."""
    return [
        float(m["eval/episode_return"])
        - (float(m["eval/episode_cost"]) if run.cost == "reward" else 0.0)
        for m, run in zip(eval_metrics, runs, strict=True)
    ]


def final_evaluation(config, env, parts, state, runs, policy, evaluator) -> dict[str, Any]:
    """SPEC F: ``final_eval_episodes`` episodes per run, eval seed shared by all runs.

    Every run is evaluated with its own policy (``policy``; for a ``per_run`` program
    ``eval_act`` chooses per run); ``safety_evaluation`` runs are evaluated again with
    tanh(mu) under ``eval_deterministic/*`` (Table 5.4 "Safety Evaluation deactivated"),
    and ``reward`` runs get ``eval/episode_return_minus_cost`` (SPEC H.13). With swept
    cost modes ``by_cost_mode`` gives each mode's mean over its runs; with a
    hyper-parameter grid ``by_setting`` gives each setting's mean over its seeds.
    """
    key = jax.random.PRNGKey(config.eval_seed)
    keys = jnp.stack([key] * len(runs))
    per_run = sweep.per_run_metrics(
        evaluator(config.final_eval_episodes, policy, "eval")(state.agent, state.hparams, keys)
    )
    selector_runs = [r.index for r in runs if r.cost == "safety_evaluation"]
    if policy == "safety" and selector_runs:
        agent_state, hparams = state.agent, state.hparams
        if len(selector_runs) < len(runs):
            index = np.asarray(selector_runs)
            agent_state, hparams = jax.tree.map(lambda x: x[index], (agent_state, hparams))
        deterministic = evaluator(config.final_eval_episodes, "deterministic", "eval_deterministic")
        extra = sweep.per_run_metrics(
            deterministic(agent_state, hparams, keys[: len(selector_runs)])
        )
        for i, metrics in zip(selector_runs, extra, strict=True):
            per_run[i] = per_run[i] | metrics
    for run, metrics in zip(runs, per_run, strict=True):
        if run.cost == "reward":  # SPEC H.13: the thesis' reward column includes -cost
            metrics["eval/episode_return_minus_cost"] = (
                metrics["eval/episode_return"] - metrics["eval/episode_cost"]
            )

    def run_policy(run) -> str:
        selector = policy == "safety" and run.cost == "safety_evaluation"
        return "safety" if selector else "deterministic"

    final = {
        "status": "finished",
        "episodes": config.final_eval_episodes,
        "policy": config.agent_cost_mode if config.sweep.cost and policy == "safety" else policy,
        "eval_seed": config.eval_seed,
        "mean": _mean_over(per_run),
        "runs": [
            {
                "index": r.index,
                "name": r.name,
                "seed": r.seed,
                "cost_mode": r.cost,
                "policy": run_policy(r),
                "grid": r.grid,
                **m,
            }
            for r, m in zip(runs, per_run, strict=True)
        ],
    }
    if config.sweep.cost:
        final["by_cost_mode"] = _groups(runs, per_run, lambda r: r.cost)
    if config.sweep.axes():
        final["by_setting"] = _groups(runs, per_run, lambda r: r.setting)
    return final


def _final_summary(final: dict[str, Any]) -> str:
    def scores(mean: dict[str, float]) -> str:
        return (
            f"success {mean['eval/success_rate']:.3f}, return {mean['eval/episode_return']:.3f}, "
            f"cost {mean['eval/episode_cost']:.3f}"
        )

    mean = final["mean"]
    lines = [
        f"final eval ({final['episodes']} episodes, {final['policy']} policy): "
        f"{scores(mean)}; {final['wall_time_s']:.0f} s total, "
        f"stopped by {final['stop_reason']} at env step {final['env_steps']}"
    ]
    for mode, group in final.get("by_cost_mode", {}).items():
        line = f"  {mode} ({len(group['runs'])} runs): {scores(group['mean'])}"
        deterministic = group["mean"].get("eval_deterministic/success_rate")
        if deterministic is not None:
            line += f"; with tanh(mu): success {deterministic:.3f}"
        lines.append(line)
    return "\n".join(lines)


def _presets():
    """``experiments.presets`` (the repo root is put on sys.path if needed)."""
    try:
        return importlib.import_module("experiments.presets")
    except ImportError:
        sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
        return importlib.import_module("experiments.presets")


def load_run_config(out: str) -> TrainConfig:
    """The ``TrainConfig`` a run wrote to ``out/config.json``. Raises FileNotFoundError."""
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


def parse_args(argv: list[str] | None = None) -> Args:
    """Two-stage parse: ``--preset`` / ``--resume`` pick the defaults, tyro the rest."""
    argv = list(sys.argv[1:] if argv is None else argv)
    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--preset", default=None)
    pre.add_argument("--out", default=Args.out)
    pre.add_argument("--resume", action="store_true")
    known, _ = pre.parse_known_args(argv)
    if known.resume:
        rundir.check_resume(known.out)  # a typo in --out is an error, not a new run
        config = load_run_config(known.out)
    elif known.preset is not None:
        config = _presets().get_preset(known.preset)
    else:
        config = TrainConfig()
    if _flag_given(argv, "--sweep.cost"):
        if _flag_given(argv, "--cost"):
            raise ValueError(
                "--cost and --sweep.cost both set the cost mode; give the modes with "
                "--sweep.cost only (it trains every listed mode in one program)"
            )
        # The listed modes replace the preset's (or checkpoint's) single --cost.
        config = dataclasses.replace(config, cost="none")
    return tyro.cli(
        Args, args=argv, default=Args(config=config, out=known.out, preset=known.preset)
    )


def _flag_given(argv: list[str], flag: str) -> bool:
    return any(arg == flag or arg.startswith(flag + "=") for arg in argv)


def main(argv: list[str] | None = None, on_chunk: Callable | None = None) -> int:
    """CLI entry point; returns the exit status: 0 finished, 1 an error (one line naming
    what is wrong), 130 after Ctrl-C, 143 after SIGTERM. ``on_chunk``: see :func:`run`."""
    try:
        args = parse_args(argv)
        if args.compilation_cache:
            jax.config.update(
                "jax_compilation_cache_dir", os.path.expanduser(args.compilation_cache)
            )
        result = run(
            args.config,
            args.out,
            resume=args.resume,
            overwrite=args.overwrite,
            tensorboard=args.tensorboard,
            progress=args.progress,
            devices=args.devices,
            on_chunk=on_chunk,
        )
    except (
        ValueError,
        CheckpointMismatchError,
        NonFiniteError,
        ReplayOverflowError,
        FileNotFoundError,
    ) as error:
        print(f"error: {error}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:  # Ctrl-C before or after the chunk loop: nothing to save
        print("\ninterrupted (outside the training loop; no new checkpoint)", file=sys.stderr)
        return 130
    if result.get("status") == "interrupted":
        return int(result.get("exit_status", 130))
    return 0


if __name__ == "__main__":
    sys.exit(main())
