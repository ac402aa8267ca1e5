"""Fake ``jaxsafe.train`` run directories for the table-printer tests.

They hold the files and fields the trainer writes (compare ``benchmarks/results/*/``):
``config.json`` (``config``, ``runs``, ``device``, ``num_devices``), ``metrics.jsonl``
(``env_steps``, ``time/elapsed_s``, ``time/compile_s``, periodic ``eval/*``) and
``final.json`` (``runs`` with ``eval/*`` per seed, ``mean``, ``stop_reason``,
``env_steps``, ``wall_time_s``, ``compile_s``, ``device``).
"""

from __future__ import annotations

import json
import os
from typing import Any

H100 = "NVIDIA H100 80GB HBM3"

PIXEL_STUDENT = {
    "env": "FetchReach",
    "algo": "drq",
    "cost": "none",
    "pixels": True,
    "pixel_robot": True,
    "teacher": None,
    "teacher_checkpoint": "best",
    "pr_alpha_schedule": "constant",
    "pr_alpha": 1.0,
    "pr_reward_min": -20.0,
    "num_envs": 16,
    "total_env_steps": 100_000,
    "seeds": 3,
    "seed_list": [],
    "eval_seed": 865110,
}


def write_json(path: str, data: Any) -> None:
    with open(path, "w") as f:
        json.dump(data, f, indent=1)


def write_run(
    path: str,
    config: dict[str, Any],
    results: list[tuple[float, float, float]] | None,
    *,
    seeds: tuple[int, ...] | None = None,
    stop_reason: str = "total_env_steps",
    env_steps: int = 100_000,
    calls: tuple[tuple[float, float], ...] = ((300.0, 40.0),),
    final_wall_time_s: float | None = None,
    device: str | None = H100,
    grids: list[dict[str, float]] | None = None,
    cost_modes: list[str] | None = None,
) -> str:
    """A run directory with one agent per ``results`` entry (success, return, cost).

    Args:
        path: the directory (created).
        config: the ``config`` fields (others are left out, as an older trainer would).
        results: per seed (success, return, cost); None writes no final.json.
        seeds: the seeds (default 0, 1, ...).
        stop_reason: final.json's stop reason.
        env_steps: env steps per agent at the end.
        calls: (last time/elapsed_s, time/compile_s) per trainer call (several: resumed).
        final_wall_time_s: final.json's wall_time_s (default: the last call's elapsed + 5).
        device: the device kind in config.json and final.json (None: not recorded).
        grids: each agent's swept hyper-parameters (final.json's ``grid``; default none).
        cost_modes: each agent's cost mode (a ``--sweep.cost`` program; default: the
            config's ``cost`` for all).
    """
    os.makedirs(path)
    count = len(results) if results is not None else 1
    seeds = seeds or tuple(range(count))
    modes = cost_modes or [config.get("cost", "none")] * len(seeds)
    runs = [{"index": i, "seed": s, "name": f"seed{s}", "cost": cost}
            for i, (s, cost) in enumerate(zip(seeds, modes, strict=True))]  # fmt: skip
    info: dict[str, Any] = {"config": config, "runs": runs, "jax_version": "0.11.2"}
    if device is not None:
        info |= {"device": device, "num_devices": 1}
    write_json(os.path.join(path, "config.json"), info)

    records = []
    for number, (elapsed, compile_s) in enumerate(calls, start=1):
        steps = env_steps * number // len(calls)
        for fraction in (0.5, 1.0):
            records.append(
                {
                    "env_steps": int(steps * fraction) if fraction < 1 else steps,
                    "iteration": 1,
                    "train/success_rate": 0.5,
                    "time/elapsed_s": elapsed * fraction,
                    "time/compile_s": compile_s,
                    "time/eval_s": 1.0,
                }
            )
    records[-1] |= {"eval/success_rate": 0.25, "eval/episode_return": -9.0}
    with open(os.path.join(path, "metrics.jsonl"), "w") as f:
        f.writelines(json.dumps(record) + "\n" for record in records)

    if results is None:
        return path
    entries = []
    grids = grids or [{}] * len(results)
    rows = zip(seeds, results, grids, modes, strict=True)
    for index, (seed, (success, ret, c), grid, cost) in enumerate(rows):
        entry = {"index": index, "name": f"seed{seed}", "seed": seed, "cost_mode": cost,
                 "policy": "deterministic", "grid": grid, "eval/success_rate": success,
                 "eval/episode_return": ret, "eval/episode_cost": c,
                 "eval/episodes": 1000.0}  # fmt: skip
        if cost == "reward":
            entry["eval/episode_return_minus_cost"] = ret - c
        if cost == "safety_evaluation":  # the trainer adds tanh(mu) beside the selector
            entry |= {"eval_deterministic/success_rate": success,
                      "eval_deterministic/episode_return": ret,
                      "eval_deterministic/episode_cost": c}  # fmt: skip
        entries.append(entry)
    keys = ("eval/success_rate", "eval/episode_return", "eval/episode_cost")
    final: dict[str, Any] = {
        "status": "finished",
        "episodes": 1000,
        "policy": "deterministic",
        "eval_seed": config.get("eval_seed", 0),
        "mean": {k: sum(e[k] for e in entries) / len(entries) for k in keys},
        "runs": entries,
        "stop_reason": stop_reason,
        "target_reached": None,
        "env_steps": env_steps,
        "wall_time_s": final_wall_time_s if final_wall_time_s is not None else calls[-1][0] + 5,
        "compile_s": calls[-1][1],
    }
    if device is not None:
        final |= {"device": device, "num_devices": 1}
    write_json(os.path.join(path, "final.json"), final)
    return path


def write_teacher_evaluation(
    path: str, successes: list[float], name: str = "evaluation.json"
) -> None:
    """An ``evaluate --best-actors`` evaluation file for the teacher run at ``path``."""
    runs = [{"index": i, "name": f"seed{i}", "cost_mode": "none", "eval/success_rate": s,
             "eval/episode_return": -1.0, "eval/episode_cost": 0.0}
            for i, s in enumerate(successes)]  # fmt: skip
    mean = {"eval/success_rate": sum(successes) / len(successes), "eval/episode_return": -1.0,
            "eval/episode_cost": 0.0}  # fmt: skip
    setting = {"safety_eval_samples": 10, "safety_threshold": None, "episodes": 1000,
               "eval_seed": 582784, "mean": mean, "runs": runs}  # fmt: skip
    write_json(
        os.path.join(path, name),
        {"run": path, "best_actors": {"score": [0.0] * len(runs)}, "settings": [setting]},
    )
