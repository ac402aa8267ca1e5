"""``python -m jaxsafe.export RUN OUT``: a copy of a run without its replay buffers.

A FetchPushBarrier program of 12 agents with a million-transition buffer each writes
checkpoints of 3.3 GB, nearly all of it replay. To evaluate its agents on another machine
(``jaxsafe.evaluate``, the Table 5.5 grid, videos), or to keep them, the buffer is not
needed. This writes a new run directory ``OUT`` with the run's files (``config.json``,
``metrics.jsonl``, ``final.json``, ``evaluation*.json``, ``best_actors/``) and one
checkpoint (the newest readable one, or ``--step``) holding the whole train state except
the replay buffer: the parameters, optimiser moments, temperatures, multipliers,
observation normaliser, env states and counters, with the host metadata (evaluation
history) of the original.

``jaxsafe.evaluate OUT`` gives the results ``jaxsafe.evaluate RUN`` gives (the evaluation
does not read the buffer). ``jaxsafe.train --resume --out OUT`` continues training from an
empty buffer, as a run trained with ``--no-checkpoint-replay`` does (not bit-identical to
continuing ``RUN``). ``OUT`` must not hold a run; ``RUN`` is only read.

``--evaluation-only`` writes no checkpoint but ``OUT/evaluation_state/``
(:mod:`jaxsafe.eval_state`): the agents without optimiser states and target networks,
and no envs. That is what ``jaxsafe.evaluate`` reads, so its results are the same; for
the 12-agent FetchPushBarrier program it is 34 MB against 307 MB for the checkpoint without
the replay (``benchmarks/state_sizes.py``). Training cannot continue from it.
"""

from __future__ import annotations

import os
import shutil
import sys
from dataclasses import dataclass
from typing import Annotated

import tyro

from jaxsafe import program as program_lib
from jaxsafe import rundir
from jaxsafe.checkpoint import Checkpointer, CheckpointMismatchError, CheckpointReadError
from jaxsafe.eval_state import EvaluationState

COPIED_FILES = ("config.json", "metrics.jsonl", "final.json")
"""Files of a run directory copied as they are (with ``evaluation*.json`` and
``best_actors/``)."""


@dataclass(frozen=True)
class ExportArgs:
    """Copy a jaxsafe training run without its replay buffers."""

    run: Annotated[str, tyro.conf.Positional, tyro.conf.arg(metavar="RUN")]
    """The training run's output directory (its --out: config.json, checkpoints/)."""
    out: Annotated[str, tyro.conf.Positional, tyro.conf.arg(metavar="OUT")]
    """The new run directory (must not hold a run)."""
    step: int | None = None
    """Checkpoint to export (env steps); default: the newest readable one."""
    evaluation_only: bool = False
    """Keep only what jaxsafe.evaluate reads (jaxsafe.eval_state): no optimiser states,
    target networks or envs; OUT cannot be resumed."""


def export_run(
    run: str, out: str, step: int | None = None, evaluation_only: bool = False
) -> int:
    """Writes ``out`` (see the module docstring); returns the exported checkpoint's step.

    Raises:
        RunDirError: ``out`` holds a run, or is ``run`` itself.
        FileNotFoundError: ``run`` has no config.json, or no checkpoint (at ``step``).
        CheckpointMismatchError, CheckpointReadError: the checkpoint cannot be restored.
    """
    if os.path.abspath(out) == os.path.abspath(run):
        raise rundir.RunDirError(f"the export's OUT {out} is the run itself; name a new directory")
    if rundir.holds_run(out):
        raise rundir.RunDirError(
            f"{out} already holds a run ({', '.join(rundir.run_files(out))}); "
            "name a new directory for the export"
        )
    restored = program_lib.restore_run(run, step=step)
    os.makedirs(out, exist_ok=True)
    for name in sorted(os.listdir(run)):
        if name in COPIED_FILES or (name.startswith("evaluation") and name.endswith(".json")):
            shutil.copy2(os.path.join(run, name), os.path.join(out, name))
    if os.path.isdir(os.path.join(run, "best_actors")):
        shutil.copytree(os.path.join(run, "best_actors"), os.path.join(out, "best_actors"))
    if evaluation_only:
        EvaluationState(out).save(restored.step, restored.state, source=os.path.normpath(run))
        return restored.step
    reader = Checkpointer(os.path.join(run, "checkpoints"), read_only=True)
    try:  # the host metadata (evaluation history) goes with the checkpoint
        meta = reader.read_meta(restored.step)
    finally:
        reader.close()
    writer = Checkpointer(os.path.join(out, "checkpoints"), max_to_keep=1, include_replay=False)
    try:
        kept = {k: v for k, v in meta.items() if k not in ("layout", "include_replay")}
        writer.save(restored.step, restored.state, kept)
    finally:
        writer.close()
    return restored.step


def main(argv: list[str] | None = None) -> int:
    """CLI entry point; returns the exit status (1 with a one-line message on bad input)."""
    args = tyro.cli(ExportArgs, args=argv)
    try:
        step = export_run(args.run, args.out, args.step, args.evaluation_only)
    except (
        ValueError,
        FileNotFoundError,
        CheckpointMismatchError,
        CheckpointReadError,
    ) as error:
        print(f"error: {error}", file=sys.stderr)
        return 1
    what = "the evaluation state" if args.evaluation_only else "checkpoint"
    print(f"wrote {args.out}: {what} at env step {step} without the replay", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
