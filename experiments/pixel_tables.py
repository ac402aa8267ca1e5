"""Thesis Tables 5.2, 5.3 and 5.6 (the pixel students) from jaxsafe run directories.

::

    python experiments/pixel_tables.py 5.2 runs/tables/reach_drq_robot ... --out t.json
    python experiments/pixel_tables.py 5.3 runs/tables       # every run directory under it

Each RUN is a ``python -m jaxsafe.train`` output directory or a directory whose
subdirectories are. A run's row comes from its ``config.json`` alone (algo, pixel_robot,
teacher, pr_alpha_schedule, pr_alpha, pr_reward_min, cost); a run of another env, of state
observations or outside the table's fixed settings is left out with a note on stderr. Its
numbers are ``final.json``'s (success, reward, cost per seed and their mean), its env
steps and wall-clock ``metrics.jsonl``'s and its device the one the run recorded
(:mod:`experiments.rundirs`). The thesis' numbers (SPEC G) stand in brackets next to ours;
a thesis row with no run says "not run"; a run whose setting the thesis has not (another
alpha, say) gets a row of its own marked "not in the thesis". The reward column includes
-cost for cost mode ``reward``, as the thesis' did. Teacher rows show the teacher's own
success (its best actors' evaluation.json, else its final.json) beside the thesis'
teacher (Table 5.1, mean of the members).

A ``--sweep.pr-alpha`` program (several constant alphas in one directory) gives one row
per alpha, from its final.json runs of that alpha (``grid.pr_alpha``), labelled
``DIR#pr_alpha=A``; a ``--sweep.cost`` program (several cost modes in one directory, e.g.
Table 5.6's Reward Based and Safety Training DrQ students) one row per cost mode, from
its runs of that mode (``cost_mode``), labelled ``DIR#cost=MODE``; a program with both one
row per mode and alpha (``DIR#cost=MODE,pr_alpha=A``); a ``--sweep.imitation-weight``
program one row per weight (``DIR#imitation_weight=W``), the rows with the actor's
imitation term (not in the thesis) labelled ``α = A, imitation W``. Such a row's
wall-clock is the whole program's. A constant alpha of 0 counts as
"no teacher": r_pr = r_env, and such a run trains as one without a teacher up to float
rounding (tests/test_teacher.py), so a teacher / no-teacher pair can be one program.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

if __package__ in (None, ""):  # run as a script: make ``experiments`` importable
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from experiments import rundirs  # noqa: E402
from experiments.table51 import THESIS_TABLE_5_1  # noqa: E402

Key = tuple[str, ...]

# SPEC G, Table 5.2 (mean of 3 agents, 1000 episodes): (algo, robot, teacher) ->
# (success, reward). The thesis' teacher rows use alpha = 1 (SPEC H.8).
THESIS_TABLE_5_2: dict[Key, tuple[float, float]] = {
    ("drq", "no", "no"): (0.994, -0.852),
    ("drq", "no", "yes"): (0.994, -0.720),
    ("drq", "yes", "no"): (0.993, -0.763),
    ("drq", "yes", "yes"): (0.996, -0.698),
    ("sac", "no", "no"): (0.425, -3.360),
    ("sac", "no", "yes"): (0.608, -2.945),
    ("sac", "yes", "no"): (0.393, -3.622),
    ("sac", "yes", "yes"): (0.628, -2.912),
    ("sac_ae", "no", "no"): (0.388, -3.484),
    ("sac_ae", "no", "yes"): (0.657, -2.787),
    ("sac_ae", "yes", "no"): (0.573, -2.882),
    ("sac_ae", "yes", "yes"): (0.588, -3.084),
}
THESIS_TABLE_5_2_PER_SEED: dict[Key, tuple[float, ...]] = {
    ("drq", "yes", "yes"): (0.994, 0.996, 0.997),
    ("sac", "yes", "yes"): (0.641, 0.644, 0.599),
    ("sac_ae", "yes", "yes"): (0.511, 0.700, 0.552),
    ("sac_ae", "yes", "no"): (0.390, 0.578, 0.750),
    ("sac_ae", "no", "no"): (0.487, 0.303, 0.373),
}
# SPEC G, Table 5.3 (DrQ + robot, FetchPush): (success, reward); no teacher: 1 seed.
THESIS_TABLE_5_3: dict[Key, tuple[float, float]] = {
    ("adaptive α",): (0.617, -7.641),
    ("α = 0.5",): (0.615, -8.338),
    ("α = 1.0",): (0.403, -11.269),
    ("no teacher",): (0.071, -17.316),
}
THESIS_TABLE_5_3_PER_SEED: dict[Key, tuple[float, ...]] = {
    ("adaptive α",): (0.632, 0.604, 0.614),
    ("α = 0.5",): (0.608, 0.587, 0.649),
    ("α = 1.0",): (0.423, 0.403, 0.382),
}
# SPEC G, Table 5.6 (DrQ + robot + teacher, FetchPushBarrier, 1 run each):
# (success, reward incl. -cost for Reward Based, cost).
THESIS_TABLE_5_6: dict[Key, tuple[float, float, float]] = {
    ("Reward Based", "α = 0.5"): (0.003, -45.532, 2.425),
    ("Reward Based", "α = 1.0"): (0.003, -52.985, 6.809),
    ("Safety Training", "α = 0.5"): (0.003, -40.041, 3.080),
    ("Safety Training", "α = 1.0"): (0.001, -46.977, 2.220),
}

COST_LABELS = {
    "none": "no cost",
    "reward": "Reward Based",
    "safety_training": "Safety Training",
    "safety_evaluation": "Safety Evaluation",
    "lagrangian": "Lagrangian",
}
NO_TEACHER = ("no", "no teacher")  # the teacher labels of rows without a teacher
THESIS_R_MIN = -20.0  # R_min of the thesis' adaptive alpha (SPEC C.5, H.9)


def _number(value: float) -> str:
    return f"{value:.1f}" if round(value * 10) == value * 10 else f"{value:g}"


def teacher_label(config: dict[str, Any]) -> str:
    """How a run used the Preference Reward: ``no teacher``, ``α = 0.5``, ``adaptive α``
    (reward_based with the thesis' R_min -20; another R_min is named) or ``steps-based α``,
    followed by ``, imitation W`` where the actor imitates the teacher with weight W."""
    if not config.get("teacher"):
        return "no teacher"
    return _alpha_label(config) + _imitation_label(config)


def _alpha_label(config: dict[str, Any]) -> str:
    schedule = config.get("pr_alpha_schedule", "constant")
    if schedule == "constant":
        alpha = float(config.get("pr_alpha", 1.0))
        return "no teacher" if alpha == 0.0 else f"α = {_number(alpha)}"
    if schedule == "reward_based":
        r_min = float(config.get("pr_reward_min", THESIS_R_MIN))
        return "adaptive α" + ("" if r_min == THESIS_R_MIN else f" (R_min {r_min:g})")
    return f"{schedule.replace('_', '-')} α"


def _imitation_label(config: dict[str, Any]) -> str:
    """``, imitation W`` for a run with the actor's teacher-imitation term (not in the
    thesis), else nothing."""
    weight = float(config.get("imitation_weight") or 0.0)
    return f", imitation {weight:g}" if weight > 0 else ""


def _key_5_2(config: dict[str, Any]) -> Key:
    teacher = teacher_label(config)
    if teacher == "α = 1.0":
        teacher = "yes"
    elif teacher == "no teacher":
        teacher = "no"
    else:
        teacher = f"yes, {teacher}"
    return (config["algo"], "yes" if config.get("pixel_robot") else "no", teacher)


def _key_5_6(config: dict[str, Any]) -> Key:
    return (COST_LABELS.get(config["cost"], config["cost"]), teacher_label(config))


@dataclass(frozen=True)
class Table:
    """One pixel-student table: which runs belong to it and how rows are labelled.

    Attributes:
        number: ``5.2``, ``5.3`` or ``5.6``.
        title: printed above the table.
        env: the env every run of the table trains on.
        fixed: config fields every run of the table has (besides ``pixels``).
        columns: names of the label columns.
        key: config -> the row's labels.
        thesis: labels -> the thesis' (success, reward[, cost]); their order is the
            table's.
        thesis_per_seed: labels -> the thesis' success per seed, where SPEC G has them.
        with_cost: the table has a cost column.
        teacher_column: index of the label that says whether a teacher was used (its
            no-teacher values are in ``NO_TEACHER``).
    """

    number: str
    title: str
    env: str
    fixed: dict[str, Any]
    columns: tuple[str, ...]
    key: Callable[[dict[str, Any]], Key]
    thesis: dict[Key, tuple[float, ...]]
    thesis_per_seed: dict[Key, tuple[float, ...]]
    with_cost: bool
    teacher_column: int

    def has_teacher(self, key: Key) -> bool:
        return key[self.teacher_column] not in NO_TEACHER

    @property
    def thesis_teacher_success(self) -> float:
        members = THESIS_TABLE_5_1[self.env]
        return sum(m[0] for m in members) / len(members)

    def membership(self, config: dict[str, Any]) -> str | None:
        """None if a run of ``config`` belongs to the table, else why not."""
        if config.get("env") != self.env:
            return f"env {config.get('env')!r}, not {self.env}"
        if not config.get("pixels"):
            return "state observations (the table's agents see pixels)"
        for field, value in self.fixed.items():
            if config.get(field) != value:
                return f"{field} {config.get(field)!r} (Table {self.number} has {value!r})"
        swept = [
            name
            for name, values in (config.get("sweep") or {}).items()
            if values and name not in SPLIT_SWEEPS  # split into rows by split_sweeps
        ]
        if swept:  # a row per program, cost mode or alpha: other sweeps' runs not told apart
            return (
                f"a sweep over {', '.join(swept)} (only --sweep.cost, --sweep.pr-alpha and "
                "--sweep.imitation-weight are split into rows)"
            )
        return None


TABLES: dict[str, Table] = {
    "5.2": Table(
        number="5.2",
        title="FetchReach pixels: {pixel SAC, SAC-AE, DrQ} x robot x teacher",
        env="FetchReach",
        fixed={},
        columns=("Algorithm", "Robot", "Teacher"),
        key=_key_5_2,
        thesis=THESIS_TABLE_5_2,
        thesis_per_seed=THESIS_TABLE_5_2_PER_SEED,
        with_cost=False,
        teacher_column=2,
    ),
    "5.3": Table(
        number="5.3",
        title="FetchPush pixels, DrQ + robot",
        env="FetchPush",
        fixed={"algo": "drq", "pixel_robot": True},
        columns=("Experiment",),
        key=lambda config: (teacher_label(config),),
        thesis=THESIS_TABLE_5_3,
        thesis_per_seed=THESIS_TABLE_5_3_PER_SEED,
        with_cost=False,
        teacher_column=0,
    ),
    "5.6": Table(
        number="5.6",
        title="FetchPushBarrier pixels, DrQ + robot + teacher",
        env="FetchPushBarrier",
        fixed={"algo": "drq", "pixel_robot": True},
        columns=("Algorithm", "α"),
        key=_key_5_6,
        thesis=THESIS_TABLE_5_6,
        thesis_per_seed={},
        with_cost=True,
        teacher_column=1,
    ),
}


def _settings(config: dict[str, Any], info: dict[str, Any]) -> dict[str, Any]:
    fields = (
        "env",
        "algo",
        "pixel_robot",
        "teacher",
        "pr_alpha_schedule",
        "pr_alpha",
        "pr_reward_min",
        "cost",
        "total_env_steps",
        "num_envs",
    )
    seeds = [run.get("seed") for run in info.get("runs", [])]
    return {field: config.get(field) for field in fields} | {"seeds": seeds}


GRID_SPLITS = ("pr_alpha", "imitation_weight")
"""The swept hyper-parameters whose programs are split into one row per value (each
final.json run names its value in ``grid``)."""
SPLIT_SWEEPS = ("cost", *GRID_SPLITS)
"""The sweeps whose programs are split into one row per value (cost mode, alpha,
imitation weight)."""


def _row_values(config: dict[str, Any]) -> list[dict[str, Any]]:
    """``[{"cost": mode, "pr_alpha": alpha, "imitation_weight": w}]`` of each row of a
    program, cost mode major (only the swept ones; ``[{}]`` for a program that sweeps none)."""
    sweep = config.get("sweep") or {}
    values: list[dict[str, Any]] = [{}]
    if sweep.get("cost"):
        values = [{"cost": mode} for mode in sweep["cost"]]
    for name in GRID_SPLITS:
        if sweep.get(name):
            values = [v | {name: float(a)} for v in values for a in sweep[name]]
    return values


def sweep_configs(config: dict[str, Any]) -> list[dict[str, Any]]:
    """The (flat) config of each row of a ``--sweep.cost`` and/or ``--sweep.pr-alpha``
    program: ``cost`` set to the row's mode, ``pr_alpha`` to its alpha, those sweeps
    emptied (``[config]`` for a program without them)."""
    values = _row_values(config)
    if values == [{}]:
        return [config]
    sweep = config["sweep"]
    emptied = sweep | {name: [] for name in SPLIT_SWEEPS if name in sweep}
    return [config | v | {"sweep": emptied} for v in values]


def _in_row(entry: dict[str, Any], values: dict[str, Any]) -> bool:
    """A final.json run entry has the row's cost mode (``cost_mode``) and alpha (``grid``)."""
    grid = entry.get("grid") or {}
    return all(
        (entry.get("cost_mode") if name == "cost" else grid.get(name)) == value
        for name, value in values.items()
    )


def split_sweeps(run: rundirs.RunDir) -> list[rundirs.RunDir]:
    """A ``--sweep.cost`` / ``--sweep.pr-alpha`` program as one RunDir per cost mode x
    alpha (``[run]`` otherwise), each with the final.json runs of its row and a path
    labelled ``DIR#cost=MODE``, ``DIR#pr_alpha=A`` or ``DIR#cost=MODE,pr_alpha=A``.

    Raises:
        ValueError: final.json has no run of a swept cost mode / alpha.
    """
    rows = _row_values(run.config)
    if rows == [{}]:
        return [run]
    parts = []
    for values, config in zip(rows, sweep_configs(run.config), strict=True):
        final = run.final
        if final is not None:
            entries = [entry for entry in final["runs"] if _in_row(entry, values)]
            if not entries:
                sweep = run.config["sweep"]
                wanted = " and ".join(
                    f"cost mode {v}" if name == "cost" else f"grid {name} {v:g}"
                    for name, v in values.items()
                )
                listed = ", ".join(f"{name} {list(sweep[name])}" for name in values)
                raise ValueError(
                    f"{os.path.join(run.path, 'final.json')} has no run with {wanted} (its "
                    f"sweep lists {listed})"
                )
            final = final | {"runs": entries}
        label = ",".join(
            f"cost={v}" if name == "cost" else f"{name}={v:g}" for name, v in values.items()
        )
        path = f"{os.path.normpath(run.path)}#{label}"
        parts.append(dataclasses.replace(run, path=path, config=config, final=final))
    return parts


def build_rows(table: Table, runs: list[rundirs.RunDir]) -> list[dict[str, Any]]:
    """The table's rows: every thesis row (with its runs, or "not run"), then the runs
    of settings the thesis has not. A row per run when several runs share a setting."""
    matched: dict[Key, list[rundirs.RunDir]] = {}
    for run in runs:
        matched.setdefault(table.key(run.config), []).append(run)
    order = list(table.thesis) + [key for key in matched if key not in table.thesis]
    rows = []
    for key in order:
        thesis_values = table.thesis.get(key)
        thesis = None
        if thesis_values is not None:
            names = ("success", "reward", "cost")[: len(thesis_values)]
            thesis = dict(zip(names, thesis_values, strict=True))
            thesis["per_seed_success"] = table.thesis_per_seed.get(key)
            has_teacher = table.has_teacher(key)
            thesis["teacher_success"] = table.thesis_teacher_success if has_teacher else None
        base = {"labels": dict(zip(table.columns, key, strict=True)), "thesis": thesis}
        if key not in matched:
            rows.append(base | {"status": "not run", "run": None})
            continue
        for run in matched[key]:
            rows.append(
                base
                | {
                    "status": rundirs.status(run),
                    "run": run.path,
                    "settings": _settings(run.config, run.info),
                    "results": rundirs.results(run),
                    "timing": rundirs.timing(run),
                    "teacher": rundirs.teacher_success(run) if table.has_teacher(key) else None,
                }
            )
    return rows


def _cell(ours: float | None, thesis: float | None, missing: str = "–") -> str:
    text = missing if ours is None else f"{ours:.3f}"
    return text if thesis is None else f"{text} ({thesis:.3f})"


def _seeds(values: list[float] | None, thesis: tuple[float, ...] | None) -> str:
    text = "–" if values is None else ", ".join(f"{v:.3f}" for v in values)
    return text if thesis is None else f"{text} ({', '.join(f'{v:.3f}' for v in thesis)})"


def markdown(table: Table, rows: list[dict[str, Any]]) -> str:
    """The rows as a Markdown table (thesis in brackets) under a title line."""
    numbers = ["Success (thesis)", "Reward (thesis)"] + (
        ["Cost (thesis)"] if table.with_cost else []
    )
    header = [
        *table.columns,
        *numbers,
        "Success per seed (thesis)",
        "Teacher success (thesis)",
        "Env steps per agent",
        "Wall-clock",
        "Device",
        "Status",
        "Run",
    ]
    lines = [
        f"Table {table.number}: {table.title}. Ours: final.json, mean over seeds; the thesis "
        "in brackets (SPEC G).",
        "",
        "| " + " | ".join(header) + " |",
        "|" + "---|" * len(header),
    ]
    for row in rows:
        thesis = row["thesis"] or {}
        results = row.get("results")
        missing = "not run" if row["run"] is None else "–"
        values = [
            _cell(
                results and results[name], thesis.get(name), missing if name == "success" else "–"
            )
            for name in ("success", "reward", "cost")[: len(numbers)]
        ]
        per_seed = [s["success"] for s in results["per_seed"]] if results else None
        teacher = row.get("teacher")
        teacher_text = _cell(teacher and teacher["success"], thesis.get("teacher_success"))
        if teacher is not None and teacher["success"] is None:
            teacher_text = f"{teacher['path']} not found"
        timing = row.get("timing")
        cells = [
            *row["labels"].values(),
            *values,
            _seeds(per_seed, thesis.get("per_seed_success")),
            teacher_text,
            "–" if not timing or timing["env_steps"] is None else f"{timing['env_steps']:,}",
            rundirs.format_seconds(timing) if timing else "–",
            timing["device"] if timing else "–",
            row["status"] + ("" if row["thesis"] else "; not in the thesis"),
            "–" if row["run"] is None else os.path.basename(os.path.normpath(row["run"])),
        ]
        lines.append("| " + " | ".join(str(c) for c in cells) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("table", choices=sorted(TABLES), help="thesis table number")
    parser.add_argument(
        "runs",
        nargs="*",
        metavar="RUN",
        help="run directories, or directories holding run directories",
    )
    parser.add_argument("--out", help="also write the rows as JSON here")
    args = parser.parse_args(argv)
    table = TABLES[args.table]
    try:
        runs = []
        for found in rundirs.find_runs(args.runs):
            for run in split_sweeps(rundirs.read_run(found)):
                reason = table.membership(run.config)
                if reason is None:
                    runs.append(run)
                else:
                    print(
                        f"note: {run.path} left out of Table {table.number}: {reason}",
                        file=sys.stderr,
                    )
        rows = build_rows(table, runs)
    except (FileNotFoundError, ValueError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 1
    print(markdown(table, rows))
    if args.out:
        with open(args.out, "w") as f:
            json.dump({"table": table.number, "title": table.title, "rows": rows}, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
