"""Thesis Table 5.1 (the ensemble teachers) from jaxsafe runs, next to the thesis.

Each teacher is a ``python -m jaxsafe.train --preset teacher_{reach,push,barrier}`` run
(3 seeds in one program, ``--save-best-actors``), evaluated as the thesis did: each member
with its best periodic evaluation's actor, 1000 episodes, seed 582784::

    python -m jaxsafe.evaluate runs/teacher_reach --best-actors    # writes evaluation.json
    python experiments/table51.py --reach runs/teacher_reach --push runs/teacher_push \\
        --barrier runs/teacher_barrier --out table51.json

Give any subset of the three. A teacher that is a part of a larger program (for example
the Table 5.4 program's Reward Based runs) is picked with ``--members`` (run indices of
its evaluation, for every teacher given). It prints the table as Markdown, one row per member and the
mean, with the thesis' numbers (SPEC E) in brackets. The barrier's "Episode Reward"
includes -cost, as the thesis' (its teachers were trained and evaluated with cost =
reward).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from typing import Any

if __package__ in (None, ""):  # run as a script: make ``experiments`` importable
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from experiments.rundirs import flat_config, load_json  # noqa: E402

# SPEC E, Table 5.1: per member (success, reward, cost or None).
THESIS_TABLE_5_1: dict[str, list[tuple[float, float, float | None]]] = {
    "FetchReach": [(1.0, -0.600, None), (1.0, -0.572, None), (1.0, -0.484, None)],
    "FetchPush": [(0.930, -3.374, None), (0.849, -4.774, None), (0.925, -4.253, None)],
    "FetchPushBarrier": [(0.726, -14.873, 1.370), (0.790, -12.439, 1.075), (0.767, -14.937, 2.294)],
}


def teacher_rows(
    env: str, evaluation: dict[str, Any], members: list[int] | None = None
) -> dict[str, Any]:
    """The members' and mean numbers of one teacher's ``evaluation.json``.

    Raises:
        ValueError: the evaluation did not use the best actors, or has several settings.
    """
    if not evaluation.get("best_actors"):
        raise ValueError(
            f"the {env} evaluation did not use the best actors; run "
            "python -m jaxsafe.evaluate RUN --best-actors (Table 5.1 evaluates best_model)"
        )
    if len(evaluation["settings"]) != 1:
        raise ValueError(f"the {env} evaluation has {len(evaluation['settings'])} settings, not 1")
    setting = evaluation["settings"][0]
    runs = setting["runs"]
    if members is not None:
        by_index = {int(run["index"]): run for run in runs}
        missing = [m for m in members if m not in by_index]
        if missing or len(set(members)) != len(members):
            raise ValueError(
                f"--members {members}: the {env} evaluation has runs {sorted(by_index)} "
                "(give distinct indices among them)"
            )
        runs = [by_index[m] for m in members]
    members = []
    for run in runs:
        with_cost = run.get("cost_mode") == "reward"
        reward_key = "eval/episode_return_minus_cost" if with_cost else "eval/episode_return"
        members.append(
            {
                "name": run["name"],
                "success": float(run["eval/success_rate"]),
                "reward": float(run[reward_key]),
                "cost": float(run["eval/episode_cost"]),
            }
        )
    mean = {k: sum(m[k] for m in members) / len(members) for k in ("success", "reward", "cost")}
    return {
        "env": env,
        "episodes": setting["episodes"],
        "eval_seed": setting["eval_seed"],
        "members": members,
        "mean": mean,
        "thesis": THESIS_TABLE_5_1[env],
    }


def _cell(ours: float, thesis: float | None, digits: int = 3) -> str:
    return f"{ours:.{digits}f}" + ("" if thesis is None else f" ({thesis:.{digits}f})")


def markdown(tables: list[dict[str, Any]]) -> str:
    lines = [
        "| Environment | Member | Success (thesis) | Episode Reward (thesis) | Episode Cost (thesis) |",
        "|---|---|---|---|---|",
    ]
    for table in tables:
        thesis = table["thesis"]
        for i, member in enumerate(table["members"]):
            success, reward, cost = thesis[i] if i < len(thesis) else (None, None, None)
            lines.append(
                f"| {table['env']} | {member['name']} | {_cell(member['success'], success)} | "
                f"{_cell(member['reward'], reward)} | {_cell(member['cost'], cost)} |"
            )
        means = [sum(t[k] for t in thesis) / len(thesis) for k in (0, 1)]
        costs = [t[2] for t in thesis if t[2] is not None]
        mean_cost = sum(costs) / len(costs) if costs else None
        mean = table["mean"]
        lines.append(
            f"| {table['env']} | mean | {_cell(mean['success'], means[0])} | "
            f"{_cell(mean['reward'], means[1])} | {_cell(mean['cost'], mean_cost)} |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    for env, flag in (("FetchReach", "--reach"), ("FetchPush", "--push"),
                      ("FetchPushBarrier", "--barrier")):  # fmt: skip
        parser.add_argument(flag, metavar="RUN", help=f"the {env} teacher run directory")
    parser.add_argument("--evaluation", default="evaluation.json",
                        help="the evaluation file in each RUN (default: evaluation.json)")
    parser.add_argument("--members", type=int, nargs="+",
                        help="the run indices that form the teacher (default: all runs)")
    parser.add_argument("--out", help="also write the tables as JSON")
    args = parser.parse_args(argv)
    given = [(env, run) for env, run in (("FetchReach", args.reach), ("FetchPush", args.push),
                                         ("FetchPushBarrier", args.barrier)) if run]  # fmt: skip
    if not given:
        parser.error("give at least one of --reach, --push, --barrier")
    try:
        tables = []
        for env, run in given:
            config = flat_config(load_json(os.path.join(run, "config.json"))["config"])
            trained_on = config["env"]
            if trained_on != env:
                raise ValueError(f"{run} was trained on {trained_on}, not on {env}")
            evaluation = load_json(os.path.join(run, args.evaluation))
            tables.append(teacher_rows(env, evaluation, args.members))
    except (FileNotFoundError, ValueError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 1
    print(markdown(tables))
    if args.out:
        with open(args.out, "w") as f:
            json.dump({"table_5_1": tables}, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
