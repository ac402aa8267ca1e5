"""Reproduce one thesis table: run its programs, then print it next to the thesis.

::

    python experiments/reproduce.py 5.3 --budget-seconds 3600 --out runs/tables --dry-run
    python experiments/reproduce.py 5.3 --budget-seconds 3600 --out runs/tables
    python experiments/reproduce.py 5.3 --budget-seconds 3600 --out runs/tables --resume

Every program is a subprocess, ``python -m jaxsafe.train --preset P FLAGS --out DIR/SUB
--max-train-seconds T`` or ``python -m jaxsafe.evaluate DIR/SUB FLAGS`` (the repository
root of this file is put first on their PYTHONPATH); :data:`PLANS` lists them, per
protocol and table, in one place. ``--budget-seconds S`` is split over the training
programs that still have to run, in proportion to their ``share`` (all 1 today), and
reaches each as ``--max-train-seconds``: the trainer stops at the first chunk boundary
after it (compile included) and then runs its final evaluation, so a call takes longer than
S by the final evaluations, the ``jaxsafe.evaluate`` steps and up to one chunk per program.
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

Protocols (``--protocol``):

``fast`` (default): jaxsafe's GPU-minutes settings. Not thesis settings, and except where
the preset says so, not yet measured.

- 5.1: teachers ``reach_fast`` (20k env steps), ``push_fast`` (``--no-checkpoint-replay``)
  and ``barrier_her_wide --cost safety_training`` (up to 3 M env steps), each with the
  thesis teachers' seeds, ``--save-best-actors`` and Table 5.1's evaluation seed; then
  ``jaxsafe.evaluate --best-actors`` on each. The thesis trained its barrier teacher on
  r - c (``--cost reward``, the ``thesis`` protocol's ``teacher_barrier``); in the Table
  5.4 program the Safety Training runs solved the task sooner (mean periodic success 0.93
  at 1.57 M env steps against 0.58 for the Reward Based runs) and as teachers at a lower
  cost (1.97 against 2.86), so the fast barrier teacher is a Safety Training one.
- 5.2: the Reach teacher, then 6 programs ``reach_pixels_drq --seeds 3`` (DrQ + robot,
  16 envs, bfloat16 CNN, 100k env steps) with ``--algo drq|sac|sac_ae`` (sac_ae: AE lr
  1e-5) and robot on or ``--no-pixel-robot``, each with ``--teacher DIR/teacher_reach
  --teacher-checkpoint best --sweep.pr-alpha 0 1``: constant alpha 1 (the teacher row)
  and alpha 0 (the no-teacher row, which trains as without a teacher up to float
  rounding) as 6 agents of one program; ``pixel_tables.py`` splits them into the rows.
- 5.3: the Push teacher, then ``reach_pixels_drq`` moved to FetchPush (robot encoder
  64 128, 2 M env steps, eval seed 121320, 3 seeds): adaptive alpha (reward_based,
  R_min -20) as one program, and ``--sweep.pr-alpha 0 0.5 1`` (the no-teacher row and
  constant alpha 0.5 and 1.0) as another.
- 5.4 (and 5.5): ``barrier_her_explore --sweep.cost reward safety_training
  safety_evaluation lagrangian`` with the Lagrangian at cost limit 3 from 31,250 updates,
  to 6 M env steps (12 agents in one program; from random actions, as in the thesis, with
  behaviour goals at the frontier; measured: 5.64 M env steps per agent in 27 minutes on
  one H200), then the (n, delta) grid of Table 5.5 with ``jaxsafe.evaluate`` on the dense
  reward (the thesis' returns are dense). ``barrier_her_wide`` in its place is the
  scripted warm-up diagnostic (3 M env steps in about 12 minutes on one H200).
- 5.6: the barrier teacher, then ``reach_pixels_drq`` moved to FetchPushBarrier (robot
  encoder 64 128, 64 envs, 2 M env steps, eval seed 652508, 1 seed) as one program of 4
  runs: ``--sweep.cost reward safety_training --sweep.pr-alpha 0.5 1``.

A paired program's no-teacher row (alpha 0) waits for the teacher like its other rows.

``thesis``: the thesis presets (SPEC C.5; single env, one update per env step).

- 5.1: ``teacher_reach``, ``teacher_push``, ``teacher_barrier``, then ``evaluate
  --best-actors``.
- 5.2: ``teacher_reach``, then ``reach_pixels_student`` with the same 12 variants
  (``--teacher None`` for the no-teacher rows).
- 5.3: ``teacher_push``, then ``push_pixels_student`` (adaptive alpha), with
  ``--pr-alpha-schedule constant --hparams.pr-alpha 0.5`` / ``1.0``, and ``--teacher None``;
  3 seeds each (the thesis ran its no-teacher row with 1).
- 5.4: ``barrier_state --sweep.cost reward safety_training safety_evaluation`` (the
  thesis' three modes), then the Table 5.5 grid.
- 5.6: ``teacher_barrier``, then ``barrier_pixels_student`` with ``--cost reward`` or
  ``safety_training`` x ``--hparams.pr-alpha 0.5`` or ``1.0``.

A table of one protocol can be swapped for a better recipe by editing its entry of
:data:`PLANS` (for example a barrier preset that solves the task, for the barrier
teacher).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shlex
import sys
import time
from dataclasses import dataclass
from datetime import UTC, datetime
from typing import Any

REPO_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if __package__ in (None, ""):  # run as a script: make ``experiments`` importable
    sys.path.insert(0, REPO_ROOT)

from experiments import pixel_tables, rundirs, table51, table54  # noqa: E402


@dataclass(frozen=True)
class Train:
    """``python -m jaxsafe.train --preset PRESET FLAGS --out DIR/OUT``.

    ``flags`` is split like a shell line; ``{out}`` in it stands for DIR (e.g.
    ``--teacher {out}/teacher_reach``), and the subdirectories so named are the program's
    dependencies. ``share`` weighs its part of the budget.
    """

    out: str
    preset: str
    flags: str = ""
    share: float = 1.0

    @property
    def needs(self) -> tuple[str, ...]:
        return tuple(re.findall(r"\{out\}/([^/\s]+)", self.flags))


@dataclass(frozen=True)
class Evaluate:
    """``python -m jaxsafe.evaluate DIR/RUN FLAGS`` (writes ``DIR/RUN/evaluation.json``)."""

    run: str
    flags: str = ""

    output = "evaluation.json"


Step = Train | Evaluate

# Constants of the thesis (SPEC C.5, E, F, G); the thesis presets have them too.
TEACHER_FAST = "--save-best-actors --eval-seed 582784"  # Table 5.1's evaluation seed
TEACHER_SEEDS = {
    "reach": "--seed-list 9148 6074 46",
    "push": "--seed-list 1261 5643 431",
    "barrier": "--seed-list 8539 3486 837",
}
THESIS_COST_MODES = "reward safety_training safety_evaluation"  # Table 5.4's rows
FAST_COST_MODES = THESIS_COST_MODES + " lagrangian"  # and jaxsafe's extension
FAST_TABLE54 = (  # the measured program; its multiplier starts at 2 M env steps
    f"--sweep.cost {FAST_COST_MODES} --hparams.cost-limit 3 --hparams.lagrange-start 31250 "
    "--total-env-steps 6000000"
)
TABLE_5_5_GRID = "--safety-eval-samples 1 2 5 10 --safety-threshold 0.0 0.05 0.1 0.2 0.5"
# reach_pixels_drq moved to Push / Barrier: the thesis' robot encoder of those tasks, their
# 2 M env steps and final evaluation seeds.
FAST_PUSH = (
    "--env FetchPush --robot-hidden-dims 64 128 --total-env-steps 2000000 --eval-seed 121320 "
    "--log-interval 10000 --eval-interval 50000 --seeds 3"
)
FAST_BARRIER = (
    "--env FetchPushBarrier --robot-hidden-dims 64 128 --total-env-steps 2000000 "
    "--eval-seed 652508 --log-interval 10000 --eval-interval 50000 --num-envs 64"
)
ALPHA = {
    "adaptive": "--pr-alpha-schedule reward_based --pr-reward-min -20",
    "alpha0.5": "--pr-alpha-schedule constant --hparams.pr-alpha 0.5",
    "alpha1.0": "--pr-alpha-schedule constant --hparams.pr-alpha 1.0",
}
TEACHER_FLAGS = {
    "teacher_reach": "--reach",
    "teacher_push": "--push",
    "teacher_barrier": "--barrier",
}
"""Table 5.1's teacher subdirectories and their table51.py options."""


def _teacher(fast: bool, task: str) -> str:
    """A student's teacher flags (the thesis presets ask for the best actors already)."""
    return f"--teacher {{out}}/teacher_{task}" + (" --teacher-checkpoint best" if fast else "")


def alpha_sweep(*values: str) -> str:
    """Several constant-alpha rows of a table as one program (alpha 0 = no teacher)."""
    return f"--pr-alpha-schedule constant --sweep.pr-alpha {' '.join(values)}"


ALPHA_PAIR = alpha_sweep("0", "1")
"""Table 5.2's teacher and no-teacher rows as one program."""


def _reach_students(
    preset: str, common: str, no_teacher: str, fast: bool, paired: bool = False
) -> tuple[Train, ...]:
    """Table 5.2's 12 settings {drq, sac, sac_ae} x robot on/off x teacher off/on: 12
    programs, or with ``paired`` 6 whose runs are alpha 0 and 1 (:data:`ALPHA_PAIR`)."""
    students = []
    for algo in ("drq", "sac", "sac_ae"):
        for robot in ("robot", "norobot"):
            for teacher in ("paired",) if paired else ("noteacher", "teacher"):
                flags = [f"--algo {algo}", common]
                if algo == "sac_ae":
                    flags.append("--hparams.autoencoder-lr 1e-5")
                if robot == "norobot":
                    flags.append("--no-pixel-robot")
                if teacher == "paired":
                    flags.append(f"{_teacher(fast, 'reach')} {ALPHA_PAIR}")
                elif teacher == "teacher":
                    flags.append(f"{_teacher(fast, 'reach')} {ALPHA['alpha1.0']}")
                else:
                    flags.append(no_teacher)
                flags_text = " ".join(flag for flag in flags if flag)
                name = f"reach_{algo}_{robot}" + ("" if paired else f"_{teacher}")
                students.append(Train(name, preset, flags_text))
    return tuple(students)


def _push_students(
    preset: str, common: str, no_teacher: str, fast: bool, paired: bool = False
) -> tuple[Train, ...]:
    """Table 5.3's 4 rows: no teacher, adaptive alpha, alpha 0.5, alpha 1.0; with ``paired``
    the adaptive program and one of the 3 constant alphas (0, 0.5, 1)."""
    teacher = _teacher(fast, "push")
    if paired:
        return (
            Train("push_adaptive", preset, f"{common} {teacher} {ALPHA['adaptive']}".strip()),
            Train("push_constant", preset, f"{common} {teacher} {alpha_sweep('0', '0.5', '1')}"),
        )
    students = [Train("push_noteacher", preset, f"{common} {no_teacher}".strip())]
    for name in ("adaptive", "alpha0.5", "alpha1.0"):
        flags = f"{common} {teacher} {ALPHA[name]}".strip()
        students.append(Train(f"push_{name}", preset, flags))
    return tuple(students)


def _barrier_students(
    preset: str, common: str, fast: bool, paired: bool = False
) -> tuple[Train, ...]:
    """Table 5.6's 4 rows: cost reward / safety_training x alpha 0.5 / 1.0; with ``paired``
    one program of the 4 (``--sweep.cost`` x ``--sweep.pr-alpha``)."""
    teacher = _teacher(fast, "barrier")
    if paired:
        flags = f"{common} {teacher} --sweep.cost reward safety_training {alpha_sweep('0.5', '1')}"
        return (Train("barrier", preset, flags.strip()),)
    return tuple(
        Train(
            f"barrier_{cost}_alpha{alpha}",
            preset,
            f"{common} {teacher} --cost {cost} {ALPHA[f'alpha{alpha}']}".strip(),
        )
        for cost in ("reward", "safety_training")
        for alpha in ("0.5", "1.0")
    )


def _evaluated(teacher: Train) -> tuple[Train, Evaluate]:
    return teacher, Evaluate(teacher.out, "--best-actors")


FAST_TEACHERS = {
    "reach": Train(
        "teacher_reach",
        "reach_fast",
        f"--total-env-steps 20000 {TEACHER_SEEDS['reach']} {TEACHER_FAST}",
    ),
    "push": Train(
        "teacher_push",
        "push_fast",
        f"--no-checkpoint-replay {TEACHER_SEEDS['push']} {TEACHER_FAST}",
    ),
    "barrier": Train(
        "teacher_barrier",
        "barrier_her_wide",
        f"--cost safety_training {TEACHER_SEEDS['barrier']} {TEACHER_FAST}",
    ),
}
THESIS_TEACHERS = {task: Train(f"teacher_{task}", f"teacher_{task}") for task in TEACHER_SEEDS}

PLANS: dict[str, dict[str, tuple[Step, ...]]] = {
    "fast": {
        "5.1": sum((_evaluated(t) for t in FAST_TEACHERS.values()), ()),
        "5.2": (
            *_evaluated(FAST_TEACHERS["reach"]),
            *_reach_students("reach_pixels_drq", "--seeds 3", "", fast=True, paired=True),
        ),
        "5.3": (
            *_evaluated(FAST_TEACHERS["push"]),
            *_push_students("reach_pixels_drq", FAST_PUSH, "", fast=True, paired=True),
        ),
        "5.4": (
            Train("table54", "barrier_her_explore", FAST_TABLE54),
            Evaluate("table54", f"{TABLE_5_5_GRID} --reward-type dense"),
        ),
        "5.6": (
            *_evaluated(FAST_TEACHERS["barrier"]),
            *_barrier_students("reach_pixels_drq", FAST_BARRIER, fast=True, paired=True),
        ),
    },
    "thesis": {
        "5.1": sum((_evaluated(t) for t in THESIS_TEACHERS.values()), ()),
        "5.2": (
            *_evaluated(THESIS_TEACHERS["reach"]),
            *_reach_students("reach_pixels_student", "", "--teacher None", fast=False),
        ),
        "5.3": (
            *_evaluated(THESIS_TEACHERS["push"]),
            *_push_students("push_pixels_student", "", "--teacher None", fast=False),
        ),
        "5.4": (
            Train("table54", "barrier_state", f"--sweep.cost {THESIS_COST_MODES}"),
            Evaluate("table54", TABLE_5_5_GRID),
        ),
        "5.6": (
            *_evaluated(THESIS_TEACHERS["barrier"]),
            *_barrier_students("barrier_pixels_student", "", fast=False),
        ),
    },
}
"""protocol -> table -> its programs, in the order they run."""
PROTOCOLS = tuple(PLANS)
TABLES = ("5.1", "5.2", "5.3", "5.4", "5.5", "5.6")
ALIASES = {"5.5": "5.4"}  # Table 5.5 evaluates the Table 5.4 agents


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
        path = os.path.join(out, "table54")
        if existing_only and not os.path.exists(os.path.join(path, "final.json")):
            return table54, None
        return table54, [path, *json_out]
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
