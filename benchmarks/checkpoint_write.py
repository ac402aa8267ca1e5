"""What checkpoints cost a training run: background writes against blocking ones.

Runs ``python -m jaxsafe.train TRAIN_FLAGS`` once with ``--checkpoint-background`` and
once with ``--no-checkpoint-background`` (alternating, ``--repeats`` times each), every
run in a new directory, and reads from its ``metrics.jsonl`` the seconds the loop spent
in checkpoints (``time/checkpoint_s``, the time until training could go on), the
checkpoints written and the training rate between them (``env_steps_per_s`` leaves the
checkpoint seconds out, so it shows whether a background write slows the chunks beside
it); from ``final.json`` the run's wall-clock. Both runs train the same steps.

    python benchmarks/checkpoint_write.py --json benchmarks/results/checkpoint_write_cpu.json
    python benchmarks/checkpoint_write.py --train-flags "--preset barrier_her_wide \\
        --total-env-steps 1048576 --checkpoint-interval 65536"
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import statistics
import tempfile

from bench_utils import device_info, train_subprocess, write_json

# FetchReach with 64 envs, one update per iteration and a replay of 65,536 transitions
# that is full from the second checkpoint on (orbax compresses the zeros of an empty one),
# a checkpoint every 8,192 env steps.
DEFAULT_FLAGS = (
    "--num-envs 64 --updates-per-iteration 1 --replay-capacity 65536 "
    "--total-env-steps 131072 --checkpoint-interval 8192 --log-interval 8192 "
    "--eval-interval 0 --keep-checkpoints 2"
)
MODES = {"background": "--checkpoint-background", "blocking": "--no-checkpoint-background"}


def _run(flags: list[str], mode: str, out: str) -> dict:
    final, wall_s = train_subprocess([*flags, MODES[mode]], out)
    with open(os.path.join(out, "metrics.jsonl")) as f:
        records = [json.loads(line) for line in f if line.strip()]
    checkpoint_s = [r["time/checkpoint_s"] for r in records if r["time/checkpoint_s"] > 0]
    return {
        "mode": mode,
        "checkpoints_in_loop": len(checkpoint_s),
        "checkpoint_s_total": sum(checkpoint_s),
        "checkpoint_s_median": statistics.median(checkpoint_s) if checkpoint_s else 0.0,
        "env_steps_per_s_median": statistics.median(r["env_steps_per_s"] for r in records),
        "wall_time_s": final["wall_time_s"],
        "compile_s": final["compile_s"],
        "call_s": wall_s,
        "env_steps": final["env_steps"],
        "checkpoint_bytes": _bytes(os.path.join(out, "checkpoints")),
    }


def _bytes(directory: str) -> int:
    steps = [s for s in os.listdir(directory) if s.isdigit()]
    root = os.path.join(directory, max(steps, key=int))
    return sum(os.path.getsize(os.path.join(d, f)) for d, _, fs in os.walk(root) for f in fs)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--train-flags", default=DEFAULT_FLAGS, help="flags of jaxsafe.train")
    parser.add_argument("--repeats", type=int, default=1, help="runs per mode (alternating)")
    parser.add_argument("--json", default=None, help="write the results here")
    args = parser.parse_args()
    flags = shlex.split(args.train_flags)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for repeat in range(args.repeats):
            for mode in MODES:
                rows.append(_run(flags, mode, os.path.join(tmp, f"{mode}{repeat}")))
                row = rows[-1]
                print(f"{mode:>10}: {row['checkpoints_in_loop']} checkpoints of "
                      f"{row['checkpoint_bytes'] / 1e6:.0f} MB, {row['checkpoint_s_median']:.2f} s "
                      f"each (median), {row['checkpoint_s_total']:.1f} s in all; "
                      f"{row['env_steps_per_s_median']:.0f} env steps/s between them; "
                      f"run {row['wall_time_s']:.1f} s", flush=True)  # fmt: skip
    total = {m: statistics.median(r["checkpoint_s_total"] for r in rows if r["mode"] == m)
             for m in MODES}  # fmt: skip
    ratio = total["blocking"] / max(total["background"], 1e-9)
    print(f"checkpoint seconds in the loop, blocking / background: {ratio:.1f}x")
    if args.json:
        write_json(args.json, {"device": device_info(), "train_flags": args.train_flags,
                               "runs": rows, "blocking_over_background_checkpoint_s": ratio})  # fmt: skip


if __name__ == "__main__":
    main()
