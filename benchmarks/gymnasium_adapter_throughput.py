"""Env steps per second through the Gymnasium adapter against the pure-JAX path.

Paths timed on the same task and batch size, each driven from Python one batched step at
a time with the same pre-drawn numpy actions (so each pays the same host-to-device copy of
the actions):

- ``jax_step``: ``jax.jit(vmap(env.step))`` (auto-reset on, so a reset is computed on every
  step), dispatched asynchronously and blocked on once per run: the pure-JAX path with no
  device-to-host copy.
- ``gym_vector``: ``JaxsafeVectorGoalEnv.step`` (``autoreset_mode`` NEXT_STEP): one
  ``jax.device_get`` of the step's outputs per step (so every step waits for the device),
  the numpy copies and the info dict; resets are computed only on steps that need one.
- ``gym_single`` (num_envs 1 only): ``JaxsafeGoalEnv.step``, the unbatched env.
- ``to_numpy``: the crossing alone, ``JaxsafeVectorGoalEnv``'s conversion of one step's
  already computed device outputs (``jax.device_get``, numpy copies, info dict), in the
  same per-step unit.
- ``jax_scan`` (with ``--scan``): the in-graph ``lax.scan`` rollout of ``env_throughput.py``
  (random actions drawn on the device, no Python per step), the upper bound.

The paths take turns within each timing round (median and best of ``--repeats``), so a
change in the machine's load hits all of them alike. Results go to JSON that names the
device and records the machine's load.

    python benchmarks/gymnasium_adapter_throughput.py \\
        --json benchmarks/results/gymnasium_adapter_throughput_cpu.json
"""

from __future__ import annotations

import argparse
import os
import time

import jax
import numpy as np
from bench_utils import device_info, write_json

import jaxsafe.envs as E
from jaxsafe.envs import gymnasium_adapter as GA


def bench(task: str, num_envs: int, steps: int, repeats: int, scan: bool) -> list[dict]:
    """Times every path on one task and batch size; the paths take turns in each round."""
    rng = np.random.default_rng(0)
    acts = rng.uniform(-1, 1, (steps, num_envs, 4)).astype(np.float32)
    paths = {}

    env = E.make(task)
    step = jax.jit(jax.vmap(env.step))
    state = jax.jit(jax.vmap(env.reset))(GA.seed_keys(range(num_envs)))

    def run_jax(n):
        nonlocal state
        for t in range(n):
            state = step(state, acts[t])
        jax.block_until_ready(state)

    paths["jax_step"] = run_jax

    envs = GA.JaxsafeVectorGoalEnv(task, num_envs=num_envs)
    envs.reset(seed=0)

    def run_vector(n):
        for t in range(n):
            envs.step(acts[t])

    paths["gym_vector"] = run_vector

    if num_envs == 1:
        single = GA.JaxsafeGoalEnv(task)
        single.reset(seed=0)

        def run_single(n):
            for t in range(n):
                _, _, terminated, truncated, _ = single.step(acts[t, 0])
                if terminated or truncated:
                    single.reset()

        paths["gym_single"] = run_single

    if scan:

        def rollout(s, key):
            def body(s, k):
                a = jax.random.uniform(k, (num_envs, 4), minval=-1.0, maxval=1.0)
                return jax.vmap(env.step)(s, a), ()

            return jax.lax.scan(body, s, jax.random.split(key, steps))[0]

        compiled = jax.jit(rollout)
        keys = iter(jax.random.split(jax.random.PRNGKey(1), repeats + 1))

        def run_scan(n):
            nonlocal state
            state = jax.block_until_ready(compiled(state, next(keys)))

        paths["jax_scan"] = run_scan

    for fn in paths.values():
        fn(steps)  # warm-up: compiles, and for the scan the full length
    times = {name: [] for name in paths}
    for _ in range(repeats):  # interleaved, so load changes hit every path alike
        for name, fn in paths.items():
            t0 = time.perf_counter()
            fn(steps)
            times[name].append(time.perf_counter() - t0)

    # The crossing alone: one step's ready device outputs to numpy and the info dict.
    _, ready = jax.block_until_ready(
        envs._step_fn(envs.state, acts[0], np.zeros(num_envs, bool), np.bool_(False))
    )
    reps = 50
    times["to_numpy"] = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(reps):
            envs._to_numpy(ready, np.zeros(num_envs, bool))
        times["to_numpy"].append((time.perf_counter() - t0) * steps / reps)

    out = []
    for name, ts in times.items():
        median = sorted(ts)[len(ts) // 2]
        out.append(
            {
                "env": task,
                "path": name,
                "num_envs": num_envs,
                "steps_per_run": steps,
                "median_run_s": median,
                "best_run_s": min(ts),
                "ms_per_batched_step": 1e3 * median / steps,
                "ms_per_batched_step_best": 1e3 * min(ts) / steps,
                "env_steps_per_s": num_envs * steps / median,
                "env_steps_per_s_best": num_envs * steps / min(ts),
            }
        )
    base = out[0]
    for r in out:
        r["ms_over_jax_step"] = r["ms_per_batched_step"] - base["ms_per_batched_step"]
        r["ms_over_jax_step_best"] = (
            r["ms_per_batched_step_best"] - base["ms_per_batched_step_best"]
        )
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--envs", nargs="+", default=["FetchReach", "FetchPush"], choices=list(E.ENVS))
    ap.add_argument("--num-envs", nargs="+", type=int, default=[1, 16, 64])
    ap.add_argument("--steps", type=int, default=20, help="batched steps per timed run")
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--scan", action="store_true", help="also time the in-graph scan rollout")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()

    info = device_info()
    load_before = os.getloadavg()[0]
    print(f"device: {info['device_kind']} ({info['platform']}), load {load_before:.1f}", flush=True)
    results = []
    for task in args.envs:
        for n in sorted(args.num_envs):
            for r in bench(task, n, args.steps, args.repeats, args.scan):
                results.append(r)
                print(
                    f"{task:<17} {r['path']:<10} envs {n:>5}: {r['env_steps_per_s']:>10,.0f} "
                    f"env steps/s  {r['ms_per_batched_step']:8.2f} ms/step "
                    f"({r['ms_over_jax_step']:+.2f} vs jax_step; best "
                    f"{r['ms_per_batched_step_best']:.2f}, {r['ms_over_jax_step_best']:+.2f})",
                    flush=True,
                )
    if args.json:
        write_json(
            args.json,
            {
                "benchmark": "gymnasium_adapter_throughput",
                "unit": "env steps per second (1 env step = one 0.04 s control step)",
                "device": info,
                "loadavg_1min_before": load_before,
                "loadavg_1min_after": os.getloadavg()[0],
                "results": results,
            },
        )


if __name__ == "__main__":
    main()
