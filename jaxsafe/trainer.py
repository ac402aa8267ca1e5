"""The host side of one training run (:class:`Trainer`): restore, chunk loop with its
checks, logging, evaluations, checkpoints and stop requests, then the final evaluation.
:func:`jaxsafe.train.run` drives it. Host code, NOT jittable.
"""

from __future__ import annotations

import dataclasses
import os
import sys
import time
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxsafe import distributed, precompile, sweep, trace_cache
from jaxsafe import program as program_lib
from jaxsafe.algos.common import policy_params
from jaxsafe.best_actors import BestActors
from jaxsafe.checkpoint import Checkpointer, SaveSchedule
from jaxsafe.config import TrainConfig, to_dict
from jaxsafe.evaluation import default_policy, final_eval_keys
from jaxsafe.logging import MetricsWriter, Progress, summarize, write_json
from jaxsafe.signals import StopRequests
from jaxsafe.warm_start import warm_start


class NonFiniteError(RuntimeError):
    """A loss, metric or parameter became NaN/inf."""


class ReplayOverflowError(RuntimeError):
    """The pixel replay overwrote frames of stored transitions (episodes too short)."""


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


def _ready(tree) -> bool:
    """Whether every array of ``tree`` is computed (False while a chunk is in flight)."""
    return all(getattr(leaf, "is_ready", lambda: True)() for leaf in jax.tree.leaves(tree))


def _state_deleted(state) -> bool:
    return any(getattr(leaf, "is_deleted", lambda: False)() for leaf in jax.tree.leaves(state))


class Stop(NamedTuple):
    """How the chunk loop ended."""

    state: Any
    env_steps: int
    reason: str  # total_env_steps, target_success, max_train_seconds or interrupted
    reached: dict[str, Any] | None
    exit_status: int = 0  # interrupted: 130 (SIGINT) or 143 (SIGTERM)
    agreed: bool = False  # interrupted: every process stopped at the same chunk
    in_flight: bool = False  # interrupted while a chunk computes (exit without waiting)


def _next_multiple(value: int, interval: int) -> int | float:
    return (value // interval + 1) * interval if interval > 0 else float("inf")


class Trainer:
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
        # --eval-precompile: the evaluations compile beside the training chunk (nothing
        # is submitted when off, and waiting then returns at once).
        self.precompiler = precompile.Precompiler()
        self.nonfinite = make_nonfinite_check()
        os.makedirs(out, exist_ok=True)
        self.checkpointer = Checkpointer(
            os.path.join(out, "checkpoints"),
            max_to_keep=config.checkpoint.keep_checkpoints,
            include_replay=config.checkpoint.checkpoint_replay,
            background=config.checkpoint.checkpoint_background,
        )
        self.writer: MetricsWriter | None = None
        self.bar: Progress | None = None
        self.compile_s = 0.0
        self.trace_s = 0.0
        self.trace_cache_status = "off"
        self.schedule: SaveSchedule | None = None  # set by start()

    def close(self) -> None:
        """Closes the progress line, the metrics writer and the checkpointer."""
        if self.bar is not None:
            self.bar.close()
            self.bar = None
        if self.writer is not None:
            self.writer.close()
            self.writer = None
        self.checkpointer.close()

    def save(self, state, wait: bool = True) -> int:
        """A checkpoint of ``state``, labelled with the env step it holds (once per step;
        every process calls it). Returns the step. ``wait=False``: a background write
        may still be running on return (the periodic checkpoints)."""
        step = int(state.env_steps.value())
        if step not in self.checkpointer.all_steps():
            meta = {
                "config": self.config_dict,
                "host": self.host,
                "runs": [r.name for r in self.runs],
            }
            self.checkpointer.save(step, state, meta)
        if wait:
            self.checkpointer.wait()
        self.schedule.saved(step)
        return step

    def say(self, text: str) -> None:
        """A line of its own naming what runs now (``text ...``), with or without the bar."""
        if not distributed.is_primary():
            return
        if self.bar is not None:
            self.bar.phase(text)
        else:
            print(f"{text} ...", file=sys.stderr, flush=True)

    def start(self, resume: bool, tensorboard: bool):
        """The initial state (restored with ``resume`` if there is a checkpoint); writes
        ``config.json`` and opens the metrics writer. Returns ``(state, resumed)``."""
        program, checkpointer = self.program, self.checkpointer
        if resume and checkpointer.all_steps():
            state = self._restore()  # the newest readable checkpoint
            for path in checkpointer.set_aside(checkpointer.unreadable_steps):
                print(f"note: moved the unreadable checkpoint to {path}", file=sys.stderr)
            print(
                f"resumed from {checkpointer.step_path(checkpointer.restored_step)}",
                file=sys.stderr,
            )
        else:
            if resume:
                print(
                    f"note: {checkpointer.directory} holds no checkpoint yet (the run stopped "
                    "before its first); starting it again from env step 0 with its config.json",
                    file=sys.stderr,
                )
            resume = False
            state = program.sweep.init(program.keys, program.hparams)
            schedule = self.config.schedule
            if schedule.init_agent is not None:
                state, warm = warm_start(
                    state, self.runs, schedule.init_agent, schedule.init_agent_runs
                )
                state = program.sweep.place(state)
                print(
                    f"agents from {warm['init_agent']} at env step {warm['source_env_steps']} "
                    f"(source runs {', '.join(dict.fromkeys(warm['source_runs']))})",
                    file=sys.stderr,
                )
                if distributed.is_primary():
                    write_json(os.path.join(self.out, "init_agent.json"), warm)
        env_steps = int(state.env_steps.value())
        checkpoint = self.config.checkpoint
        self.schedule = SaveSchedule(
            env_steps,
            interval=checkpoint.checkpoint_interval,
            at_eval=checkpoint.checkpoint_at_eval,
            minutes=checkpoint.checkpoint_minutes,
        )
        if distributed.is_primary():  # process 0 writes the run directory's files
            final = os.path.join(self.out, "final.json")
            if os.path.exists(final):  # a resumed run: it describes an earlier end
                os.remove(final)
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
        state, meta = self.checkpointer.restore(
            target, config=self.config_dict, hparams=program.hparams
        )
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
        config = self.config
        self.say(
            f"compiling the training program ({len(self.runs)} run(s) x {config.env.num_envs} "
            f"envs, {config.env_steps_per_chunk} env steps per chunk"
            + {"sequential": ", runs in turn)", "single": ", one run per device)"}.get(
                self.program.run_map, ")"
            )
        )
        planned = config.num_chunks * config.env_steps_per_chunk
        if planned != config.schedule.total_env_steps and distributed.is_primary():
            print(
                f"  note: total_env_steps {config.schedule.total_env_steps:,} is not a whole "
                f"number of chunks of {config.env_steps_per_chunk:,} env steps; the run "
                f"stops after {planned:,} (set --log-interval or --chunk-length to change "
                "the chunk)",
                file=sys.stderr,
            )
        compile_start = time.perf_counter()
        lowered, self.trace_cache_status = trace_cache.lower(
            self.program.sweep.train_chunk, (state,), name="train_chunk",
            config=self.config_dict, donate=True,
        )  # fmt: skip
        # Tracing and lowering (Python, every process start) apart from XLA's compile or
        # the compilation cache's read: a resumed run with a warm cache pays the first.
        self.trace_s = time.perf_counter() - compile_start
        # Before the chunk's XLA compile: the evaluations compile beside it, not beside
        # the first chunks (in one cold pair on one H200, a run compiling them during its
        # first chunks trained 17 % fewer env steps in the same 95 s).
        self._precompile_evaluations(state)
        train_chunk = lowered.compile()
        self.compile_s = time.perf_counter() - compile_start
        if distributed.is_primary():
            print(
                f"  compiled in {self.compile_s:.1f} s ({self.trace_s:.1f} s of it tracing "
                "and lowering" + trace_cache.NOTES[self.trace_cache_status] + ")",
                file=sys.stderr,
            )
        return train_chunk

    def evaluation_calls(self, state) -> dict[str, tuple[Callable, tuple]]:
        """``{name: (function, arguments)}`` of the next periodic evaluation (when there
        are periodic evaluations) and of the final evaluation's main program, for
        ``state``'s agents."""
        args = (state.agent, state.hparams)
        calls = {}
        if self.periodic_eval is not None:
            keys = self._eval_keys(self.host["evals"] + 1)
            calls["periodic evaluation"] = (self.periodic_eval, (*args, keys))
        evaluation = self.config.evaluation
        final = self.evaluator(evaluation.final_eval_episodes, self.policy, "eval")
        keys = final_eval_keys(evaluation.eval_seed, len(self.runs))
        calls["final evaluation"] = (final, (*args, keys))
        return calls

    def _precompile_evaluations(self, state) -> None:
        """Starts compiling the evaluations of :meth:`evaluation_calls` in the background,
        while the training chunk compiles (their arguments made abstract now: the chunks
        donate ``state``'s buffers)."""
        if not precompile.enabled(self.config.evaluation.eval_precompile):
            return
        for name, (fn, args) in self.evaluation_calls(state).items():
            self.precompiler.submit(fn, name, *args)
        self.precompiler.start()

    def _eval_keys(self, evaluation: int):
        """The keys of periodic evaluation number ``evaluation`` (1, 2, ...)."""
        return jax.vmap(jax.random.fold_in, in_axes=(0, None))(self.program.keys, evaluation)

    def evaluate(self, state, env_steps: int) -> list[dict[str, float]]:
        """A periodic evaluation of every run (updates the best actors)."""
        keys = self._eval_keys(self.host["evals"] + 1)
        self.precompiler.wait(self.periodic_eval)
        eval_metrics = sweep.per_run_metrics(self.periodic_eval(state.agent, state.hparams, keys))
        self.host["evals"] += 1
        if self.best_actors is not None:
            self.best_actors.update(
                policy_params(state.agent),
                eval_scores(eval_metrics, self.runs, self.config.checkpoint.best_actor_score),
                env_steps,
            )
        return eval_metrics

    def train(self, state, train_chunk: Callable, on_chunk: Callable | None) -> Stop:
        """Runs chunks until ``total_env_steps``, the target success, the time limit or a
        stop request (Ctrl-C/SIGTERM: after the chunk in progress and its host work, then
        a checkpoint; a second signal: at once, see :meth:`_interrupted`)."""
        config, runs = self.config, self.runs
        env_steps = int(state.env_steps.value())
        next_log = _next_multiple(env_steps, config.schedule.log_interval)
        next_eval = _next_multiple(env_steps, config.evaluation.eval_interval)
        log_time, log_steps, eval_s, checkpoint_s = time.perf_counter(), env_steps, 0.0, 0.0
        last_eval_s = 0.0  # the latest periodic evaluation's seconds (for the ETA)
        self.completed = env_steps  # the step whose records, evaluation and checks are done
        record: dict[str, Any] = {}
        reached: dict[str, Any] | None = None
        stop = StopRequests()
        try:
            with stop:
                while env_steps < config.schedule.total_env_steps:
                    chunk_start = time.perf_counter()
                    state, metrics = train_chunk(state)
                    per_run = sweep.per_run_metrics(metrics)  # waits for the chunk
                    env_steps = int(state.env_steps.value())
                    chunk_s = time.perf_counter() - chunk_start
                    check_finite(per_run, state.agent, self.nonfinite, runs, env_steps)
                    check_replay(per_run, runs, env_steps)
                    done = env_steps >= config.schedule.total_env_steps
                    evaluated = env_steps >= next_eval and self.periodic_eval is not None
                    if evaluated:
                        if self.bar is not None:
                            self.bar.status(f"periodic evaluation at env step {env_steps:,} ...")
                        eval_start = time.perf_counter()
                        eval_metrics = self.evaluate(state, env_steps)
                        per_run = [a | b for a, b in zip(per_run, eval_metrics, strict=True)]
                        reached = self._target_reached(eval_metrics, env_steps)
                        done = done or reached is not None
                        next_eval = _next_multiple(env_steps, config.evaluation.eval_interval)
                        last_eval_s = time.perf_counter() - eval_start
                        eval_s += last_eval_s
                    if env_steps >= next_log or done or "eval/success_rate" in per_run[0]:
                        now = time.perf_counter()
                        busy = {"time/eval_s": eval_s, "time/checkpoint_s": checkpoint_s}
                        record = self._record(
                            state, per_run, env_steps, log_steps, log_time, now, busy
                        )
                        if self.writer is not None:
                            self.writer.write(record)
                        log_time, log_steps, eval_s, checkpoint_s = now, env_steps, 0.0, 0.0
                        next_log = _next_multiple(env_steps, config.schedule.log_interval)
                    # Any process's clock or signal decides for all (they save together).
                    if distributed.any_process(self.schedule.due(env_steps, evaluated)):
                        save_start = time.perf_counter()
                        self.save(state, wait=False)
                        checkpoint_s += time.perf_counter() - save_start
                    self.completed = env_steps
                    if self.bar is not None:
                        success = np.mean([m["train/success_rate"] for m in per_run])
                        self.bar.update(
                            env_steps,
                            f"train success {success:.2f}",
                            chunk_seconds=chunk_s,
                            pending_seconds=_evals_after(env_steps, config) * last_eval_s,
                        )
                    if on_chunk is not None:
                        on_chunk(env_steps, state, record)
                    if reached is not None:
                        return Stop(state, env_steps, "target_success", reached)
                    if config.schedule.max_train_seconds is not None:
                        # Process 0's clock decides for all processes.
                        elapsed = distributed.primary_value(time.perf_counter() - self.start_time)
                        if elapsed >= config.schedule.max_train_seconds:
                            return Stop(state, env_steps, "max_train_seconds", None)
                    if distributed.any_process(stop.requested):
                        break  # this chunk is complete: its state is the one to keep
        except KeyboardInterrupt:
            return self._interrupted(state, stop.exit_status or 130)
        if distributed.any_process(stop.requested):
            step = self.save(state)
            if self.bar is not None:
                self.bar.close()
                self.bar = None
            print(
                f"stopped by {stop.name or 'another process'}: checkpoint saved at env step "
                f"{step} in {self.checkpointer.directory}; continue with --resume",
                file=sys.stderr,
            )
            return Stop(state, step, "interrupted", None, stop.exit_status or 143, agreed=True)
        return Stop(state, env_steps, "total_env_steps", None)

    def _interrupted(self, state, exit_status: int) -> Stop:
        """A second Ctrl-C/SIGTERM (or a KeyboardInterrupt from ``on_chunk``): a
        checkpoint only if the state is intact and its host work done. A chunk still
        computing is left behind (``in_flight``: the CLI exits without waiting for it).
        ``exit_status``: 128 + the first signal's number (130 when there was none)."""
        if self.bar is not None:
            self.bar.close()
            self.bar = None
        in_flight = not _ready(state)  # read once: the branch and the exit agree
        if jax.process_count() > 1:  # the others may be anywhere: no collective save
            step = self.checkpointer.latest_step()
            print(
                f"\ninterrupted: with several processes a second signal saves nothing; the "
                f"last checkpoint (env step {step}) is kept",
                file=sys.stderr,
            )
        elif (
            not in_flight  # a chunk still computing is not waited for
            and not _state_deleted(state)
            and int(state.env_steps.value()) == self.completed
        ):
            step = self.save(state)
            print(
                f"\ninterrupted: checkpoint saved at env step {step} in "
                f"{self.checkpointer.directory}; continue with --resume",
                file=sys.stderr,
            )
        else:  # mid-chunk: computing, gone, or its records are not written
            step = self.checkpointer.latest_step()
            print(
                f"\ninterrupted during a chunk; the last checkpoint (env step {step}) is kept",
                file=sys.stderr,
            )
        return Stop(state, step, "interrupted", None, exit_status, in_flight=in_flight)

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

    def _record(self, state, per_run, env_steps, log_steps, log_time, now, busy) -> dict:
        # Training throughput: the evaluation and checkpoint seconds (busy) are left out.
        rate = (env_steps - log_steps) / max(now - log_time - sum(busy.values()), 1e-9)
        record = {"env_steps": env_steps, "iteration": int(state.iteration)}
        record |= summarize(per_run)
        return record | {
            "env_steps_per_s": rate,
            "total_env_steps_per_s": rate * len(self.runs),
            "time/elapsed_s": now - self.start_time,
            "time/compile_s": self.compile_s,
            **busy,
        }

    def finish(self, stop: Stop) -> dict[str, Any]:
        """Last checkpoint, the final evaluation and ``final.json``."""
        if self.bar is not None:
            self.bar.close()
            self.bar = None
        self.save(stop.state)  # the last state (unless a checkpoint holds it already)
        if self.writer is not None:
            self.writer.close()
            self.writer = None
        evaluation = self.config.evaluation
        if stop.reason == "max_train_seconds" and not self.config.schedule.eval_at_time_limit:
            final = {"status": "paused"}  # --resume continues; no evaluation until the end
        else:
            self.say(
                f"final evaluation ({evaluation.final_eval_episodes} episodes per run, "
                f"{len(self.runs)} run(s))"
            )
            eval_start = time.perf_counter()
            episodes = evaluation.final_eval_episodes
            self.precompiler.wait(self.evaluator(episodes, self.policy, "eval"))
            final = program_lib.final_evaluation(
                self.config, stop.state, self.runs, self.policy, self.evaluator
            )
            if distributed.is_primary():
                print(f"  done in {time.perf_counter() - eval_start:.1f} s", file=sys.stderr)
        final |= {
            "stop_reason": stop.reason,
            "target_reached": stop.reached,
            "env_steps": stop.env_steps,
            "wall_time_s": time.perf_counter() - self.start_time,
            "compile_s": self.compile_s,
            "trace_s": self.trace_s,
            "trace_cache": self.trace_cache_status,
            "device": jax.devices()[0].device_kind,
            "num_devices": self.program.num_devices,
            "run_map": self.program.run_map,
            **distributed.describe(),
            "device_info": distributed.device_info(),
        }
        if distributed.is_primary():
            write_json(os.path.join(self.out, "final.json"), final)
        return final


def _evals_after(env_steps: int, config: TrainConfig) -> int:
    """Periodic evaluations still to come after ``env_steps`` (for the ETA)."""
    interval = config.evaluation.eval_interval
    if interval <= 0:
        return 0
    return config.schedule.total_env_steps // interval - env_steps // interval


def eval_scores(eval_metrics: list[dict[str, Any]], runs, rule: str = "thesis") -> list[float]:
    """Per run, the score of a periodic evaluation for ``--save-best-actors``: the mean
    return, minus the mean cost for cost mode ``reward`` (rule ``thesis``: the original's
    eval reward of those runs is r - c, SPEC F) or for every run (``return_minus_cost``)."""
    return [
        float(m["eval/episode_return"])
        - (float(m["eval/episode_cost"]) if rule != "thesis" or run.cost == "reward" else 0.0)
        for m, run in zip(eval_metrics, runs, strict=True)
    ]
