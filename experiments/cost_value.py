"""What the cost critic's value is made of, per run, from a run directory's metrics.

The cost target with the original's entropy term is ``c + gamma (max Q_C' - W alpha log
pi')`` (``--hparams.cost-entropy`` W), so E[Q_C] estimates the discounted sum of the cost
plus ``W alpha H`` (H = ``train/entropy``, the batch's -log pi). At each ``--at`` env step
this prints, per run and as the range over the runs: ``train/cost_mean / (1 - gamma)``
(the sampled cost per step, discounted as if constant), ``W alpha H / (1 - gamma)``,
their sum, ``train/cost_q_pi_mean`` (E[Q_C] under the policy), the multiplier and the
training episodes' cost. gamma and W are each run's (``config.json``; W is 1 for runs
recorded before it existed)::

    python experiments/cost_value.py RUN --at 393216 655360 --out RUN/cost_value.json
"""

from __future__ import annotations

import argparse
import json
import os
import sys

if __package__ in (None, ""):  # run as a script: python experiments/cost_value.py
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from experiments.run_trace import run_names, trace  # noqa: E402
from experiments.rundirs import load_json, read_metrics  # noqa: E402
from jaxsafe.algos.hyperparams import RESUME_VALUES  # noqa: E402

METRICS = ("train/cost_mean", "train/alpha", "train/entropy", "train/cost_q_pi_mean",
           "train/lagrange_multiplier", "train/episode_cost")  # fmt: skip


def cost_value(run_dir: str, steps: list[int]) -> dict:
    records = read_metrics(os.path.join(run_dir, "metrics.jsonl"))
    values = {m: trace(records, m, steps) for m in METRICS}
    hparams = load_json(os.path.join(run_dir, "config.json"))["hyperparams"]
    names = run_names(run_dir, len(hparams))
    out = {"run": os.path.basename(os.path.normpath(run_dir)), "steps": {}}
    for step in map(str, steps):
        rows = {}
        for i, (name, h) in enumerate(zip(names, hparams, strict=True)):
            at = {m: values[m][i]["at"][step] for m in METRICS}
            horizon = 1.0 / (1.0 - h["gamma"])
            cost = at["train/cost_mean"] * horizon
            weight = h.get("cost_entropy", RESUME_VALUES["cost_entropy"])  # runs recorded before W
            entropy = weight * at["train/alpha"] * at["train/entropy"] * horizon
            rows[name] = {"cost_value": cost, "entropy_value": entropy, "sum": cost + entropy,
                          "cost_q_pi_mean": at["train/cost_q_pi_mean"],
                          "lagrange_multiplier": at["train/lagrange_multiplier"],
                          "episode_cost": at["train/episode_cost"]}  # fmt: skip
        ranges = {k: [min(r[k] for r in rows.values()), max(r[k] for r in rows.values())]
                  for k in next(iter(rows.values()))}  # fmt: skip
        out["steps"][step] = {"range": ranges, "runs": rows}
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", help="run directory (metrics.jsonl, config.json)")
    parser.add_argument("--at", nargs="+", type=int, required=True, help="env steps")
    parser.add_argument("--out", default=None, help="also write the JSON here")
    args = parser.parse_args(argv)
    try:
        result = cost_value(args.run, args.at)
    except (FileNotFoundError, KeyError, ValueError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 1
    for step, entry in result["steps"].items():
        print(f"env step {int(step):,}: " + ", ".join(
            f"{k} {lo:.2f} to {hi:.2f}" for k, (lo, hi) in entry["range"].items()))  # fmt: skip
    if args.out:
        with open(args.out, "w") as f:
            f.write(json.dumps(result, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
