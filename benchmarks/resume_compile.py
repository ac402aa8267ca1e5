"""Compile time of a fresh run and of its resume, with one empty compilation cache.

Runs ``python -m jaxsafe.train TRAIN_FLAGS`` until ``--max-train-seconds`` pauses it
after its first chunk, then ``--resume`` of the same run directory, both with
``--compilation-cache`` in a new temporary directory. Reports each call's ``compile_s``
and ``trace_s`` (its tracing and lowering part; from its ``final.json``), its wall-clock
and the cache's entries after it. When the
resumed program is the fresh one, the resume reads it from the cache (its compile is the
tracing and the cache read) and adds no entry; otherwise it compiles again.

    python benchmarks/resume_compile.py --json benchmarks/results/resume_compile_cpu.json
    python benchmarks/resume_compile.py --train-flags "--preset barrier_her_explore \\
        --sweep.cost reward safety_training safety_evaluation lagrangian"
"""

from __future__ import annotations

import argparse
import os
import shlex
import tempfile

from bench_utils import device_info, train_subprocess, write_json

DEFAULT_FLAGS = "--total-env-steps 8192"  # the CLI's FetchReach default, 16 envs


def _call(flags: list[str], out: str, cache: str) -> dict:
    final, wall_s = train_subprocess(
        [*flags, "--compilation-cache", cache, "--max-train-seconds", "1",
         "--no-eval-at-time-limit"], out,
    )  # fmt: skip
    return {"compile_s": final["compile_s"], "trace_s": final.get("trace_s"), "wall_s": wall_s,
            "env_steps": final["env_steps"], "cache_entries": len(os.listdir(cache))}  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--train-flags", default=DEFAULT_FLAGS, help="flags of jaxsafe.train")
    parser.add_argument("--json", default=None, help="write the results here")
    args = parser.parse_args()
    flags = shlex.split(args.train_flags)
    with tempfile.TemporaryDirectory() as tmp:
        out, cache = os.path.join(tmp, "run"), os.path.join(tmp, "cache")
        fresh = _call(flags, out, cache)
        resumed = _call(["--resume"], out, cache)
    ratio = fresh["compile_s"] / resumed["compile_s"]
    for name, row in (("fresh", fresh), ("resumed", resumed)):
        print(f"{name:>8}: compile {row['compile_s']:.1f} s ({row['trace_s']:.1f} s of it "
              f"tracing and lowering), call {row['wall_s']:.1f} s, "
              f"{row['cache_entries']} cache entries after it")  # fmt: skip
    print(f"fresh / resumed compile: {ratio:.2f}x")
    if args.json:
        write_json(args.json, {"device": device_info(), "train_flags": args.train_flags,
                               "fresh": fresh, "resumed": resumed,
                               "fresh_over_resumed_compile": ratio})  # fmt: skip


if __name__ == "__main__":
    main()
