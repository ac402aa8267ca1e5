"""Per-run traces of a run directory's ``metrics.jsonl``: peaks, final values, values at
chosen env steps, the first step above a level, and the median training rate per segment.

    python experiments/run_trace.py RUN --metrics eval/success_rate train/alpha \
        --at 1048576 2097152 --above 0 --segments 0 1048576 2228224 --out RUN/trace.json

For every metric and run (``per_run`` values, or the logged means of a one-run program;
the run names of ``final.json`` when it holds them, else of ``config.json``, else
``run0``, ``run1``, ...): ``peak`` (value, env step), ``final`` (value, env step), ``at``
(the value of the last record at or before each ``--at`` step) and, with ``--above``,
``first_above`` (the first env step whose value exceeds it, or None); with ``--reach``,
``first_reaching`` (``[env step, time/elapsed_s]`` of the first record at or above it,
as ``--target-success`` decides, or None). ``--segments B0 B1 ...`` gives the median ``env_steps_per_s`` (per
agent) of the records in each ``(B_i, B_i+1]``. Reads files only.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
from typing import Any

if __package__ in (None, ""):  # run as a script: python experiments/run_trace.py
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from experiments.rundirs import load_json, read_metrics  # noqa: E402


def run_names(run_dir: str, count: int) -> list[str]:
    """The run names (``seed211755,cost=none``) of ``final.json``, else of ``config.json``
    (a paused run's ``final.json`` has none), else ``run<i>``."""
    for name in ("final.json", "config.json"):
        path = os.path.join(run_dir, name)
        if os.path.exists(path):
            runs = load_json(path).get("runs", [])
            if len(runs) == count:
                return [run["name"] for run in runs]
    return [f"run{i}" for i in range(count)]


def trace(
    records: list[dict[str, Any]], metric: str, at=(), above=None, reach=None
) -> list[dict]:
    """Per run: peak, final, values at ``at``, the first step above ``above`` and the
    first record at or above ``reach`` (``[env step, elapsed s]``, the trainer's
    ``--target-success`` test)."""
    if any("per_run" in r for r in records):
        points = [(r["env_steps"], r["per_run"][metric], r.get("time/elapsed_s"))
                  for r in records if metric in r.get("per_run", {})]  # fmt: skip
    else:  # a program of one run logs no per_run values: its means are its run's
        points = [(r["env_steps"], [r[metric]], r.get("time/elapsed_s"))
                  for r in records if metric in r]  # fmt: skip
    if not points:
        what = "per_run values of " if any("per_run" in r for r in records) else ""
        raise ValueError(f"no record holds {what}{metric!r}")
    if reach is not None:
        from jaxsafe.trainer import reaches_target  # jax only when asked
    out = []
    for i in range(len(points[0][1])):
        series = [(step, float(values[i])) for step, values, _ in points]
        peak = max(series, key=lambda p: p[1])
        row = {"peak": list(peak), "final": list(series[-1])}
        row["at"] = {str(s): next((v for t, v in reversed(series) if t <= s), None) for s in at}
        if above is not None:
            row["first_above"] = next((t for t, v in series if v > above), None)
        if reach is not None:
            row["first_reaching"] = next(
                ([t, e] for t, values, e in points if reaches_target(float(values[i]), reach)),
                None,
            )
        out.append(row)
    return out


def segment_rates(records: list[dict[str, Any]], bounds: list[int]) -> list[dict]:
    """Median ``env_steps_per_s`` of the records in each ``(bounds[i], bounds[i + 1]]``."""
    out = []
    for low, high in zip(bounds, bounds[1:], strict=False):
        rates = [r["env_steps_per_s"] for r in records
                 if "env_steps_per_s" in r and low < r["env_steps"] <= high]  # fmt: skip
        out.append({"from": low, "to": high, "records": len(rates),
                    "median_env_steps_per_s": statistics.median(rates) if rates else None})  # fmt: skip
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", help="run directory (metrics.jsonl)")
    parser.add_argument("--metrics", nargs="+", required=True)
    parser.add_argument("--at", nargs="*", type=int, default=[], help="env steps")
    parser.add_argument("--above", type=float, default=None, help="level for first_above")
    parser.add_argument(
        "--reach", type=float, default=None, help="level for first_reaching (>=, with seconds)"
    )
    parser.add_argument("--segments", nargs="*", type=int, default=[], help="env-step bounds")
    parser.add_argument("--out", default=None, help="also write the JSON here")
    args = parser.parse_args(argv)
    path = os.path.join(args.run, "metrics.jsonl")
    try:
        records = read_metrics(path)
        metrics = {m: trace(records, m, args.at, args.above, args.reach) for m in args.metrics}
    except (FileNotFoundError, ValueError) as error:
        print(f"error: {path}: {error}", file=sys.stderr)
        return 1
    names = run_names(args.run, len(next(iter(metrics.values()))))
    result = {
        "run": os.path.basename(os.path.normpath(args.run)),
        "runs": names,
        "metrics": {m: dict(zip(names, rows, strict=True)) for m, rows in metrics.items()},
        "segments": segment_rates(records, args.segments),
    }
    text = json.dumps(result, indent=1)
    print(text)
    if args.out:
        with open(args.out, "w") as f:
            f.write(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
