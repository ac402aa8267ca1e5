"""Run directories that never mix two runs (host code, NOT jittable).

A training run owns the files :data:`RUN_FILES` in its ``--out``. Before training,
:func:`prepare` decides what may happen to them:

- a new run into a directory that already holds a run is refused, with a message naming
  ``--resume`` and ``--overwrite``;
- ``--overwrite`` first removes the old run's files (only those of :data:`RUN_FILES`;
  other files in the directory stay);
- ``--resume`` on a directory that holds no run (no ``config.json``) is an error naming
  the path, so a typo does not silently train a default run;
- so is ``--resume`` of a finished or exported run without checkpoints (``final.json`` or
  ``evaluation_state/``, e.g. a teacher kept in ``benchmarks/results/``), which would
  otherwise start again from env step 0 over its files.
"""

from __future__ import annotations

import os
import shutil

from jaxsafe.eval_state import EVALUATION_STATE_DIR

# The files and directories a training run writes into its --out (jaxsafe.train),
# plus evaluation.json of jaxsafe.evaluate, which describes the run's checkpoints.
RUN_FILES = (
    "config.json",
    "metrics.jsonl",
    "final.json",
    "checkpoints",
    "tb",
    "best_actors",
    "evaluation.json",
    EVALUATION_STATE_DIR,  # jaxsafe.export --evaluation-only
    "init_agent.json",  # --init-agent: where the agents came from
)
# Any one of these marks a directory as holding a run.
RUN_MARKERS = ("config.json", "metrics.jsonl", "final.json", "checkpoints", EVALUATION_STATE_DIR)


class RunDirError(ValueError):
    """The output directory does not fit the request (new run, --resume, --overwrite)."""


def run_files(out: str) -> list[str]:
    """The entries of :data:`RUN_MARKERS` present in ``out`` (an empty ``checkpoints/``,
    left by a run that stopped before writing anything, does not count)."""
    found = []
    for name in RUN_MARKERS:
        path = os.path.join(out, name)
        if os.path.isdir(path) and not os.listdir(path):
            continue
        if os.path.exists(path):
            found.append(name)
    return found


def holds_run(out: str) -> bool:
    """Whether ``out`` holds (part of) a training run."""
    return bool(run_files(out))


def has_checkpoint(run_dir: str) -> bool:
    """Whether ``run_dir/checkpoints`` holds at least one finished step.

    Read from the directory names, as orbax names them on a local file system: a
    finished step is a directory named by its step number, and one being written has a
    temporary suffix until orbax renames it. Opening orbax's ``CheckpointManager``
    instead would start JAX's backend (it asks for the process index), and ``train``
    calls this while it parses its flags, before it may set ``XLA_FLAGS`` or start
    ``jax.distributed``.
    """
    directory = os.path.join(run_dir, "checkpoints")
    if not os.path.isdir(directory):
        return False
    return any(
        name.isdigit() and os.path.isdir(os.path.join(directory, name))
        for name in os.listdir(directory)
    )


def check_resume(out: str) -> str:
    """``out/config.json`` of the run to resume.

    Raises:
        RunDirError: ``out`` is not a directory holding a run.
    """
    config = os.path.join(out, "config.json")
    if not os.path.isdir(out):
        raise RunDirError(
            f"--resume: {out} does not exist; give the --out of the run to continue "
            "(without --resume a new run starts there)"
        )
    if not os.path.exists(config):
        raise RunDirError(
            f"--resume: {out} holds no run (no config.json); give the --out of the run "
            "to continue (without --resume a new run starts there)"
        )
    # Without a checkpoint, --resume starts the run again from env step 0 (one that
    # stopped before its first); a finished or exported run would lose its files so.
    kept = [
        name for name in ("final.json", EVALUATION_STATE_DIR)
        if os.path.exists(os.path.join(out, name))
    ]  # fmt: skip
    if kept and not has_checkpoint(out):
        raise RunDirError(
            f"--resume: {out} has no checkpoint to continue from but holds a finished or "
            f"exported run ({', '.join(kept)}); starting it again would replace its files. "
            "Train into a new --out, or replace it with --overwrite instead of --resume"
        )
    return config


def prepare(out: str, *, resume: bool, overwrite: bool, remove: bool = True) -> list[str]:
    """Checks (and for ``overwrite`` empties) ``out`` before a run; returns what it removed.

    Args:
        out: the run's output directory.
        resume: the run continues the one in ``out``.
        overwrite: a new run replaces the one in ``out``.
        remove: remove the old run's files (False: check only; the other processes of a
            multi-process run, whose process 0 removes them).

    Raises:
        RunDirError: both flags; ``out`` is a file; a new run into a directory that holds
            a run; ``--resume`` of a directory that holds none.
    """
    if resume and overwrite:
        raise RunDirError(
            "--resume continues the run in --out and --overwrite deletes it: give one of them"
        )
    if os.path.exists(out) and not os.path.isdir(out):
        raise RunDirError(f"--out {out} is a file, not a directory")
    if resume:
        check_resume(out)
        return []
    found = run_files(out)
    if not found:
        return []
    if not overwrite:
        raise RunDirError(
            f"{out} already holds a run ({', '.join(found)}); continue it with --resume, "
            "replace it with --overwrite (deletes its files), or give another --out"
        )
    removed = []
    if not remove:
        return removed
    for name in RUN_FILES + tuple(f"{n}.tmp" for n in RUN_FILES):  # .tmp: write_json's
        path = os.path.join(out, name)
        if os.path.isdir(path) and not os.path.islink(path):
            shutil.rmtree(path)
        elif os.path.lexists(path):
            os.remove(path)
        else:
            continue
        removed.append(path)
    return removed
