"""Reproduce one thesis table: run its programs, then print it next to the thesis.

::

    python experiments/reproduce.py 5.3 --budget-seconds 3600 --out runs/tables --dry-run
    python experiments/reproduce.py 5.3 --budget-seconds 3600 --out runs/tables
    python experiments/reproduce.py 5.3 --budget-seconds 3600 --out runs/tables --resume

Every program is a subprocess, ``python -m jaxsafe.train --preset P FLAGS --out DIR/SUB
--max-train-seconds T`` or ``python -m jaxsafe.evaluate DIR/SUB FLAGS`` (the repository
root of this file is put first on their PYTHONPATH); ``PLANS`` of
:mod:`experiments.reproduce_plans` lists them, per protocol and table, in one place.
``--budget-seconds S`` is split over the training programs that still have to run, in
proportion to their ``share`` (1 unless the plan gives another), and reaches each as
``--max-train-seconds``: the trainer stops at the first chunk boundary after it (compile
included) and then runs its final evaluation, so a call takes longer than S by the final
evaluations, the ``jaxsafe.evaluate`` steps and up to one chunk per program.
``--only SUB ...`` runs a subset (to spread a table over several GPU jobs);
``--train-flags '...'`` adds flags to every training command (e.g. ``--devices 0``).

Run directories: a program whose final.json says it reached its end (``total_env_steps``
or ``target_success``) is skipped; one that stopped at its budget, or has a config.json and
no final.json, continues with ``--resume`` (without it the call refuses to start). A student
runs only once its teacher's directory has a final.json. An evaluate step runs when its
output is missing or older than the run's final.json. ``DIR/reproduce.json`` records the
protocol (one per DIR) and every command with its exit status and seconds. The teachers'
subdirectories are shared by the tables of one DIR. At the end the table's printer runs
(``table51.py``, ``table54.py`` or ``pixel_tables.py``; JSON in ``DIR/table5N.json``),
followed by one line per program: status, env steps, wall-clock, device.

The protocols and their programs are listed in :mod:`experiments.reproduce_plans`.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import sys
import time
from datetime import UTC, datetime
from typing import Any

REPO_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if __package__ in (None, ""):  # run as a script: make ``experiments`` importable
    sys.path.insert(0, REPO_ROOT)

from experiments import pixel_tables, rundirs, table51, table54  # noqa: E402
from experiments.reproduce_plans import (  # noqa: E402
    ALIASES,
    PLANS,
    PROTOCOLS,
    TABLES,
    TEACHER_FLAGS,
    Evaluate,
    Step,
    Train,
)

# --- commands -----------------------------------------------------------------------------


def _flags(step: Step, out: str) -> list[str]:
    return [flag.replace("{out}", out) for flag in shlex.split(step.flags)]


def train_command(
    step: Train, out: str, seconds: float, resume: bool, extra: str = ""
) -> list[str]:
    """The argv of a training program (``python`` = this interpreter); ``extra``: flags
    appended (``--train-flags``)."""
    argv = ["python", "-m", "jaxsafe.train", "--preset", step.preset, *_flags(step, out)]
    argv += shlex.split(extra)
    argv += ["--out", os.path.join(out, step.out), "--max-train-seconds", f"{seconds:.0f}"]
    return argv + (["--resume"] if resume else [])


def evaluate_command(step: Evaluate, out: str) -> list[str]:
    return ["python", "-m", "jaxsafe.evaluate", os.path.join(out, step.run), *_flags(step, out)]


def train_state(path: str) -> str:
    """``new`` (no run yet), ``done`` (reached its end) or ``resumable``."""
    if not os.path.exists(os.path.join(path, "config.json")):
        return "new"
    return "done" if rundirs.is_complete(rundirs.read_run(path)) else "resumable"


def budgets(steps: list[Train], budget: float) -> dict[str, float]:
    """Each program's ``--max-train-seconds``: ``budget`` split by ``share``."""
    total = sum(step.share for step in steps)
    return {step.out: budget * step.share / total for step in steps}


def _evaluation_fresh(out: str, step: Evaluate) -> bool:
    """The step's output exists and is not older than its run's final.json."""
    output = os.path.join(out, step.run, step.output)
    final = os.path.join(out, step.run, "final.json")
    if not (os.path.exists(output) and os.path.exists(final)):
        return False
    return os.path.getmtime(output) >= os.path.getmtime(final)


# --- printers -----------------------------------------------------------------------------


def printer(table: str, out: str, steps: tuple[Step, ...], existing_only: bool):
    """``(module, argv)`` of the table's printer over the plan's run directories (with
    ``existing_only``: those that hold the files it reads); argv None if none do."""
    table = ALIASES.get(table, table)
    json_out = ["--out", os.path.join(out, f"table{table.replace('.', '')}.json")]
    if table == "5.1":
        argv = []
        for step in steps:
            if isinstance(step, Evaluate) and step.run in TEACHER_FLAGS:
                path = os.path.join(out, step.run)
                if not existing_only or os.path.exists(os.path.join(path, step.output)):
                    argv += [TEACHER_FLAGS[step.run], path]
        return table51, (argv + json_out if argv else None)
    if table == "5.4":
        paths = [os.path.join(out, s.out) for s in steps if isinstance(s, Train)]
        if existing_only:
            paths = [p for p in paths if os.path.exists(os.path.join(p, "final.json"))]
        return table54, ([*paths, *json_out] if paths else None)
    students = [
        os.path.join(out, step.out)
        for step in steps
        if isinstance(step, Train) and step.out not in TEACHER_FLAGS
    ]
    if existing_only:
        students = [p for p in students if os.path.exists(os.path.join(p, "config.json"))]
    return pixel_tables, [table, *students, *json_out]


# --- running ------------------------------------------------------------------------------


def _log_path(out: str) -> str:
    return os.path.join(out, "reproduce.json")


def _check_protocol(out: str, protocol: str) -> dict[str, Any]:
    path = _log_path(out)
    log = rundirs.load_json(path) if os.path.exists(path) else {"protocol": protocol, "calls": []}
    if log.get("protocol") != protocol:
        raise ValueError(
            f"{out} holds runs of the {log.get('protocol')!r} protocol ({path}); use another "
            f"--out for --protocol {protocol}"
        )
    return log


def _write_log(out: str, log: dict[str, Any]) -> None:
    os.makedirs(out, exist_ok=True)
    tmp = _log_path(out) + ".tmp"
    with open(tmp, "w") as f:
        json.dump(log, f, indent=1)
    os.replace(tmp, _log_path(out))


def _execute(argv: list[str]) -> int:
    """Runs one program of the table (:func:`experiments.rundirs.execute`)."""
    return rundirs.execute(argv, "reproduce")


def _select(steps: tuple[Step, ...], only: list[str] | None) -> tuple[Step, ...]:
    if not only:
        return steps
    names = [step.out if isinstance(step, Train) else step.run for step in steps]
    unknown = [name for name in only if name not in names]
    if unknown:
        raise ValueError(
            f"--only {unknown}: not a program of this table; its programs: "
            f"{list(dict.fromkeys(names))}"
        )
    return tuple(step for step, name in zip(steps, names, strict=True) if name in only)


def plan(args: argparse.Namespace) -> list[tuple[Step, str, list[str] | None]]:
    """``(step, note, argv)`` per selected step; argv None for a step that is skipped now.

    Raises:
        ValueError: a run directory holds an unfinished run and ``--resume`` is not given.
    """
    steps = _select(PLANS[args.protocol][ALIASES.get(args.table, args.table)], args.only)
    states = {
        s.out: train_state(os.path.join(args.out, s.out)) for s in steps if isinstance(s, Train)
    }
    blocked = [out for out, state in states.items() if state == "resumable" and not args.resume]
    if blocked:
        paths = ", ".join(os.path.join(args.out, out) for out in blocked)
        raise ValueError(f"{paths} holds an unfinished run; pass --resume to continue it")
    to_run = [s for s in steps if isinstance(s, Train) and states[s.out] != "done"]
    seconds = budgets(to_run, args.budget_seconds) if to_run else {}
    short = [out for out, value in seconds.items() if value < 60]
    if short:
        print(
            f"warning: {short} get under 60 s each (compiling alone can take that long)",
            file=sys.stderr,
        )
    result = []
    for step in steps:
        if isinstance(step, Train):
            state = states[step.out]
            if state == "done":
                result.append((step, "finished: skipped", None))
                continue
            resume = state == "resumable"
            argv = train_command(step, args.out, seconds[step.out], resume, args.train_flags)
            needs = f" (after {', '.join(step.needs)})" if step.needs else ""
            note = ("resume" if state == "resumable" else "train") + needs
            result.append((step, f"{note}, {seconds[step.out]:.0f} s", argv))
        else:
            note = f"after {step.run}"
            if _evaluation_fresh(args.out, step):
                note = f"{step.output} up to date (runs again if {step.run} changes)"
            result.append((step, note, evaluate_command(step, args.out)))
    return result


def _name(step: Step) -> str:
    return step.out if isinstance(step, Train) else f"evaluate {step.run}"


def _ready(step: Step, out: str) -> str | None:
    """None if the step's inputs exist now, else what is missing."""
    runs = step.needs if isinstance(step, Train) else (step.run,)
    for run in runs:
        path = os.path.join(out, run)
        if not os.path.exists(os.path.join(path, "final.json")):
            return f"{path} has no final.json"
        if "--best-actors" in shlex.split(step.flags) and not os.path.isdir(
            os.path.join(path, "best_actors")
        ):
            return f"{path} has no best_actors/ yet (no periodic evaluation ran)"
        if isinstance(step, Train) and not rundirs.is_complete(rundirs.read_run(path)):
            print(
                f"reproduce: note: {path} stopped at its time budget; {step.out} uses it as it is",
                file=sys.stderr,
            )
    return None


def run(args: argparse.Namespace) -> int:
    log = _check_protocol(args.out, args.protocol)
    steps = plan(args)
    call = {
        "table": args.table,
        "budget_seconds": args.budget_seconds,
        "only": args.only,
        "started": datetime.now(UTC).isoformat(timespec="seconds"),
        "steps": [],
    }
    log["calls"].append(call)
    _write_log(args.out, log)
    failed = False
    for step, note, argv in steps:
        if argv is None:
            print(f"reproduce: {_name(step)}: {note}", file=sys.stderr)
            continue
        if isinstance(step, Evaluate) and _evaluation_fresh(args.out, step):
            print(f"reproduce: {_name(step)}: {step.output} up to date: skipped", file=sys.stderr)
            continue
        missing = _ready(step, args.out)
        if missing is not None:
            print(f"reproduce: skipped {shlex.join(argv)}: {missing}", file=sys.stderr)
            call["steps"].append({"command": shlex.join(argv), "skipped": missing})
            failed = True
            continue
        print(f"reproduce: {shlex.join(argv)}", file=sys.stderr)
        start = time.perf_counter()
        rc = _execute(argv)
        seconds = round(time.perf_counter() - start, 1)
        call["steps"].append({"command": shlex.join(argv), "rc": rc, "seconds": seconds})
        _write_log(args.out, log)
        if rc == 130:
            print("reproduce: interrupted; continue with --resume", file=sys.stderr)
            return 130
        failed |= rc != 0
    _write_log(args.out, log)
    rc = print_table(args)
    return rc or (1 if failed else 0)


def print_table(args: argparse.Namespace) -> int:
    """The table from every run directory of its plan (``--only`` or not), then the
    programs' lines."""
    steps = PLANS[args.protocol][ALIASES.get(args.table, args.table)]
    module, argv = printer(args.table, args.out, steps, existing_only=True)
    if argv is None:
        print(f"Table {args.table}: no run has the files its printer reads yet")
        rc = 0
    else:
        rc = module.main(argv)
    print()
    trains = [(s.out, os.path.join(args.out, s.out)) for s in steps if isinstance(s, Train)]
    print(rundirs.runs_markdown(trains))
    return rc


def dry_run(args: argparse.Namespace) -> int:
    for _, note, argv in plan(args):
        print(f"# {note}")
        if argv is not None:
            print(shlex.join(argv))
    steps = PLANS[args.protocol][ALIASES.get(args.table, args.table)]
    module, argv = printer(args.table, args.out, steps, existing_only=False)
    print("# then the table")
    print(shlex.join(["python", os.path.relpath(module.__file__), *argv]))
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("table", choices=TABLES, help="thesis table (5.5: the 5.4 programs)")
    parser.add_argument(
        "--budget-seconds",
        type=float,
        help="training wall-clock of this call, split over its programs",
    )
    parser.add_argument("--out", required=True, help="directory of the run directories")
    parser.add_argument("--protocol", choices=PROTOCOLS, default="fast")
    parser.add_argument("--resume", action="store_true", help="continue unfinished runs")
    parser.add_argument("--only", nargs="+", metavar="SUB", help="run only these programs")
    parser.add_argument(
        "--train-flags",
        default="",
        metavar="FLAGS",
        help="flags added to every jaxsafe.train command, e.g. '--devices 0 --no-progress'",
    )
    parser.add_argument("--dry-run", action="store_true", help="print the commands only")
    parser.add_argument(
        "--print-only",
        action="store_true",
        help="print the table from the existing run directories",
    )
    args = parser.parse_args(argv)
    if not args.print_only and (args.budget_seconds is None or args.budget_seconds <= 0):
        parser.error(f"--budget-seconds must be > 0 seconds, got {args.budget_seconds}")
    try:
        if args.print_only:
            return print_table(args)
        return dry_run(args) if args.dry_run else run(args)
    except (FileNotFoundError, ValueError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
