"""Compile and run time of the behaviour-goal density (``--explore-goals frontier``).

Times :func:`jaxsafe.goal_explore.log_density` as the training program runs it: vmapped
over ``A`` agents, ``E`` envs x ``CANDIDATES`` points each against ``REFERENCES``
reference goals. ``--forms`` picks the implementations:

- ``axes`` (jaxsafe's): one ``[..., R]`` squared difference per goal axis, summed;
- ``broadcast`` (jaxsafe's form until 2026-12-23): a ``[..., R, G]`` difference summed
  over its last axis. At 12 agents x 1024 envs that intermediate holds 604 M floats; the
  12-agent ``barrier_her_explore`` program that used it compiled for 1031 s on an H100.

For each form and shape: compile time (``lower().compile()``), then the best and median
of ``--repeats`` calls, and the largest difference from the first form's output.

``--autotune on off no-fusion`` measures each setting of XLA:GPU's autotuning in a process
of its own, with the flags ``python -m jaxsafe.train --gpu-autotune SETTING`` sets
(``jaxsafe.xla_options.SETTING_FLAGS``), stopped after ``--timeout`` seconds; on one H100 the ``on`` process did not
print within 100 s at 6 agents x 1,024 envs (benchmarks/results/slow_compile_h100/).

    python benchmarks/explore_density.py --agents 12 --envs 256 1024 \
        --json benchmarks/results/explore_density_cpu.json
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
from bench_utils import device_info, rows_with_autotune, write_json

from jaxsafe import goal_explore
from jaxsafe.xla_options import SETTING_FLAGS


def broadcast_log_density(points, references, bandwidth):
    """The earlier form: a ``[..., R, G]`` difference, squared and summed over ``G``."""
    scale = jnp.maximum(jnp.sqrt(jnp.mean(jnp.var(references, axis=0))), 1e-6)
    diff = (points[..., None, :] - references) / scale
    sq = jnp.sum(jnp.square(diff), axis=-1) / (2.0 * jnp.square(bandwidth))
    return jax.nn.logsumexp(-sq, axis=-1) - jnp.log(references.shape[0])


FORMS = {"axes": goal_explore.log_density, "broadcast": broadcast_log_density}


def measure(form: str, agents: int, envs: int, repeats: int, bandwidth: float = 0.2):
    rng = np.random.default_rng(0)
    shape = (agents, envs, goal_explore.CANDIDATES, 3)
    points = jnp.asarray(rng.normal(size=shape).astype(np.float32))
    refs = jnp.asarray(rng.normal(size=(agents, goal_explore.REFERENCES, 3)).astype(np.float32))
    fn = jax.jit(jax.vmap(lambda p, r: FORMS[form](p, r, bandwidth)))
    t0 = time.perf_counter()
    compiled = fn.lower(points, refs).compile()
    compile_s = time.perf_counter() - t0
    out = jax.block_until_ready(compiled(points, refs))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = jax.block_until_ready(compiled(points, refs))
        times.append(time.perf_counter() - t0)
    return {"compile_s": compile_s, "best_s": min(times), "median_s": float(np.median(times))}, out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--agents", type=int, nargs="+", default=[12])
    parser.add_argument("--envs", type=int, nargs="+", default=[256, 1024])
    parser.add_argument("--forms", nargs="+", choices=sorted(FORMS), default=["axes", "broadcast"])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--json", default=None, help="write the results here")
    parser.add_argument("--autotune", nargs="+", choices=list(SETTING_FLAGS), default=None,
                        help="each setting of XLA:GPU's autotuning in its own process")  # fmt: skip
    parser.add_argument("--timeout", type=float, default=120.0,
                        help="seconds before an --autotune process is stopped")  # fmt: skip
    args = parser.parse_args()
    if args.autotune:
        rows = [row for setting in args.autotune for row in _in_child(setting, args)]
        if args.json:
            write_json(args.json, {"device": device_info(), "results": rows})
        return
    rows = []
    for agents in args.agents:
        for envs in args.envs:
            first = None
            for form in args.forms:
                row, out = measure(form, agents, envs, args.repeats)
                out = np.asarray(out)
                first = out if first is None else first
                row.update(form=form, agents=agents, envs=envs,
                           max_abs_diff_from_first=float(np.abs(out - first).max()))  # fmt: skip
                rows.append(row)
                print(f"{form:>9} A={agents:>3} E={envs:>5}: compile {row['compile_s']:.2f} s, "
                      f"best {row['best_s'] * 1e3:.1f} ms, median {row['median_s'] * 1e3:.1f} ms, "
                      f"max |diff| {row['max_abs_diff_from_first']:.2e}")  # fmt: skip
    if args.json:
        write_json(args.json, {"device": device_info(), "results": rows})


def _in_child(setting: str, args) -> list[dict]:
    """This script's rows for one autotuning setting, measured by a child process."""

    def command(out: str) -> list[str]:
        return [sys.executable, os.path.abspath(__file__), "--agents", *map(str, args.agents),
                "--envs", *map(str, args.envs), "--forms", *args.forms,
                "--repeats", str(args.repeats), "--json", out]  # fmt: skip

    return rows_with_autotune(setting, command, key="results", tag="autotune", timeout=args.timeout)


if __name__ == "__main__":
    main()
