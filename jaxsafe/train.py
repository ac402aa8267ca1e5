"""``python -m jaxsafe.train``: the training CLI and its host loop.

:func:`run` builds the program of all runs (:func:`jaxsafe.program.build`: env, agent,
replay, teacher, the vmapped program of :mod:`jaxsafe.loop` over seeds x hyper-parameter
grid), restores or initialises the train state, then alternates compiled chunks with host
work (logging, evaluation, checkpointing, NaN checks) and ends with the final evaluation
(:func:`jaxsafe.program.final_evaluation`).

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
  ``time/elapsed_s``, ``time/compile_s``, ``time/eval_s``; at eval intervals also ``eval/success_rate``,
  ``eval/episode_return``, ``eval/episode_cost``. Values are means over runs; with
  several runs ``per_run`` holds ``{key: [value per run]}``;
- ``tb/``: TensorBoard events of the same scalars;
- ``checkpoints/<env_steps>/``: orbax checkpoints (:mod:`jaxsafe.checkpoint`);
- ``final.json``: the final evaluation (``final_eval_episodes`` episodes), per run and mean;
  with ``--sweep.cost`` also ``by_cost_mode`` (the mean over each mode's runs), with a
  hyper-parameter grid ``by_setting`` (the mean over each setting's seeds).

Ctrl-C saves a checkpoint and exits with status 130 (resume with ``--resume``). A
non-finite loss, metric or parameter stops the run with status 1 and a message naming it.

Several processes (:mod:`jaxsafe.distributed`): process 0 writes these files (orbax the
checkpoints from every process); SIGTERM to any process makes all of them save a
checkpoint at the same chunk and exit with status 143; Ctrl-C saves none (status 130).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Annotated, Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import tyro

from jaxsafe import distributed, presets, sweep
from jaxsafe import program as program_lib
from jaxsafe.algos.common import policy_params
from jaxsafe.checkpoint import BestActors, Checkpointer, CheckpointMismatchError
from jaxsafe.config import TrainConfig, to_dict
from jaxsafe.distributed import DistributedArgs
from jaxsafe.evaluation import default_policy
from jaxsafe.logging import MetricsWriter, Progress, summarize, write_json
from jaxsafe.program import load_run_config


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
    """Start from a preset of jaxsafe/presets.py (reach_fast, barrier_state, ...);
    other flags override its fields."""
    resume: bool = False
    """Continue from the last checkpoint in --out; its config.json gives the defaults."""
    tensorboard: bool = True
    """Write TensorBoard event files."""
    progress: bool = True
    """Show a progress line on stderr."""
    devices: int = 1
    """Local devices (GPUs) to split the runs (seeds x sweep grid) over; 0: all.
    With several processes: per process. The run count must be a multiple of the
    devices in all; the results do not depend on it."""
    compilation_cache: str | None = "~/.cache/jaxsafe/jax_compilation_cache"
    """JAX persistent compilation cache directory (repeat runs skip compiling); None
    disables it."""
    distributed: Annotated[DistributedArgs, tyro.conf.arg(name="")] = field(
        default_factory=DistributedArgs
    )
    """Several processes (hosts) in one program (jaxsafe.distributed)."""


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
    flags = distributed.to_host(checker(agent_state))
    bad = []
    for path, flag in jax.tree_util.tree_flatten_with_path(flags)[0]:
        for index in np.flatnonzero(np.asarray(flag)):
            bad.append((jax.tree_util.keystr(path), int(index)))
    if bad:
        names = ", ".join(f"agent{p} (run {i})" for p, i in bad[:5])
        raise NonFiniteError(f"non-finite parameter(s) at env step {env_steps}: {names}")


def _state_deleted(state) -> bool:
    return any(getattr(leaf, "is_deleted", lambda: False)() for leaf in jax.tree.leaves(state))


class _Stop(NamedTuple):
    """How the chunk loop ended."""

    state: Any
    env_steps: int
    reason: str  # total_env_steps, target_success, max_train_seconds, interrupted, preempted
    reached: dict[str, Any] | None


def _next_multiple(value: int, interval: int) -> int | float:
    return (value // interval + 1) * interval if interval > 0 else float("inf")


class _Trainer:
    """The host side of one training run: restore, chunk loop, final evaluation.

    Holds the program, the output files (checkpointer, metrics writer, best actors) and
    the bookkeeping between chunks; :func:`run` drives it and closes the files.
    """

    def __init__(self, program: program_lib.Program, out: str, start_time: float):
        config = program.config
        self.program, self.config, self.out, self.start_time = program, config, out, start_time
        self.runs = program.runs
        self.config_dict = to_dict(config)
        self.host: dict[str, Any] = {"evals": 0}
        self.policy = default_policy(config.agent_cost_mode)  # per_run: each run's own
        self.evaluator = program_lib.make_evaluator(
            config, program.env, program.parts, program.sweep.map_runs
        )
        self.periodic_eval = (
            self.evaluator(config.evaluation.eval_episodes, self.policy, "eval")
            if config.evaluation.eval_interval
            else None
        )
        self.nonfinite = make_nonfinite_check()
        os.makedirs(out, exist_ok=True)
        self.checkpointer = Checkpointer(
            os.path.join(out, "checkpoints"),
            max_to_keep=config.checkpoint.keep_checkpoints,
            include_replay=config.checkpoint.checkpoint_replay,
        )
        self.writer: MetricsWriter | None = None
        self.bar: Progress | None = None
        self.compile_s = 0.0

    def close(self) -> None:
        """Closes the progress line, the metrics writer and the checkpointer."""
        if self.bar is not None:
            self.bar.close()
            self.bar = None
        if self.writer is not None:
            self.writer.close()
            self.writer = None
        self.checkpointer.close()

    def save(self, env_steps: int, state) -> None:
        meta = {"config": self.config_dict, "host": self.host, "runs": [r.name for r in self.runs]}
        self.checkpointer.save(env_steps, state, meta)

    def start(self, resume: bool, tensorboard: bool):
        """The initial state (restored with ``resume`` if there is a checkpoint); writes
        ``config.json`` and opens the metrics writer. Returns ``(state, resumed)``."""
        program, checkpointer = self.program, self.checkpointer
        if resume and checkpointer.latest_step() is not None:
            state = self._restore()
            print(
                f"resumed from {checkpointer.directory}/{checkpointer.latest_step()}",
                file=sys.stderr,
            )
        else:
            if resume:
                print(f"no checkpoint in {checkpointer.directory}; starting fresh", file=sys.stderr)
            resume = False
            state = program.sweep.init(program.keys, program.hparams)
        env_steps = int(state.env_steps.value())
        if distributed.is_primary():  # process 0 writes the run directory's files
            self._write_config()
            self.writer = MetricsWriter(
                self.out, tensorboard=tensorboard, resume_step=env_steps if resume else None
            )
        self.best_actors = BestActors(self.out) if self.config.checkpoint.save_best_actors else None
        if self.best_actors is not None and not resume:
            self.best_actors.clear()
        return state, resume

    def _restore(self):
        program = self.program
        target = program.sweep.abstract_state(program.keys, program.hparams)
        state, meta = self.checkpointer.restore(target, config=self.config_dict)
        if state.replay is None:  # checkpoint without buffer: start from an empty one
            # Made on the devices of its runs (not all on the first one).
            empty = program.sweep.map_runs(lambda _: program.replay.init())(
                jnp.arange(len(self.runs))
            )
            state = state.replace(replay=empty)
        self.host.update(meta.get("host", {}))
        # The current --hparams win over the checkpoint's (e.g. a lower lr on resume).
        saved = jax.tree.leaves(distributed.to_host(state.hparams))
        current = jax.tree.leaves(distributed.to_host(program.hparams))
        if any(not np.array_equal(a, b) for a, b in zip(saved, current, strict=True)):
            print(
                "note: hyper-parameters differ from the checkpoint's; using the current ones",
                file=sys.stderr,
            )
        return program.sweep.place(state.replace(hparams=program.hparams))

    def _write_config(self) -> None:
        program, config = self.program, self.config
        resolved = sweep.per_run_metrics(
            {
                jax.tree_util.keystr(p).lstrip("."): v
                for p, v in jax.tree_util.tree_flatten_with_path(program.hparams)[0]
            }
        )
        write_json(
            os.path.join(self.out, "config.json"),
            {
                "config": self.config_dict,
                "runs": [dataclasses.asdict(r) | {"name": r.name} for r in self.runs],
                "hyperparams": resolved,
                "device": jax.devices()[0].device_kind,
                "num_devices": program.num_devices,
                **distributed.describe(),
                "jax_version": jax.__version__,
                "iterations_per_chunk": config.iterations_per_chunk,
                "env_steps_per_chunk": config.env_steps_per_chunk,
            },
        )

    def compile(self, state) -> Callable:
        """The compiled ``train_chunk`` of all runs (timed in ``compile_s``)."""
        compile_start = time.perf_counter()
        train_chunk = self.program.sweep.train_chunk.lower(state).compile()
        self.compile_s = time.perf_counter() - compile_start
        config = self.config
        print(
            f"compiled train_chunk for {len(self.runs)} run(s) x {config.env.num_envs} envs in "
            f"{self.compile_s:.1f} s ({config.env_steps_per_chunk} env steps per chunk)",
            file=sys.stderr,
        )
        return train_chunk

    def evaluate(self, state, env_steps: int) -> list[dict[str, float]]:
        """A periodic evaluation of every run (updates the best actors)."""
        keys = jax.vmap(jax.random.fold_in, in_axes=(0, None))(
            self.program.keys, self.host["evals"] + 1
        )
        eval_metrics = sweep.per_run_metrics(self.periodic_eval(state.agent, state.hparams, keys))
        self.host["evals"] += 1
        if self.best_actors is not None:
            self.best_actors.update(
                policy_params(state.agent), eval_scores(eval_metrics, self.runs), env_steps
            )
        return eval_metrics

    def train(self, state, train_chunk: Callable, on_chunk: Callable | None) -> _Stop:
        """Runs chunks until ``total_env_steps``, the target success, the time limit or
        Ctrl-C (then saves a checkpoint unless the state was lost mid-chunk)."""
        config, runs = self.config, self.runs
        env_steps = int(state.env_steps.value())
        next_log = _next_multiple(env_steps, config.schedule.log_interval)
        next_eval = _next_multiple(env_steps, config.evaluation.eval_interval)
        next_ckpt = _next_multiple(env_steps, config.checkpoint.checkpoint_interval)
        log_time, log_steps, eval_s = time.perf_counter(), env_steps, 0.0
        record: dict[str, Any] = {}
        reached: dict[str, Any] | None = None
        chunks = 0  # counts alike on every process (the preemption sync point)
        try:
            while env_steps < config.schedule.total_env_steps:
                state, metrics = train_chunk(state)
                per_run = sweep.per_run_metrics(metrics)
                env_steps = int(state.env_steps.value())
                check_finite(per_run, state.agent, self.nonfinite, runs, env_steps)
                check_replay(per_run, runs, env_steps)
                done = env_steps >= config.schedule.total_env_steps
                if env_steps >= next_eval and self.periodic_eval is not None:
                    eval_start = time.perf_counter()
                    eval_metrics = self.evaluate(state, env_steps)
                    per_run = [a | b for a, b in zip(per_run, eval_metrics, strict=True)]
                    reached = self._target_reached(eval_metrics, env_steps)
                    done = done or reached is not None
                    next_eval = _next_multiple(env_steps, config.evaluation.eval_interval)
                    eval_s += time.perf_counter() - eval_start
                if env_steps >= next_log or done or "eval/success_rate" in per_run[0]:
                    now = time.perf_counter()
                    record = self._record(state, per_run, env_steps, log_steps, log_time, now, eval_s)
                    if self.writer is not None:
                        self.writer.write(record)
                    log_time, log_steps, eval_s = now, env_steps, 0.0
                    next_log = _next_multiple(env_steps, config.schedule.log_interval)
                if env_steps >= next_ckpt:
                    self.save(env_steps, state)
                    next_ckpt = _next_multiple(env_steps, config.checkpoint.checkpoint_interval)
                if self.bar is not None:
                    success = np.mean([m["train/success_rate"] for m in per_run])
                    self.bar.update(env_steps, f"train success {success:.2f}")
                if on_chunk is not None:
                    on_chunk(env_steps, state, record)
                chunks += 1
                if distributed.preemption_requested(chunks):
                    if self.checkpointer.latest_step() != env_steps:
                        self.save(env_steps, state)
                    print(
                        f"SIGTERM: every process stopped at env step {env_steps}; checkpoint "
                        f"saved in {self.checkpointer.directory}; continue with --resume",
                        file=sys.stderr,
                    )
                    return _Stop(state, env_steps, "preempted", None)
                if reached is not None:
                    return _Stop(state, env_steps, "target_success", reached)
                if config.schedule.max_train_seconds is not None:
                    # Process 0's clock decides for all processes.
                    elapsed = distributed.primary_value(time.perf_counter() - self.start_time)
                    if elapsed >= config.schedule.max_train_seconds:
                        return _Stop(state, env_steps, "max_train_seconds", None)
        except KeyboardInterrupt:
            if self.bar is not None:
                self.bar.close()
                self.bar = None
            if jax.process_count() > 1:  # the others may be anywhere: no collective save
                print(
                    "\ninterrupted: with several processes Ctrl-C saves no checkpoint (the last "
                    "one is kept); SIGTERM to any process saves one for all",
                    file=sys.stderr,
                )
            elif _state_deleted(state):
                print("\ninterrupted during a chunk; the last checkpoint is kept", file=sys.stderr)
            else:
                self.save(env_steps, state)
                print(
                    f"\ninterrupted: checkpoint saved at env step {env_steps} in "
                    f"{self.checkpointer.directory}; continue with --resume",
                    file=sys.stderr,
                )
            return _Stop(state, env_steps, "interrupted", None)
        return _Stop(state, env_steps, "total_env_steps", None)

    def _target_reached(self, eval_metrics, env_steps: int) -> dict[str, Any] | None:
        target = self.config.schedule.target_success
        success = float(np.mean([m["eval/success_rate"] for m in eval_metrics]))
        if target is None or not reaches_target(success, target):
            return None
        return {
            "target_success": target,
            "eval_success_rate": success,
            "env_steps": env_steps,
            "seconds": time.perf_counter() - self.start_time,
        }

    def _record(self, state, per_run, env_steps, log_steps, log_time, now, eval_s) -> dict:
        # Training throughput: evaluation time is left out.
        rate = (env_steps - log_steps) / max(now - log_time - eval_s, 1e-9)
        record = {"env_steps": env_steps, "iteration": int(state.iteration)}
        record |= summarize(per_run)
        return record | {
            "env_steps_per_s": rate,
            "total_env_steps_per_s": rate * len(self.runs),
            "time/elapsed_s": now - self.start_time,
            "time/compile_s": self.compile_s,
            "time/eval_s": eval_s,
        }

    def finish(self, stop: _Stop) -> dict[str, Any]:
        """Last checkpoint, the final evaluation and ``final.json``."""
        if self.bar is not None:
            self.bar.close()
            self.bar = None
        if self.checkpointer.latest_step() != stop.env_steps:
            self.save(stop.env_steps, stop.state)
        if self.writer is not None:
            self.writer.close()
            self.writer = None
        final = program_lib.final_evaluation(
            self.config, stop.state, self.runs, self.policy, self.evaluator
        )
        final |= {
            "stop_reason": stop.reason,
            "target_reached": stop.reached,
            "env_steps": stop.env_steps,
            "wall_time_s": time.perf_counter() - self.start_time,
            "compile_s": self.compile_s,
            "device": jax.devices()[0].device_kind,
            "num_devices": self.program.num_devices,
            **distributed.describe(),
        }
        if distributed.is_primary():
            write_json(os.path.join(self.out, "final.json"), final)
        return final


def run(
    config: TrainConfig,
    out: str,
    *,
    resume: bool = False,
    tensorboard: bool = True,
    progress: bool = True,
    devices: int = 1,
    on_chunk: Callable[[int, Any, dict], None] | None = None,
) -> dict[str, Any]:
    """Trains all runs of ``config`` and writes the output directory (host function).

    Four parts: build the program (:func:`jaxsafe.program.build`), restore or initialise
    the state, the chunk loop, the final evaluation; the files are closed whatever
    happens.

    Args:
        config: the run configuration.
        out: output directory.
        resume: restore the last checkpoint in ``out/checkpoints``.
        tensorboard: write TensorBoard events.
        progress: progress line on stderr.
        devices: local devices to split the runs over (0: all); the run count must be a
            multiple. Results do not depend on it.
        on_chunk: test hook called after every chunk as ``on_chunk(env_steps, state,
            record)``; raising KeyboardInterrupt there acts like Ctrl-C.

    Returns:
        The contents of ``final.json``, or ``{"status": "interrupted" | "preempted",
        "env_steps"}`` (Ctrl-C; SIGTERM with several processes).
    """
    start_time = time.perf_counter()
    if config.teacher.run is not None:  # config.json then finds it from any working directory
        config = config.replace(teacher=os.path.abspath(config.teacher.run))
    # Processes started with other flags would build other programs and wait for each
    # other forever: they stop here instead.
    distributed.check_same(
        {"config": to_dict(config), "out": out, "devices": devices,
         "resume": resume},  # fmt: skip
        "flags (config, --out, --devices, --resume)",
    )
    trainer = _Trainer(program_lib.build(config, devices=devices), out, start_time)
    try:
        state, _ = trainer.start(resume, tensorboard)
        train_chunk = trainer.compile(state)
        if progress and distributed.is_primary():
            trainer.bar = Progress(config.schedule.total_env_steps, start=int(state.env_steps.value()))
        stop = trainer.train(state, train_chunk, on_chunk)
        if stop.reason in ("interrupted", "preempted"):
            return {"status": stop.reason, "env_steps": stop.env_steps}
        final = trainer.finish(stop)
    finally:
        trainer.close()
    print(_final_summary(final), file=sys.stderr)
    return final


def eval_scores(eval_metrics: list[dict[str, Any]], runs) -> list[float]:
    """Per run, the score of a periodic evaluation for ``--save-best-actors``: the mean
    return, minus the mean cost for cost mode ``reward`` (the original's eval reward of
    those runs is r - c, SPEC F)."""
    return [
        float(m["eval/episode_return"])
        - (float(m["eval/episode_cost"]) if run.cost == "reward" else 0.0)
        for m, run in zip(eval_metrics, runs, strict=True)
    ]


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


def parse_args(argv: list[str] | None = None) -> Args:
    """Two-stage parse: ``--preset`` / ``--resume`` pick the defaults, tyro the rest."""
    argv = list(sys.argv[1:] if argv is None else argv)
    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--preset", default=None)
    pre.add_argument("--out", default=Args.out)
    pre.add_argument("--resume", action="store_true")
    known, _ = pre.parse_known_args(argv)
    if known.resume and os.path.exists(os.path.join(known.out, "config.json")):
        config = load_run_config(known.out)
    elif known.preset is not None:
        config = presets.get_preset(known.preset)
    else:
        config = TrainConfig()
    if _flag_given(argv, "--sweep.cost"):
        if _flag_given(argv, "--cost"):
            raise ValueError(
                "--cost and --sweep.cost both set the cost mode; give the modes with "
                "--sweep.cost only (it trains every listed mode in one program)"
            )
        # The listed modes replace the preset's (or checkpoint's) single --cost.
        config = config.replace(cost="none")
    return tyro.cli(
        Args, args=argv, default=Args(config=config, out=known.out, preset=known.preset)
    )


def _flag_given(argv: list[str], flag: str) -> bool:
    return any(arg == flag or arg.startswith(flag + "=") for arg in argv)


def main(argv: list[str] | None = None) -> int:
    """CLI entry point; returns the exit status."""
    try:
        args = parse_args(argv)
        distributed.initialize(args.distributed)  # before JAX starts its backend
        if args.compilation_cache:
            jax.config.update(
                "jax_compilation_cache_dir", os.path.expanduser(args.compilation_cache)
            )
        result = run(
            args.config,
            args.out,
            resume=args.resume,
            tensorboard=args.tensorboard,
            progress=args.progress,
            devices=args.devices,
        )
    except (
        ValueError,
        CheckpointMismatchError,
        NonFiniteError,
        ReplayOverflowError,
        FileNotFoundError,
    ) as error:
        print(distributed.error_message(error), file=sys.stderr)
        return distributed.exit_status(1)
    except Exception as error:  # several processes: this one stops now, naming the cause
        if not distributed.stop_on_error(error):
            raise
    if result.get("status") == "preempted":  # several processes, SIGTERM: all stopped alike
        return 143
    return distributed.exit_status(130) if result.get("status") == "interrupted" else 0


if __name__ == "__main__":
    sys.exit(main())
