"""Tracing and lowering time of a training run's programs: the training chunk, the
periodic evaluation and the final evaluation, lowered one after the other in one process
(what every process start pays before XLA's compile or the compilation cache's read).

    python benchmarks/trace_time.py --train-flags "--preset push_her_wide --num-envs 64" \\
        --json benchmarks/results/trace_time_cpu.json
"""

from __future__ import annotations

import argparse
import shlex
import tempfile
import time

from bench_utils import device_info, write_json

from jaxsafe import program as program_lib
from jaxsafe.train import parse_args
from jaxsafe.trainer import Trainer


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--train-flags", default="--preset push_her_wide --num-envs 64")
    parser.add_argument("--json", default=None, help="write the results here")
    args = parser.parse_args()
    config = parse_args(shlex.split(args.train_flags)).config
    trainer = Trainer(program_lib.build(config), tempfile.mkdtemp(), time.perf_counter())
    state, _ = trainer.start(False, False)
    programs = {"train_chunk": (trainer.program.sweep.train_chunk, (state,))}
    calls = trainer.evaluation_calls(state)
    programs["periodic_eval"] = calls["periodic evaluation"]
    programs["final_eval"] = calls["final evaluation"]
    seconds = {}
    for name, (fn, fn_args) in programs.items():
        start = time.perf_counter()
        fn.lower(*fn_args)
        seconds[name] = time.perf_counter() - start
        print(f"{name}: traced and lowered in {seconds[name]:.2f} s", flush=True)
    seconds["total"] = sum(seconds.values())
    print(f"total: {seconds['total']:.2f} s", flush=True)
    trainer.close()
    if args.json:
        write_json(args.json, {"train_flags": args.train_flags, "lower_s": seconds,
                               "device": device_info()})  # fmt: skip


if __name__ == "__main__":
    main()
