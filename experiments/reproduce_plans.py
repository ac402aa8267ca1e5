"""The programs behind each thesis table, per protocol (:data:`PLANS`).

``experiments/reproduce.py`` runs them; this module only lists them.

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
- 5.4 (and 5.5): a curriculum from random actions. ``barrier_curriculum_r`` (r alone
  with behaviour goals at the frontier, the cost critic trained: the Safety Evaluation
  row, 3 seeds, 3 M env steps), then ``barrier_curriculum_cost`` warm-started from them
  (``--init-agent``) with ``--sweep.zip --sweep.cost reward safety_training lagrangian``
  (the Lagrangian's multiplier from 1, learnt from update 40,000 at limit 0.5) and the
  cost's factor ramped from 0 to 4 (9 agents, 3.5 M env steps, twice the budget share),
  then the (n, delta) grid of Table 5.5 on the phase-1 agents with ``jaxsafe.evaluate`` on
  the dense reward (the thesis' returns are dense). Measured in that shape on one H200:
  Reward Based 0.933 at cost 0.933, Safety Training 0.928 at 0.890, Lagrangian 0.929 at
  2.03 after 3.01 M + 3.47 M env steps, 16 minutes of training.
  ``barrier_her_wide`` in its place is the scripted warm-up diagnostic.
- 5.6: the barrier teacher, then ``reach_pixels_drq`` moved to FetchPushBarrier (robot
  encoder 64 128, 64 envs, 2 M env steps, eval seed 652508, 1 seed) as one program of 4
  runs: ``--sweep.cost reward safety_training --sweep.pr-alpha 0.5 1``, then the same 4
  with the actor's imitation term (``--hparams.imitation-weight 4``; rows marked as not in
  the thesis). Measured for the alpha 0.5 rows: with weight 4 Safety Training 0.573 and
  Reward Based 0.518 at 512k env steps (one H200), with weight 1 Reward Based 0.416, and
  0.000 without the term, at 482k (one H100).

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

import re
from dataclasses import dataclass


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
# The curriculum's second phase: each seed's phase-1 agent starts the three modes of that
# seed; the Lagrangian's multiplier starts at 1 and is learnt once the cost's factor is 4.
CURRICULUM_COST = (
    "--init-agent {out}/curriculum_r --init-agent-runs 0 0 0 1 1 1 2 2 2 "
    "--sweep.zip --sweep.cost reward safety_training lagrangian --sweep.init-lagrange 0 1 1 "
    "--sweep.lagrange-lr 0 0 0.001 --sweep.lagrange-start 0 0 40000 --sweep.cost-limit 1 1 0.5"
)
# Table 5.5's (n, delta) grid, played by the Safety Evaluation runs only (the others' numbers
# do not change across it).
TABLE_5_5_GRID = (
    "--cost-modes safety_evaluation --safety-eval-samples 1 2 5 10 "
    "--safety-threshold 0.0 0.05 0.1 0.2 0.5"
)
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
# The actor's teacher-imitation term (a jaxsafe extension): with weight 1 the Reward Based
# pixel student of Table 5.6 reached 0.416 at 482k env steps where the thesis' had 0.000; with
# weight 4 (better on the barrier's state task too) Safety Training 0.573 and Reward Based
# 0.518 at 512k (alpha 0.5, one seed each, docs/results.md).
IMITATION = "--hparams.imitation-weight 4"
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
    one program of the 4 (``--sweep.cost`` x ``--sweep.pr-alpha``) and a second of the same
    4 with the actor's imitation term (:data:`IMITATION`, jaxsafe's rows)."""
    teacher = _teacher(fast, "barrier")
    if paired:
        flags = f"{common} {teacher} --sweep.cost reward safety_training {alpha_sweep('0.5', '1')}"
        return (
            Train("barrier", preset, flags.strip()),
            Train("barrier_imitation", preset, f"{flags} {IMITATION}".strip()),
        )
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
            Train("curriculum_r", "barrier_curriculum_r"),
            Train("table54", "barrier_curriculum_cost", CURRICULUM_COST, share=2.0),
            Evaluate("curriculum_r", f"{TABLE_5_5_GRID} --reward-type dense"),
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
