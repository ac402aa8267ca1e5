"""The final evaluation of all runs of a program (SPEC F), as ``final.json`` holds it.

:func:`final_evaluation` plays ``final_eval_episodes`` episodes per run with the shared
evaluation seed through a program's evaluator (:func:`jaxsafe.program.make_evaluator`)
and summarises them: per run, the mean, and for swept cost modes or hyper-parameters the
means of each group. Training (:mod:`jaxsafe.trainer`) and re-evaluation
(:mod:`jaxsafe.evaluate`) both call it, through :mod:`jaxsafe.program`.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import numpy as np

from jaxsafe import sweep
from jaxsafe.config import TrainConfig
from jaxsafe.evaluation import final_eval_keys


def _mean_over(per_run: list[dict[str, float]]) -> dict[str, float]:
    """Means of the metrics that every one of ``per_run`` has."""
    keys = [k for k in per_run[0] if all(k in m for m in per_run)]
    return {k: float(np.mean([m[k] for m in per_run])) for k in keys}


def _groups(runs, per_run, key: Callable) -> dict[str, dict[str, Any]]:
    """``{key(run): {"runs", "seeds", "mean"}}``, in run order."""
    members: dict[str, list[int]] = {}  # positions in ``runs`` (a subset keeps its indices)
    for position, run in enumerate(runs):
        members.setdefault(key(run), []).append(position)
    return {
        name: {
            "runs": [runs[p].index for p in positions],
            "seeds": [runs[p].seed for p in positions],
            "mean": _mean_over([per_run[p] for p in positions]),
        }
        for name, positions in members.items()
    }


def _is_safety_evaluation(run: sweep.Run) -> bool:
    return run.cost == "safety_evaluation"


def final_evaluation(
    config: TrainConfig,
    state,
    runs,
    policy: str,
    evaluator,
    cache: dict | None = None,
    selects: Callable[[sweep.Run], bool] | None = None,
) -> dict[str, Any]:
    """SPEC F: ``final_eval_episodes`` episodes per run, eval seed shared by all runs.

    Every run is evaluated with its own policy (``policy``; for a ``per_run`` program
    ``eval_act`` chooses per run); ``safety_evaluation`` runs are evaluated again with
    tanh(mu) under ``eval_deterministic/*`` (Table 5.4 "Safety Evaluation deactivated"),
    and ``reward`` runs get ``eval/episode_return_minus_cost`` (SPEC H.13). With swept
    cost modes ``by_cost_mode`` gives each mode's mean over its runs; with a
    hyper-parameter grid ``by_setting`` gives each setting's mean over its seeds.

    Args:
        config: the run config (eval seed and episodes).
        state: the swept ``TrainState`` (``agent`` and ``hparams`` with the run axis).
        runs: the run table, or the runs that ``state``'s rows are, in their order.
        policy: the program's policy (:func:`jaxsafe.evaluation.default_policy`).
        evaluator: :func:`make_evaluator` of the program.
        cache: a dict kept across calls on the same parameters (an evaluation grid):
            the tanh(mu) evaluation of the selector runs, which no (n, delta) setting
            changes, then runs once.
        selects: which runs act through the selector when ``policy`` is ``"safety"``
            (their ``hparams.safety_selector`` must be 1); default: the
            ``safety_evaluation`` runs.

    Returns:
        The ``final.json`` dict (without the training's timings).
    """
    keys = final_eval_keys(config.evaluation.eval_seed, len(runs))
    per_run = sweep.per_run_metrics(
        evaluator(config.evaluation.final_eval_episodes, policy, "eval")(
            state.agent, state.hparams, keys
        )
    )
    if selects is None:
        selects = _is_safety_evaluation
    selector_runs = [p for p, r in enumerate(runs) if selects(r)]
    if policy == "safety" and selector_runs:
        agent_state, hparams = state.agent, state.hparams
        if len(selector_runs) < len(runs):
            index = np.asarray(selector_runs)
            agent_state, hparams = jax.tree.map(lambda x: x[index], (agent_state, hparams))
        extra = None if cache is None else cache.get("eval_deterministic")
        if extra is None:
            deterministic = evaluator(
                config.evaluation.final_eval_episodes, "deterministic", "eval_deterministic"
            )
            extra = sweep.per_run_metrics(
                deterministic(agent_state, hparams, keys[: len(selector_runs)])
            )
            if cache is not None:
                cache["eval_deterministic"] = extra
        for i, metrics in zip(selector_runs, extra, strict=True):
            per_run[i] = per_run[i] | metrics
    for run, metrics in zip(runs, per_run, strict=True):
        if run.cost == "reward":  # SPEC H.13: the thesis' reward column includes -cost
            metrics["eval/episode_return_minus_cost"] = (
                metrics["eval/episode_return"] - metrics["eval/episode_cost"]
            )

    def run_policy(run) -> str:
        selector = policy == "safety" and selects(run)
        return "safety" if selector else "deterministic"

    final = {
        "status": "finished",
        "episodes": config.evaluation.final_eval_episodes,
        "policy": config.agent_cost_mode if config.sweep.cost and policy == "safety" else policy,
        "eval_seed": config.evaluation.eval_seed,
        "mean": _mean_over(per_run),
        "runs": [
            {
                "index": r.index,
                "name": r.name,
                "seed": r.seed,
                "cost_mode": r.cost,
                "policy": run_policy(r),
                "grid": r.grid,
                **m,
            }
            for r, m in zip(runs, per_run, strict=True)
        ],
    }
    if config.sweep.cost:
        final["by_cost_mode"] = _groups(runs, per_run, lambda r: r.cost)
    if config.sweep.axes():
        final["by_setting"] = _groups(runs, per_run, lambda r: r.setting)
    return final
