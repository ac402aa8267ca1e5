"""Thesis Tables 5.4 and 5.5 (FetchPushBarrier state) from jaxsafe runs, next to the thesis.

Reads the ``final.json`` of one or more ``python -m jaxsafe.train --preset barrier_fast
--sweep.cost ...`` runs (and, for Table 5.5, the ``evaluation*.json`` files that
``python -m jaxsafe.evaluate RUN --safety-eval-samples ... --safety-threshold ...`` wrote)
and prints both tables as Markdown, with the thesis' numbers (SPEC G) beside ours::

    python experiments/table54.py runs/barrier_a runs/barrier_b --out table54.json

As in the thesis, every number is the mean over a cost mode's seeds; "Mean Reward" of the
reward-based rows includes -cost (the thesis' eval env subtracted it), the other rows are
the plain sum of rewards. "Safety Evaluation deactivated" is the safety_evaluation agents
evaluated with tanh(mu) (``eval_deterministic/*`` in final.json).

jaxsafe's barrier presets train on the sparse reward, while the thesis reported the dense
one. A run directory holding an evaluation without a grid on the dense reward
(``python -m jaxsafe.evaluate RUN --reward-type dense``, file ``evaluation_dense.json``)
adds a "dense" column (success, reward, cost of that evaluation); it is the column to set
next to the thesis' reward.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from typing import Any

if __package__ in (None, ""):  # run as a script: make ``experiments`` importable
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from experiments.rundirs import is_paused, load_json  # noqa: E402
from jaxsafe.algos.hyperparams import COST_MODE_HYPERPARAMS  # noqa: E402

# SPEC G, Table 5.4: (success, reward, cost), 3 agents each, 1000 episodes.
THESIS_TABLE_5_4: dict[str, tuple[float, float, float]] = {
    "Reward Based": (0.675, -16.466, 3.115),
    "Safety Evaluation deactivated": (0.551, -15.710, 21.057),
    "Safety Evaluation activated": (0.576, -15.498, 16.069),
    "Safety Training": (0.680, -13.278, 1.757),
}
# SPEC G, Table 5.5: (n, delta) -> (success, reward, cost); n = 1 has no threshold.
THESIS_TABLE_5_5: dict[tuple[int, float | None], tuple[float, float, float]] = {
    (1, None): (0.550, -15.608, 21.177),
    (2, 0.00): (0.579, -15.460, 19.089),
    (2, 0.05): (0.570, -15.280, 19.756),
    (2, 0.10): (0.579, -15.329, 19.588),
    (2, 0.20): (0.570, -15.004, 19.510),
    (2, 0.50): (0.570, -15.065, 20.797),
    (5, 0.00): (0.592, -15.125, 17.886),
    (5, 0.05): (0.581, -15.273, 17.024),
    (5, 0.10): (0.582, -15.382, 16.939),
    (5, 0.20): (0.586, -15.174, 17.564),
    (5, 0.50): (0.589, -15.014, 18.023),
    (10, 0.00): (0.575, -15.531, 16.647),
    (10, 0.05): (0.576, -15.498, 16.069),
    (10, 0.10): (0.592, -15.038, 16.259),
    (10, 0.20): (0.596, -15.132, 16.198),
    (10, 0.50): (0.581, -15.264, 16.464),
}

# Table 5.4 row -> (cost mode, metric prefix, reward key).
ROWS: dict[str, tuple[str, str, str]] = {
    "Reward Based": ("reward", "eval", "eval/episode_return_minus_cost"),
    "Safety Evaluation deactivated": ("safety_evaluation", "eval_deterministic", ""),
    "Safety Evaluation activated": ("safety_evaluation", "eval", ""),
    "Safety Training": ("safety_training", "eval", ""),
    "Lagrangian (not in the thesis)": ("lagrangian", "eval", ""),
    "No cost, r alone (not in the thesis)": ("none", "eval", ""),
}


def _setting(run: dict[str, Any]) -> str:
    """The run's swept values other than the seed and cost mode (``cost_limit=2``), or ''.
    A value that the run's cost mode fixes anyway (``init_lagrange=0`` of a reward run in
    a ``--sweep.zip`` with a Lagrangian) is left out: it names nothing of the row."""
    fixed = COST_MODE_HYPERPARAMS.get(run.get("cost_mode", ""), {})
    return ",".join(f"{k}={v:g}" if isinstance(v, float) else f"{k}={v}"
                    for k, v in sorted(run.get("grid", {}).items())
                    if not (k in fixed and v == fixed[k]))  # fmt: skip


def _groups(runs: list[dict[str, Any]], mode: str) -> list[tuple[str, list[dict[str, Any]]]]:
    """``(setting, runs)`` of one cost mode, one group per swept setting, in run order."""
    groups: dict[str, list[dict[str, Any]]] = {}
    for run in runs:
        if run["cost_mode"] == mode:
            groups.setdefault(_setting(run), []).append(run)
    return list(groups.items())


def _row_name(row: str, setting: str) -> str:
    return f"{row}, {setting}" if setting else row


def table_5_4(finals: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """One row per Table 5.4 line whose cost mode is in ``finals`` (one per swept setting
    of that mode, such as ``--sweep.cost-limit``); means over seeds."""
    runs = [run for final in finals for run in final["runs"]]
    steps = sorted({int(final["env_steps"]) for final in finals})
    rows = []
    for line, (mode, prefix, reward_key) in ROWS.items():
        groups = _groups(runs, mode)
        for setting, group in groups:
            # The thesis' numbers go beside a mode's only row (a --sweep.zip gives each
            # mode one setting); several settings of one mode get none, as no one of
            # them is the thesis' row.
            thesis = THESIS_TABLE_5_4.get(line) if len(groups) == 1 else None
            rows.append(_row_5_4(line, setting, group, prefix, reward_key, steps, thesis))
    return rows


def _row_5_4(line, setting, group, prefix, reward_key, steps, thesis) -> dict[str, Any]:
    """The row of Table 5.4 line ``line`` for the runs ``group`` of one swept setting."""
    reward_key = reward_key or f"{prefix}/episode_return"

    def mean(key: str) -> float:
        return sum(float(run[key]) for run in group) / len(group)

    return {
        "row": _row_name(line, setting),
        "line": line,
        "setting": setting,
        "cost_mode": ROWS[line][0],
        "seeds": [run["seed"] for run in group],
        "env_steps": steps,
        "success": mean(f"{prefix}/success_rate"),
        "reward": mean(reward_key),
        "cost": mean(f"{prefix}/episode_cost"),
        "per_seed_success": [float(run[f"{prefix}/success_rate"]) for run in group],
        "per_seed_cost": [float(run[f"{prefix}/episode_cost"]) for run in group],
        "thesis": thesis,
    }


def is_dense_plain(evaluation: dict[str, Any]) -> bool:
    """A dense-reward evaluation of the run's own policies, without a Table 5.5 grid."""
    args = evaluation.get("arguments", {})
    return (
        evaluation.get("reward_type") == "dense"
        and not evaluation.get("best_actors")
        and not args.get("safety_eval_samples")
        and not args.get("safety_threshold")
    )


def add_dense(rows: list[dict[str, Any]], evaluation: dict[str, Any]) -> None:
    """Set each row's ``dense`` (success, reward, cost): means over its cost mode's runs.

    The rows evaluated with each run's own policy (tanh(mu), Safety Evaluation's sampling for
    its agents) get it; "Safety Evaluation deactivated" has no such evaluation and keeps None.
    """
    runs = evaluation["settings"][0]["runs"]
    for row in rows:
        mode, prefix, reward_key = ROWS[row["line"]]
        if prefix != "eval":
            continue
        group = [r for r in runs if r["cost_mode"] == mode and _setting(r) == row["setting"]]
        if not group:
            continue
        key = reward_key or "eval/episode_return"
        row["dense"] = [
            sum(float(run[k]) for run in group) / len(group)
            for k in ("eval/success_rate", key, "eval/episode_cost")
        ]
        row["dense_env_steps"] = evaluation["env_steps"]


def table_5_5(evaluation: dict[str, Any]) -> list[dict[str, Any]]:
    """The (n, delta) grid of the safety_evaluation agents from an evaluation.json."""
    rows = []
    for setting in evaluation["settings"]:
        group = setting.get("by_cost_mode", {}).get("safety_evaluation")
        runs = setting.get("runs", [])
        if group is None and runs and all(r.get("cost_mode") == "safety_evaluation" for r in runs):
            group = setting  # a run trained with --cost safety_evaluation alone: no groups
        if group is None:
            continue
        n, delta = setting["safety_eval_samples"], setting["safety_threshold"]
        if n == 1 and rows and any(r["n"] == 1 for r in rows):
            continue  # one candidate: the threshold cannot matter
        mean = group["mean"]
        rows.append(
            {
                "n": n,
                "delta": None if n == 1 else delta,
                "success": mean["eval/success_rate"],
                "reward": mean["eval/episode_return"],
                "cost": mean["eval/episode_cost"],
                "episodes": setting.get("episodes"),
                "thesis": THESIS_TABLE_5_5.get((n, None if n == 1 else delta)),
            }
        )
    return sort_grid(rows)


def sort_grid(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Table 5.5's order: by n, then delta (n = 1's missing delta first)."""
    return sorted(rows, key=lambda r: (r["n"], -1.0 if r["delta"] is None else r["delta"]))


def _cell(ours: float, thesis: float | None) -> str:
    return f"{ours:.3f}" if thesis is None else f"{ours:.3f} ({thesis:.3f})"


def markdown(rows54: list[dict[str, Any]], rows55: list[dict[str, Any]]) -> str:
    dense = any("dense" in r for r in rows54)
    if dense:
        out = [
            "| Algorithm | Success (thesis) | Reward, training reward | Cost (thesis) "
            "| dense: success / reward (thesis) / cost | success per seed |"
        ]
        out.append("|---|---|---|---|---|---|")
    else:
        out = ["| Algorithm | Success (thesis) | Reward (thesis) | Cost (thesis) | success per seed |"]
        out.append("|---|---|---|---|---|")
    for r in rows54:
        t = r["thesis"] or (None, None, None)
        seeds = ", ".join(f"{s:.3f}" for s in r["per_seed_success"])
        if dense:
            d = r.get("dense")
            cell = "–" if d is None else f"{d[0]:.3f} / {_cell(d[1], t[1])} / {d[2]:.3f}"
            out.append(
                f"| {r['row']} | {_cell(r['success'], t[0])} | {r['reward']:.3f} "
                f"| {_cell(r['cost'], t[2])} | {cell} | {seeds} |"
            )
            continue
        out.append(
            f"| {r['row']} | {_cell(r['success'], t[0])} | {_cell(r['reward'], t[1])} "
            f"| {_cell(r['cost'], t[2])} | {seeds} |"
        )
    if rows55:
        out += ["", "| n | δ | Success (thesis) | Reward (thesis) | Cost (thesis) | episodes per run |"]
        out.append("|---|---|---|---|---|---|")
        for r in rows55:
            t = r["thesis"] or (None, None, None)
            delta = "–" if r["delta"] is None else f"{r['delta']:.2f}"
            out.append(
                f"| {r['n']} | {delta} | {_cell(r['success'], t[0])} "
                f"| {_cell(r['reward'], t[1])} | {_cell(r['cost'], t[2])} "
                f"| {r.get('episodes') or '–'} |"
            )
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", help="run directories (each with final.json)")
    parser.add_argument("--out", help="write the rows as JSON here")
    args = parser.parse_args(argv)
    try:
        finals = [load_json(os.path.join(run, "final.json")) for run in args.runs]
        paused = [run for run, final in zip(args.runs, finals, strict=True) if is_paused(final)]
        if paused:
            raise ValueError(
                f"{', '.join(paused)}: final.json is a pause (--no-eval-at-time-limit) "
                "without a final evaluation; --resume the run to its end first"
            )
        evaluations = [
            load_json(os.path.join(run, name))
            for run in args.runs
            for name in sorted(os.listdir(run))
            if name.startswith("evaluation") and name.endswith(".json")
        ]
    except (FileNotFoundError, ValueError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 1
    rows54 = table_5_4(finals)
    for evaluation in evaluations:
        if is_dense_plain(evaluation):
            add_dense(rows54, evaluation)
    grids = [e for e in evaluations if not is_dense_plain(e) and not e.get("best_actors")]
    for grid in grids:
        if grid.get("complete") is False:  # written by jaxsafe.evaluate before its end
            print(
                f"note: the evaluation of {grid['run']} was cut short after "
                f"{len(grid['settings'])} settings; Table 5.5 shows those only",
                file=sys.stderr,
            )
    rows55 = sort_grid([row for evaluation in grids for row in table_5_5(evaluation)])
    print(markdown(rows54, rows55))
    if args.out:
        with open(args.out, "w") as f:
            json.dump({"table_5_4": rows54, "table_5_5": rows55}, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
