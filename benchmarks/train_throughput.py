"""Throughput of the whole compiled training program (env steps/s, gradient updates/s).

For every (num_envs, update ratio) pair this builds the real ``train_chunk`` of
:mod:`jaxsafe.loop` (vmapped over ``--seeds`` by :mod:`jaxsafe.sweep`), AOT-compiles it
(compile wall-clock reported), runs untimed chunks until the buffer is past
``batch_size`` and updates run, then times ``--chunks`` chunks (``--phase warmup``: the
random-action phase before the first update instead). Each row also has XLA's
memory analysis of the compiled chunk (``temp_bytes``: working memory beyond the state;
``--run-map sequential`` shows one run's copy there). The update ratio is
gradient updates per env step per agent: ``updates_per_iteration / (update_every *
num_envs)``.

Example (GPU)::

    python benchmarks/train_throughput.py --env FetchPush --num-envs 64 256 1024 \\
        --ratios 0.0625 0.25 1.0 --out benchmarks/results/push_h100.json

Small CPU check::

    python benchmarks/train_throughput.py --num-envs 8 --ratios 0.25 --hidden-dims 64 64 \\
        --feature-dim 32 --chunk-length 20 --chunks 2

The cost of the ensemble teacher in the loop (each setting with and without)::

    python -m jaxsafe.train --seeds 3 --out runs/teacher_reach
    python benchmarks/train_throughput.py --env FetchReach --network modern --feature-dim 64 \
        --hidden-dims 128 128 --num-envs 16 256 --ratios 0.0625 --teacher runs/teacher_reach

Adam leaf by leaf against one flat vector per optimiser (``--flat-optimizer`` of
jaxsafe.train), each setting with both, in one invocation::

    python benchmarks/train_throughput.py --num-envs 256 --ratios 0.0625 --flat-optimizer False True \
        --out benchmarks/results/flat_optimizer_h100.json

A preset's own program (its envs, update schedule, networks and replay; ``--seeds`` and
``--sweep-cost`` still apply, ``--num-envs``, ``--ratios`` and the network flags do not),
under each setting of XLA:GPU's autotuning, each in a process of its own (XLA reads
``XLA_FLAGS`` once; the flags of ``python -m jaxsafe.train --gpu-autotune``)::

    python benchmarks/train_throughput.py --preset push_her_wide --gpu-autotune on off no-fusion \
        --chunk-length 64 --chunks 4 --out benchmarks/results/autotune_push_h100.json

Several processes (hosts), as for ``jaxsafe.train`` (``--coordinator-address``,
``--num-processes``, ``--process-id`` or ``--distributed auto``): the ``--seeds`` agents are
split over every process's ``--devices``; the rates count all of them, and process 0
writes the JSON.

Writes JSON naming the device (``jax.devices()[0].device_kind``) and prints a table.
Not part of the test suite.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import math
import os
import sys
import time
from dataclasses import dataclass, field
from typing import Annotated, Literal

import jax
import numpy as np
import tyro
from bench_utils import device_info, rows_with_autotune, write_json

from jaxsafe import distributed, presets
from jaxsafe import program as program_lib
from jaxsafe.config import TrainConfig
from jaxsafe.config_checks import RunMap
from jaxsafe.distributed import DistributedArgs
from jaxsafe.xla_options import SETTING_FLAGS


@dataclass(frozen=True)
class Args:
    """Benchmark the compiled rollout+update program."""

    env: str = "FetchPush"
    """Env name (state observations)."""
    num_envs: tuple[int, ...] = (16, 64, 256)
    """Numbers of parallel envs per agent to measure."""
    ratios: tuple[float, ...] = (0.0625, 0.25, 1.0)
    """Gradient updates per env step (per agent)."""
    seeds: int = 1
    """Agents vmapped in the same program."""
    network: str = "thesis"
    """Network preset."""
    feature_dim: int = 1024
    """Projection width (thesis 1024)."""
    hidden_dims: tuple[int, ...] = (1024, 512, 256)
    """Hidden widths (thesis 1024 512 256)."""
    batch_size: int = 256
    """Update batch size."""
    replay_capacity: int = 100_000
    """Replay capacity per agent."""
    chunk_length: int = 100
    """Iterations per chunk (rounded up to whole update rounds)."""
    chunks: int = 3
    """Timed chunks per setting."""
    phase: Literal["learning", "warmup"] = "learning"
    """learning: time chunks once updates run. warmup: time the random-action phase
    before the first update (``init_steps`` past every timed chunk; 0 updates)."""
    cost: str = "none"
    """Cost mode (safety modes add the cost critic)."""
    devices: int = 1
    """Local devices to split the --seeds agents over (0: all; per process with several
    processes; their total must divide --seeds)."""
    run_map: tuple[RunMap, ...] = ("vmap",)
    """How the --seeds agents share the program (as --run-map of jaxsafe.train); several
    values: each setting once per value, in the same invocation."""
    flat_optimizer: tuple[bool, ...] = (False,)
    """Adam leaf by leaf (False) or on one flat vector (True, as --flat-optimizer of
    jaxsafe.train); several values: each setting once per value, in the same invocation."""
    teacher: str | None = None
    """Also measure every setting with this ensemble teacher in the loop.
    A finished state-SAC run of --env (as for jaxsafe.train --teacher);
    the table gives the rate with it over the rate without."""
    preset: str | None = None
    """Measure this preset's own program instead of the flat settings above (one row per
    --run-map value)."""
    sweep_cost: tuple[str, ...] = ()
    """With --preset: cost modes trained side by side (as --sweep.cost)."""
    gpu_autotune: tuple[str, ...] = ()
    """Each of these --gpu-autotune settings (on, off, no-fusion) in a child process of its
    own, its rows tagged with it; default: this process's XLA_FLAGS only."""
    timeout: float = 540.0
    """Seconds before a --gpu-autotune child is stopped (a timed_out row)."""
    out: str = "benchmarks/results/train_throughput.json"
    """Output JSON path."""
    distributed: Annotated[DistributedArgs, tyro.conf.arg(name="")] = field(
        default_factory=DistributedArgs
    )
    """Several processes (hosts) in one program (jaxsafe.distributed)."""


def update_schedule(ratio: float, num_envs: int) -> tuple[int, int]:
    """(updates_per_iteration, update_every) closest to ``ratio`` updates per env step."""
    per_iteration = ratio * num_envs
    if per_iteration <= 0:
        return 0, 1
    if per_iteration >= 1:
        return round(per_iteration), 1
    return 1, max(1, round(1 / per_iteration))


def preset_config(args: Args, run_map: str, flat_optimizer: bool = False) -> tuple[TrainConfig, int]:
    """``--preset``'s config for a timed program, and its untimed chunks: enough for the
    warm-up (``init_steps``) and ``batch_size`` to pass, so that updates run."""
    config = presets.get_preset(args.preset)
    every = config.schedule.update_every
    chunk_length = math.ceil(args.chunk_length / every) * every
    config = config.replace(
        seeds=args.seeds, chunk_length=chunk_length, eval_interval=0, save_best_actors=False,
        run_map=run_map, flat_optimizer=flat_optimizer,
    )  # fmt: skip
    if args.sweep_cost:
        config = config.replace(cost="none", sweep=dataclasses.replace(config.sweep, cost=args.sweep_cost))
    chunk_steps = chunk_length * config.env.num_envs
    start = max(config.schedule.init_steps, config.schedule.batch_size)
    return config, math.ceil(start / chunk_steps) + 1


def measure(
    args: Args,
    num_envs: int,
    ratio: float,
    teacher: str | None = None,
    run_map: str = "vmap",
    flat_optimizer: bool = False,
) -> dict:
    if args.preset is not None:
        config, warmup_chunks = preset_config(args, run_map, flat_optimizer)
    else:
        updates, every = update_schedule(ratio, num_envs)
        chunk_length = math.ceil(args.chunk_length / every) * every
        chunk_steps = chunk_length * num_envs
        # Untimed chunks until the buffer holds batch_size transitions (updates run from
        # the round after), or, for the warm-up phase, init_steps beyond every chunk.
        warmup_chunks = (
            math.ceil(args.batch_size / chunk_steps) if args.phase == "learning" else 1
        )
        init_steps = (
            args.batch_size if args.phase == "learning" else (args.chunks + 2) * chunk_steps
        )
        config = TrainConfig.from_flat(
            env=args.env, cost=args.cost, network=args.network, feature_dim=args.feature_dim,
            hidden_dims=args.hidden_dims, num_envs=num_envs, batch_size=args.batch_size,
            replay_capacity=args.replay_capacity, updates_per_iteration=updates,
            update_every=every, init_steps=init_steps, init_burst=False,
            chunk_length=chunk_length, eval_interval=0, seeds=args.seeds, teacher=teacher,
            run_map=run_map, flat_optimizer=flat_optimizer,
        )  # fmt: skip
    num_envs, chunk_length = config.env.num_envs, config.schedule.chunk_length
    updates, every = config.schedule.updates_per_iteration, config.schedule.update_every
    program = program_lib.build(config, devices=args.devices)  # as jaxsafe.train builds it
    runs, swept = program.runs, program.sweep
    state = jax.block_until_ready(swept.init(program.keys, program.hparams))

    start = time.perf_counter()
    compiled = swept.train_chunk.lower(state).compile()
    compile_s = time.perf_counter() - start
    memory = compiled.memory_analysis()  # XLA's own figures (None on some backends)
    replay_bytes = sum(leaf.nbytes for leaf in jax.tree.leaves(state.replay))

    for _ in range(warmup_chunks):  # untimed (learning: past batch_size, updates running)
        state, metrics = compiled(state)
    jax.block_until_ready(metrics)
    total_updates = 0.0
    start = time.perf_counter()
    for _ in range(args.chunks):
        state, metrics = compiled(state)
        total_updates += float(np.sum(distributed.to_host(metrics["train/updates"])))
    elapsed = time.perf_counter() - start
    env_steps = args.chunks * chunk_length * num_envs * len(runs)
    return {
        "env": config.env.name, "preset": args.preset, "num_envs": num_envs,
        "ratio": updates / (every * num_envs), "updates_per_iteration": updates,
        "update_every": every, "seeds": len(runs), "devices": program.num_devices,
        "teacher": teacher,
        "run_map": run_map, "flat_optimizer": flat_optimizer,
        "processes": jax.process_count(), "phase": args.phase,
        "chunk_length": chunk_length,
        "compile_s": compile_s, "seconds": elapsed, "env_steps_per_s": env_steps / elapsed,
        "updates_per_s": total_updates / elapsed,
        "replay_bytes": replay_bytes,
        "temp_bytes": None if memory is None else memory.temp_size_in_bytes,
        "argument_bytes": None if memory is None else memory.argument_size_in_bytes,
    }


def in_children(args: Args) -> list[dict]:
    """This benchmark's rows once per ``--gpu-autotune`` setting, each measured by a child
    process with that setting's ``XLA_FLAGS``; a ``timed_out`` row where it overruns."""

    def command(out: str) -> list[str]:
        child = dataclasses.replace(args, gpu_autotune=(), out=out)
        return [sys.executable, os.path.abspath(__file__), *_flags(child)]

    return [
        row
        for setting in args.gpu_autotune
        for row in rows_with_autotune(
            setting, command, key="rows", tag="gpu_autotune", timeout=args.timeout
        )
    ]


def _flags(args: Args) -> list[str]:
    """``args`` as this script's command line (every field; tuples as lists)."""
    flags = []
    for item in dataclasses.fields(args):
        value = getattr(args, item.name)
        if item.name == "distributed" or value is None:
            continue
        flag = "--" + item.name.replace("_", "-")
        if isinstance(value, tuple):
            flags += [flag, *map(str, value)] if value else []
        else:
            flags += [flag, str(value)]
    return flags


def main(args: Args) -> list[dict]:
    if args.preset is not None and args.teacher is not None:
        raise SystemExit("--teacher measures the flat settings; a --preset brings its own teacher")
    if args.sweep_cost and args.preset is None:
        raise SystemExit("--sweep-cost applies to a --preset's program")
    if args.gpu_autotune:
        unknown = [s for s in args.gpu_autotune if s not in SETTING_FLAGS]
        if unknown:
            raise SystemExit(f"--gpu-autotune {unknown}: choose from {list(SETTING_FLAGS)}")
        rows = in_children(args)
        write_json(args.out, {"device_info": device_info(), "args": json.loads(json.dumps(
            dataclasses.asdict(args))), "rows": rows})  # fmt: skip
        for row in rows:
            print(json.dumps(row))
        print(f"wrote {args.out}")
        return rows
    distributed.initialize(args.distributed)  # before JAX starts its backend
    device = jax.devices()[0]
    say = print if distributed.is_primary() else (lambda *a, **k: None)
    rows = []
    settings = itertools.product(
        args.num_envs if args.preset is None else args.num_envs[:1],
        args.ratios if args.preset is None else args.ratios[:1],
        args.run_map,
        args.flat_optimizer,
        (None, args.teacher) if args.teacher else (None,),  # innermost: the pair is adjacent
    )
    for num_envs, ratio, run_map, flat, teacher in settings:
        row = measure(args, num_envs, ratio, teacher, run_map, flat)
        if teacher is not None:  # the row before is the same setting without
            row["rate_vs_no_teacher"] = row["env_steps_per_s"] / rows[-1]["env_steps_per_s"]
        rows.append(row)
        say(json.dumps(row), flush=True)
    result = {
        "device": device.device_kind, "platform": device.platform, "jax_version": jax.__version__,
        "device_info": device_info() | distributed.describe(),
        "args": json.loads(json.dumps(dataclasses.asdict(args))), "rows": rows,
    }
    if not distributed.is_primary():
        return rows
    write_json(args.out, result)
    header = (f"{'num_envs':>8} {'ratio':>7} {'U/n':>7} {'run map':>10} {'flat opt':>8} {'teacher':>7} {'compile s':>9} "
              f"{'env steps/s':>12} {'updates/s':>10} {'vs none':>7}")
    first = rows[0] if rows else {"env": args.env, "seeds": args.seeds}  # a preset's env and runs
    print(f"\n{first['env']} on {device.device_kind} ({len(rows)} settings, "
          f"{first['seeds']} run(s) per program)")
    print(header)
    for row in rows:
        schedule = f"{row['updates_per_iteration']}/{row['update_every']}"
        versus = row.get("rate_vs_no_teacher")
        print(f"{row['num_envs']:>8} {row['ratio']:>7.4g} {schedule:>7} {row['run_map']:>10} "
              f"{'yes' if row['flat_optimizer'] else 'no':>8} "
              f"{'yes' if row['teacher'] else 'no':>7} {row['compile_s']:>9.1f} "
              f"{row['env_steps_per_s']:>12,.0f} {row['updates_per_s']:>10,.0f} "
              f"{'' if versus is None else f'{versus:.2f}x':>7}")
    print(f"wrote {args.out}")
    return rows


if __name__ == "__main__":
    main(tyro.cli(Args))
