"""Reading ``jaxsafe.train`` run directories for the table printers (files only; no JAX work).

A run directory holds ``config.json`` (the config under ``config``, the device kind under
``device``), ``metrics.jsonl`` (one record per log interval, ``time/elapsed_s`` counted
from the start of each ``jaxsafe.train`` call) and, once training ended, ``final.json``
(the final evaluation per run and its mean, ``stop_reason``, ``wall_time_s`` of the last
call, ``device``). A run continued with ``--resume`` is several calls: its metrics restart
their clock at each call, which :func:`timing` sums.

Every reader names the file it could not read: a missing file raises FileNotFoundError,
a file that is not the JSON the trainer writes raises ValueError.
"""

from __future__ import annotations

import os
import subprocess
import sys
from dataclasses import dataclass
from typing import Any

from jaxsafe.config import FLAT_FIELDS
from jaxsafe.logging import read_json, read_jsonl

REPO_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

FINISHED_STOPS = ("total_env_steps", "target_success")
"""``final.json`` stop reasons after which a run is complete (``max_train_seconds``: the
run stopped at its time budget and continues with ``--resume``)."""


def load_json(path: str) -> dict[str, Any]:
    """The JSON object in ``path`` (:func:`jaxsafe.logging.read_json`, which names the file).

    Raises:
        FileNotFoundError: ``path`` does not exist.
        ValueError: ``path`` is not valid JSON or not a JSON object (message names it).
    """
    if not os.path.exists(path):
        raise FileNotFoundError(f"{path} does not exist (is the run finished?)")
    value = read_json(path)
    if not isinstance(value, dict):
        raise ValueError(f"{path} holds a JSON {type(value).__name__}, not an object")
    return value


def read_metrics(path: str) -> list[dict[str, Any]]:
    """The records of a ``metrics.jsonl`` (empty list when the file does not exist).

    Raises:
        ValueError: a line is not a JSON object with ``env_steps`` (names file and line).
    """
    if not os.path.exists(path):
        return []
    records = read_jsonl(path)
    for number, record in enumerate(records, start=1):
        if "env_steps" not in record:
            raise ValueError(f"{path} record {number} is not a metrics record (no env_steps)")
    return records


# Grouped config.json field -> its flag (flat) name, from the one table in jaxsafe.config.
GROUPED_NAMES = {pair: flat for flat, pair in FLAT_FIELDS.items() if pair[0] is not None}
UNGROUPED = ("hparams", "sweep")  # objects that stay objects in either layout


LIFTED_HPARAMS = ("pr_alpha", "imitation_weight")
"""Traced hyper-parameters that label table rows, read by flag name like a field."""


def flat_config(config: dict[str, Any]) -> dict[str, Any]:
    """``config.json["config"]`` by flag name (``algo``, ``pixel_robot``, ``teacher`` ...).

    The trainer writes it flat (``{"env": "FetchReach", "algo": "drq", ...}``) or, once
    TrainConfig is grouped, by group (``{"env": {"name": "FetchReach", ...}, "agent":
    {"algo": "drq", ...}, "pixels": {"enabled": true, ...}, ...}``); both read the same.
    ``pr_alpha`` is the static one of earlier versions (flat, or under ``teacher``) or, since
    it is traced, ``hparams.pr_alpha`` when set (a run of ``--sweep.pr-alpha`` has one per
    run in ``config.json["hyperparams"]``). ``imitation_weight`` is lifted from ``hparams``
    the same way.
    """
    flat: dict[str, Any] = {}
    for key, value in config.items():
        if isinstance(value, dict) and key not in UNGROUPED:
            for name, field in value.items():
                flat[GROUPED_NAMES.get((key, name), name)] = field
        else:
            flat[key] = value
    hparams = flat.get("hparams")
    for name in LIFTED_HPARAMS:
        if isinstance(hparams, dict) and hparams.get(name) is not None:
            flat.setdefault(name, hparams[name])
    return flat


def _require(data: dict[str, Any], key: str, path: str) -> Any:
    if key not in data:
        raise ValueError(f"{path} has no {key!r} entry (not written by jaxsafe.train?)")
    return data[key]


@dataclass(frozen=True)
class RunDir:
    """The files of one run directory.

    Attributes:
        path: the directory.
        info: all of ``config.json``.
        config: ``config.json["config"]`` by flag name (:func:`flat_config`).
        final: ``final.json`` or None (training not ended).
        metrics: the ``metrics.jsonl`` records, in file order.
    """

    path: str
    info: dict[str, Any]
    config: dict[str, Any]
    final: dict[str, Any] | None
    metrics: list[dict[str, Any]]

    @property
    def name(self) -> str:
        return os.path.basename(os.path.normpath(self.path))


def is_paused(final: dict[str, Any]) -> bool:
    """A ``final.json`` written at ``--max-train-seconds`` with ``--no-eval-at-time-limit``:
    a pause for a later ``--resume``, holding no evaluation."""
    return final.get("status") == "paused"


def read_run(path: str) -> RunDir:
    """Reads ``path``'s config.json, final.json (if any) and metrics.jsonl (if any).

    Raises:
        FileNotFoundError: no ``config.json`` in ``path``.
        ValueError: a file is malformed (the message names it).
    """
    config_path = os.path.join(path, "config.json")
    if not os.path.exists(config_path):
        raise FileNotFoundError(f"{config_path} does not exist: {path} is not a jaxsafe run")
    info = load_json(config_path)
    config = _require(info, "config", config_path)
    if not isinstance(config, dict):
        raise ValueError(f"{config_path}: 'config' is not an object")
    config = flat_config(config)
    final_path = os.path.join(path, "final.json")
    final = load_json(final_path) if os.path.exists(final_path) else None
    if final is not None and is_paused(final):
        final = None  # stopped for a --resume, nothing evaluated
    if final is not None:
        _require(final, "runs", final_path)
    return RunDir(path, info, config, final, read_metrics(os.path.join(path, "metrics.jsonl")))


def find_runs(paths: list[str]) -> list[str]:
    """Run directories: each path that holds a config.json, else its subdirectories that do.

    Raises:
        FileNotFoundError: a path does not exist, or neither it nor a subdirectory is a run.
    """
    found = []
    for path in paths:
        if not os.path.isdir(path):
            raise FileNotFoundError(f"{path} is not a directory")
        if os.path.exists(os.path.join(path, "config.json")):
            found.append(path)
            continue
        subdirs = [
            os.path.join(path, name)
            for name in sorted(os.listdir(path))
            if os.path.exists(os.path.join(path, name, "config.json"))
        ]
        if not subdirs:
            raise FileNotFoundError(f"{path} holds no config.json, nor does any subdirectory")
        found += subdirs
    return found


def status(run: RunDir) -> str:
    """``finished`` (complete), ``stopped at the time budget`` (resumable) or ``no final
    evaluation`` (running, interrupted, failed, or paused by ``--no-eval-at-time-limit``),
    with the last periodic evaluation."""
    if run.final is not None:
        reason = run.final.get("stop_reason", "total_env_steps")
        if reason in FINISHED_STOPS:
            return "finished" + (" (target success)" if reason == "target_success" else "")
        if reason == "max_train_seconds":
            return "stopped at the time budget"
        return f"ended ({reason})"
    evals = [r for r in run.metrics if "eval/success_rate" in r]
    if evals:
        last = evals[-1]
        return (
            f"no final evaluation; last periodic eval success {last['eval/success_rate']:.3f} "
            f"at {int(last['env_steps']):,} env steps"
        )
    return "no final evaluation"


def is_complete(run: RunDir) -> bool:
    """True when final.json says training reached its end (not its time budget); a
    final.json without ``stop_reason`` (older trainers, which had no budget) counts."""
    if run.final is None:
        return False
    return run.final.get("stop_reason", "total_env_steps") in FINISHED_STOPS


def timing(run: RunDir) -> dict[str, Any]:
    """Env steps, wall-clock, compile time, calls and device of a run.

    ``env_steps`` is per agent: final.json's, else the last metrics record's. The
    wall-clock sums the calls of a resumed run (a call's last ``time/elapsed_s``; the last
    call's final.json ``wall_time_s``, which includes the final evaluation, when final.json
    is of that call; an earlier call's final evaluation is not counted, its final.json being
    replaced); ``compile_s`` sums each call's ``time/compile_s``.
    """
    calls: list[dict[str, Any]] = []  # the last record of each call
    for record in run.metrics:
        elapsed = record.get("time/elapsed_s")
        if elapsed is None:
            continue
        same_call = calls and (
            elapsed >= calls[-1]["time/elapsed_s"]
            and record.get("time/compile_s") == calls[-1].get("time/compile_s")
        )
        if same_call:
            calls[-1] = record
        else:
            calls.append(record)
    wall = [float(r["time/elapsed_s"]) for r in calls]
    compile_s = [float(r.get("time/compile_s", 0.0)) for r in calls]
    env_steps = int(run.metrics[-1]["env_steps"]) if run.metrics else None
    final = run.final
    if final is not None and "env_steps" in final:
        if calls and int(final["env_steps"]) == int(calls[-1]["env_steps"]):
            if "wall_time_s" in final:
                wall[-1] = float(final["wall_time_s"])
        elif not calls and "wall_time_s" in final:
            wall = [float(final["wall_time_s"])]
            compile_s = [float(final.get("compile_s", 0.0))]
        env_steps = int(final["env_steps"])
    return {
        "env_steps": env_steps,
        "wall_clock_s": sum(wall) if wall else None,
        "compile_s": sum(compile_s) if compile_s else None,
        "calls": len(wall),
        "device": device(run),
    }


def device(run: RunDir) -> str:
    """The device kind recorded in final.json and config.json (``unknown`` if neither)."""
    kinds = []
    for source in (run.final or {}, run.info):
        kind = source.get("device")
        if kind:
            count = int(source.get("num_devices", 1) or 1)
            label = f"{count} x {kind}" if count > 1 else str(kind)
            if label not in kinds:
                kinds.append(label)
    return " / ".join(kinds) if kinds else "unknown"


def reward_key(cost_mode: str) -> str:
    """The final.json key of the thesis' reward column: r - c for cost mode ``reward``
    (its evaluation env subtracted the cost), the plain sum of rewards otherwise."""
    return "eval/episode_return_minus_cost" if cost_mode == "reward" else "eval/episode_return"


def results(run: RunDir) -> dict[str, Any] | None:
    """Per-seed and mean success, reward (:func:`reward_key`) and cost from final.json."""
    if run.final is None:
        return None
    path = os.path.join(run.path, "final.json")
    per_seed = []
    for entry in run.final["runs"]:
        try:
            mode = entry.get("cost_mode", "none")
            per_seed.append(
                {
                    "seed": entry.get("seed"),
                    "success": float(entry["eval/success_rate"]),
                    "reward": float(entry[reward_key(mode)]),
                    "cost": float(entry["eval/episode_cost"]),
                }
            )
        except KeyError as error:
            raise ValueError(f"{path}: a run entry has no {error.args[0]!r}") from error
    if not per_seed:
        raise ValueError(f"{path} lists no runs")

    def mean(key: str) -> float:
        return sum(s[key] for s in per_seed) / len(per_seed)

    return {
        "success": mean("success"),
        "reward": mean("reward"),
        "cost": mean("cost"),
        "per_seed": per_seed,
        "episodes": run.final.get("episodes"),
    }


def teacher_success(run: RunDir) -> dict[str, Any] | None:
    """The mean success of the teacher a student run was trained with (None: no teacher).

    Reads the teacher run's evaluation of its best actors when there is one (what the
    student's ``--teacher-checkpoint best`` uses; Table 5.1): ``evaluation.json``, else
    the first other ``evaluation*.json`` by name that evaluated the best actors without a
    grid; else its final.json. With ``--teacher-members`` the mean is over those runs.
    The teacher path in config.json is absolute; when it does not exist (run directories
    copied elsewhere) a directory of the same name next to the student is used.
    """
    teacher = run.config.get("teacher")
    if not teacher:
        return None
    members = [int(m) for m in run.config.get("teacher_members") or ()] or None
    beside = os.path.join(
        os.path.dirname(os.path.normpath(run.path)), os.path.basename(os.path.normpath(teacher))
    )
    for path in (teacher, beside):
        if not os.path.isdir(path):
            continue
        names = [n for n in os.listdir(path) if n.startswith("evaluation") and n.endswith(".json")]
        for name in sorted(names, key=lambda n: (n != "evaluation.json", n)):
            data = load_json(os.path.join(path, name))
            if data.get("best_actors") and len(data.get("settings") or ()) == 1:
                where = os.path.join(path, name)
                success = _mean_success(data["settings"][0], where, members)
                return {"path": path, "success": success, "source": "best actors"}
        final = os.path.join(path, "final.json")
        if os.path.exists(final):
            success = _mean_success(load_json(final), final, members)
            return {"path": path, "success": success, "source": "final.json"}
    return {"path": teacher, "success": None, "source": "not found"}


def _mean_success(data: Any, path: str, members: list[int] | None = None) -> float:
    try:
        if members is None:
            return float(data["mean"]["eval/success_rate"])
        by_index = {int(r["index"]): float(r["eval/success_rate"]) for r in data["runs"]}
        return sum(by_index[m] for m in members) / len(members)
    except (KeyError, TypeError, ValueError) as error:
        raise ValueError(
            f"{path} has no mean eval/success_rate"
            + ("" if members is None else f" of the teacher members {members}")
            + f" ({error!r})"
        ) from error


def format_seconds(timing_: dict[str, Any]) -> str:
    """``"264 s (12 s compile)"``, with ``", 2 calls"`` for a resumed run."""
    if timing_["wall_clock_s"] is None:
        return "unknown"
    text = f"{timing_['wall_clock_s']:.0f} s"
    if timing_["compile_s"] is not None:
        text += f" ({timing_['compile_s']:.0f} s compile"
        text += f", {timing_['calls']} calls)" if timing_["calls"] > 1 else ")"
    return text


def runs_markdown(named: list[tuple[str, str]]) -> str:
    """One Markdown line per ``(name, run directory)``: status, env steps, wall-clock,
    device; ``not run`` where the directory holds no config.json."""
    lines = [
        "| Program | Status | Env steps per agent | Wall-clock | Device |",
        "|---|---|---|---|---|",
    ]
    for name, path in named:
        if not os.path.exists(os.path.join(path, "config.json")):
            lines.append(f"| {name} | not run | – | – | – |")
            continue
        run = read_run(path)
        timing_ = timing(run)
        steps = "–" if timing_["env_steps"] is None else f"{timing_['env_steps']:,}"
        lines.append(
            f"| {name} | {status(run)} | {steps} | {format_seconds(timing_)} | "
            f"{timing_['device']} |"
        )
    return "\n".join(lines)


def execute(argv: list[str], name: str = "experiments") -> int:
    """Runs ``argv`` (its ``argv[0]`` replaced by this interpreter) with the repository on
    ``PYTHONPATH``; returns its exit status.

    Ctrl-C reaches the child too (same process group): the trainer then saves a checkpoint
    and exits with 130, which this waits for instead of killing it.
    """
    return wait(start(argv), name)


def start(argv: list[str], log: str | None = None, **env_extra: str) -> subprocess.Popen:
    """Starts ``argv`` as :func:`execute` does, without waiting; ``log``: a file that gets
    its stdout and stderr; ``env_extra``: environment variables set for it only."""
    env = dict(os.environ) | env_extra
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [REPO_ROOT, env.get("PYTHONPATH")]))
    if log is None:
        return subprocess.Popen([sys.executable, *argv[1:]], env=env)
    with open(log, "w") as out:  # the child keeps its own handle
        return subprocess.Popen(
            [sys.executable, *argv[1:]], env=env, stdout=out, stderr=subprocess.STDOUT
        )


def wait(process: subprocess.Popen, name: str = "experiments") -> int:
    """The exit status of ``process``; Ctrl-C here waits for the child to save and exit."""
    while True:
        try:
            return process.wait()
        except KeyboardInterrupt:
            print(f"{name}: interrupted; waiting for the program to exit", file=sys.stderr)
