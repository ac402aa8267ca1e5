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

From a notebook or script: ``jaxsafe.train.run(config, "runs/x")`` with a
:class:`jaxsafe.config.TrainConfig` trains and returns what ``final.json`` holds.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Annotated, Any

import jax
import tyro

from jaxsafe import distributed, presets, rundir, sweep, trace_cache
from jaxsafe import program as program_lib
from jaxsafe.checkpoint import CheckpointMismatchError
from jaxsafe.config import TrainConfig, to_dict
from jaxsafe.config_checks import merge_env_options
from jaxsafe.distributed import DistributedArgs
from jaxsafe.logging import Progress
from jaxsafe.program import load_run_config
from jaxsafe.trace_cache import TraceCache
from jaxsafe.trainer import (  # re-exported: the CLI's errors and checks
    NonFiniteError,
    ReplayOverflowError,
    Trainer,
    check_finite,
    check_replay,
    eval_scores,
    make_nonfinite_check,
    reaches_target,
)
from jaxsafe.xla_options import GpuAutotune, apply_gpu_autotune

__all__ = [
    "Args",
    "NonFiniteError",
    "ReplayOverflowError",
    "check_finite",
    "check_replay",
    "compile_only",
    "eval_scores",
    "main",
    "make_nonfinite_check",
    "parse_args",
    "reaches_target",
    "run",
]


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
    With several processes: per process. The run count must be a multiple of the
    devices in all; the results depend on it only through float rounding."""
    compilation_cache: str | None = "~/.cache/jaxsafe/jax_compilation_cache"
    """JAX persistent compilation cache directory (repeat runs skip compiling); None
    disables it."""
    trace_cache: TraceCache = "off"
    """on: keep the training chunk and the evaluations exported (jax.export) in the
    compilation cache's directory, so that a later run of the same programs, code and
    packages skips tracing them (jaxsafe.trace_cache; not with a teacher or several
    devices). Needs --compilation-cache."""
    gpu_autotune: GpuAutotune = "auto"
    """XLA:GPU's kernel autotuning while compiling: on (XLA's default), off
    (--xla_gpu_autotune_level=0; slower training), no-fusion (GEMMs and convolutions
    autotuned, fusion emitters not), auto (no-fusion with --explore-goals frontier, whose
    program took over 10 minutes to compile on an H100 with XLA's fusion autotuner; on
    otherwise). See jaxsafe.xla_options."""
    compile_only: bool = False
    """Compile the run's programs (the training chunk, the periodic and the final
    evaluation) into the compilation cache, then exit: nothing is trained and --out is
    not touched. A later run of the same flags on the same kind of machine reads them
    from the cache (to warm it before timed runs, or several variants' at once)."""
    distributed: Annotated[DistributedArgs, tyro.conf.arg(name="")] = field(
        default_factory=DistributedArgs
    )
    """Several processes (hosts) in one program (jaxsafe.distributed)."""


def compile_only(config: TrainConfig, *, devices: int = 1) -> dict[str, Any]:
    """Compiles ``config``'s training chunk and evaluations as a run of it would, from a
    fresh state, and trains nothing (``--compile-only``). The programs go to the
    persistent compilation cache when one is set; no run directory is written (the
    trainer works in a temporary directory). Returns ``{"status": "compiled",
    "compile_s", "evaluations_s"}`` (seconds: the training chunk with its tracing, then
    the evaluations)."""
    start_time = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="jaxsafe_compile_only_") as scratch:
        trainer = Trainer(program_lib.build(config, devices=devices), scratch, start_time)
        try:
            state, _ = trainer.start(False, False)
            trainer.compile(state)
            evaluations_start = time.perf_counter()
            for fn, args in trainer.evaluation_calls(state).values():
                # After its background compile (--eval-precompile; at once when off) the
                # compile reads the cache; a failure is raised here, not only noted.
                trainer.precompiler.wait(fn)
                fn.lower(*args).compile()
            evaluations_s = time.perf_counter() - evaluations_start
        finally:
            trainer.close()
    if distributed.is_primary():
        print(
            f"compiled the training chunk in {trainer.compile_s:.1f} s and the evaluations "
            f"in {evaluations_s:.1f} s; nothing trained",
            file=sys.stderr,
        )
    return {"status": "compiled", "compile_s": trainer.compile_s, "evaluations_s": evaluations_s}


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

    Four parts: build the program (:func:`jaxsafe.program.build`), restore or initialise
    the state, the chunk loop, the final evaluation; the files are closed whatever
    happens. Usable from a notebook or script as well.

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
    if config.teacher.run is not None:  # config.json then finds it from any working directory
        config = config.replace(teacher=os.path.abspath(config.teacher.run))
    # Processes started with other flags would build other programs and wait for each
    # other forever: they stop here instead.
    distributed.check_same(
        {"config": to_dict(config), "out": out, "devices": devices, "resume": resume},  # fmt: skip
        "flags (config, --out, --devices, --resume)",
    )
    init_agent = config.schedule.init_agent
    if init_agent is not None and os.path.abspath(init_agent) == os.path.abspath(out):
        raise rundir.RunDirError(
            f"--init-agent {init_agent} is --out itself; the new run would replace its source "
            "(write it to another directory)"
        )
    # Before anything is built: a refused --out costs nothing (process 0 removes files).
    rundir.prepare(out, resume=resume, overwrite=overwrite, remove=distributed.is_primary())
    distributed.barrier("jaxsafe_run_directory_prepared")
    if distributed.is_primary():
        print(
            f"building the program of {len(sweep.make_runs(config))} run(s) of "
            f"{config.env.name} ({config.agent.algo}) ...",
            file=sys.stderr,
            flush=True,
        )
        note = warm_up_note(config)
        if note and not resume:
            print(f"  note: {note}", file=sys.stderr)
    trainer = Trainer(program_lib.build(config, devices=devices), out, start_time)
    try:
        state, _ = trainer.start(resume, tensorboard)
        if progress and distributed.is_primary():
            trainer.bar = Progress(
                config.schedule.total_env_steps, start=int(state.env_steps.value())
            )
        train_chunk = trainer.compile(state)
        stop = trainer.train(state, train_chunk, on_chunk)
        if stop.reason == "interrupted":
            result = {"status": "interrupted", "env_steps": stop.env_steps,
                      "exit_status": stop.exit_status}  # fmt: skip
            return result | ({"agreed": True} if stop.agreed else {}) | (
                {"in_flight": True} if stop.in_flight else {}
            )
        try:
            final = trainer.finish(stop)
        except KeyboardInterrupt:
            print(
                f"\ninterrupted during the final evaluation; the checkpoint at env step "
                f"{stop.env_steps} is kept and --resume runs the final evaluation again",
                file=sys.stderr,
            )
            return {"status": "interrupted", "env_steps": stop.env_steps, "exit_status": 130}
    finally:
        trainer.close()
    print(_final_summary(final), file=sys.stderr)
    return final


def _final_summary(final: dict[str, Any]) -> str:
    def scores(mean: dict[str, float]) -> str:
        return (
            f"success {mean['eval/success_rate']:.3f}, return {mean['eval/episode_return']:.3f}, "
            f"cost {mean['eval/episode_cost']:.3f}"
        )

    if final.get("status") == "paused":
        return (
            f"paused by max_train_seconds at env step {final['env_steps']} after "
            f"{final['wall_time_s']:.0f} s (no final evaluation; --resume continues)"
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
    if known.resume:
        rundir.check_resume(known.out)  # a typo in --out is an error, not a new run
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
    args = tyro.cli(
        Args, args=argv, default=Args(config=config, out=known.out, preset=known.preset)
    )
    if _flag_given(argv, "--env-options") and config.env.env_options:
        # Laid over the preset's (or run's) options, not in place of them: a preset's
        # reward_type=sparse stays unless the command line sets reward_type itself.
        options = merge_env_options(config.env.env_options, args.config.env.env_options)
        args = replace(args, config=args.config.replace(env_options=options))
    return args


def _check_cache_flags(args: Args) -> None:
    """``--trace-cache`` and ``--compile-only`` against the other run flags."""
    if args.trace_cache == "on" and not args.compilation_cache:
        raise ValueError(
            "--trace-cache on keeps its exported programs in the compilation cache's "
            "directory: give --compilation-cache DIR too"
        )
    if not args.compile_only:
        return
    if args.resume or args.overwrite:
        raise ValueError(
            "--compile-only trains nothing and leaves --out alone; drop --resume and "
            "--overwrite"
        )
    if not args.compilation_cache:
        raise ValueError(
            "--compile-only needs --compilation-cache: without a cache its programs are "
            "lost when it exits"
        )


def warm_up_note(config) -> str | None:
    """A line for the log when the warm-up does not act at random (``--init-policy
    scripted``, which some presets bring), else None."""
    schedule = config.schedule
    if schedule.init_policy != "scripted" or schedule.init_steps <= 0:
        return None
    return (
        f"the first {schedule.init_steps:,} env steps act with the scripted policy plus noise "
        f"{schedule.init_noise} (--init-policy scripted, a diagnostic), not at random "
        "(--init-policy random)"
    )


def _flag_given(argv: list[str], flag: str) -> bool:
    return any(arg == flag or arg.startswith(flag + "=") for arg in argv)


def main(argv: list[str] | None = None, on_chunk: Callable | None = None) -> int:
    """CLI entry point; returns the exit status: 0 finished, 1 an error (one line naming
    what is wrong), 130 after Ctrl-C, 143 after SIGTERM. ``on_chunk``: see :func:`run`."""
    try:
        args = parse_args(argv)
        _check_cache_flags(args)
        note = apply_gpu_autotune(args.gpu_autotune, args.config)  # before the backend
        if note:
            print(f"  note: {note}", file=sys.stderr)
        distributed.initialize(args.distributed)  # before JAX starts its backend
        if args.compilation_cache:
            jax.config.update(
                "jax_compilation_cache_dir", os.path.expanduser(args.compilation_cache)
            )
        trace_cache.configure(
            os.path.expanduser(args.compilation_cache) if args.trace_cache == "on" else None
        )
        if args.compile_only:
            compile_only(args.config, devices=args.devices)
            return 0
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
        print(distributed.error_message(error), file=sys.stderr)
        return distributed.exit_status(1)
    except KeyboardInterrupt:  # Ctrl-C before or after the chunk loop: nothing to save
        print("\ninterrupted (outside the training loop; no new checkpoint)", file=sys.stderr)
        return distributed.exit_status(130)
    except Exception as error:  # several processes: this one stops now, naming the cause
        if not distributed.stop_on_error(error):
            raise
    if result.get("status") == "interrupted":
        code = int(result.get("exit_status", 130))
        # Several processes that stopped together exit normally (JAX's shutdown barrier);
        # a chunk still computing (a second signal) is left behind, its files closed.
        if result.get("agreed"):
            return code
        return distributed.exit_status(code, at_once=bool(result.get("in_flight")))
    return 0


if __name__ == "__main__":
    sys.exit(main())
