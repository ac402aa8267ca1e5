"""Reference throughput of gymnasium-robotics' Fetch envs on CPU MuJoCo.

Runs with the reference venv (``bash tests/reference/setup_refvenv.sh``)::

    .refvenv/bin/python benchmarks/gymnasium_reference_throughput.py [--seconds 3] [--json OUT.json]

Measures env steps per second (one env step = one 0.04 s control step = 20 physics
substeps) for FetchReach-v4 and FetchPush-v4:

- ``single``: one env, ``env.step`` loop with uniform random actions, reset when truncated
  (TimeLimit 50) or terminated.
- ``sync2``:  ``gymnasium.vector.SyncVectorEnv`` with 2 envs (autoreset); 2 env steps per
  vector step.
- ``async2``: ``gymnasium.vector.AsyncVectorEnv`` with 2 worker processes; 2 env steps per
  vector step.

Each measurement warms up first, then runs for ``--seconds`` wall-clock seconds. The
lead's ``benchmarks/env_throughput.py`` calls this script through a subprocess with
``--json OUT.json``.
"""

from __future__ import annotations

import argparse
import importlib.metadata as md
import json
import os
import platform
import time
import warnings

import gymnasium as gym
import gymnasium_robotics
import mujoco
import numpy as np

gym.register_envs(gymnasium_robotics)

ENV_IDS = {"FetchReach": "FetchReach-v4", "FetchPush": "FetchPush-v4"}
WARMUP_STEPS = 100


def cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def bench_single(env_id: str, seconds: float, seed: int = 0) -> dict:
    env = gym.make(env_id)
    rng = np.random.default_rng(seed)
    env.reset(seed=seed)
    env.action_space.seed(seed)

    def run(n_max: int, t_max: float) -> tuple[int, float]:
        n, t0 = 0, time.perf_counter()
        while n < n_max:
            a = rng.uniform(-1.0, 1.0, size=4)
            _, _, term, trunc, _ = env.step(a)
            n += 1
            if term or trunc:
                env.reset()
            if (n & 31) == 0 and time.perf_counter() - t0 >= t_max:
                break
        return n, time.perf_counter() - t0

    run(WARMUP_STEPS, float("inf"))
    n, dt = run(10**12, seconds)
    env.close()
    return {"env_steps": n, "seconds": dt, "env_steps_per_s": n / dt, "num_envs": 1}


def bench_vector(env_id: str, seconds: float, kind: str, num_envs: int = 2, seed: int = 0) -> dict:
    fns = [lambda: gym.make(env_id) for _ in range(num_envs)]
    if kind == "sync":
        venv = gym.vector.SyncVectorEnv(fns)
    else:
        venv = gym.vector.AsyncVectorEnv(fns)
    rng = np.random.default_rng(seed)
    venv.reset(seed=seed)

    def run(n_max: int, t_max: float) -> tuple[int, float]:
        n, t0 = 0, time.perf_counter()
        while n < n_max:
            venv.step(rng.uniform(-1.0, 1.0, size=(num_envs, 4)))
            n += 1
            if (n & 15) == 0 and time.perf_counter() - t0 >= t_max:
                break
        return n, time.perf_counter() - t0

    run(WARMUP_STEPS // num_envs, float("inf"))
    n, dt = run(10**12, seconds)
    venv.close()
    return {
        "vector_steps": n,
        "env_steps": n * num_envs,
        "seconds": dt,
        "env_steps_per_s": n * num_envs / dt,
        "num_envs": num_envs,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=3.0, help="timed seconds per measurement")
    ap.add_argument("--json", type=str, default=None, help="write results to this JSON file")
    ap.add_argument("--envs", nargs="+", default=list(ENV_IDS), choices=list(ENV_IDS))
    ap.add_argument(
        "--modes",
        nargs="+",
        default=["single", "sync2", "async2"],
        choices=["single", "sync2", "async2"],
    )
    args = ap.parse_args()
    warnings.filterwarnings("ignore")
    load_before = os.getloadavg()[0] if hasattr(os, "getloadavg") else None

    results = []
    for name in args.envs:
        env_id = ENV_IDS[name]
        for mode in args.modes:
            if mode == "single":
                r = bench_single(env_id, args.seconds)
            else:
                r = bench_vector(env_id, args.seconds, kind=mode[:-1])
            r.update({"env": name, "env_id": env_id, "mode": mode})
            results.append(r)
            print(f"{name:<11} {mode:<7} {r['env_steps_per_s']:>9.0f} env steps/s", flush=True)

    out = {
        "benchmark": "gymnasium_reference_throughput",
        "unit": "env steps per second (1 env step = 0.04 s control step = 20 physics substeps)",
        "versions": {
            "mujoco": mujoco.__version__,
            "gymnasium": gym.__version__,
            "gymnasium-robotics": md.version("gymnasium-robotics"),
            "numpy": np.__version__,
            "python": platform.python_version(),
        },
        "cpu_model": cpu_model(),
        "nproc": os.cpu_count(),
        "nproc_affinity": len(os.sched_getaffinity(0))
        if hasattr(os, "sched_getaffinity")
        else None,
        # The machine may be shared: a 1-min load average above nproc means the numbers
        # are depressed by other processes.
        "loadavg_1min_before": load_before,
        "loadavg_1min_after": os.getloadavg()[0] if hasattr(os, "getloadavg") else None,
        "seconds_per_measurement": args.seconds,
        "results": results,
    }

    print()
    print(
        f"gymnasium-robotics {out['versions']['gymnasium-robotics']}, mujoco {mujoco.__version__}, "
        f"CPU: {out['cpu_model']} (nproc {out['nproc']}, load {load_before:.1f})"
    )
    print(f"{'env':<11} {'mode':<7} {'num_envs':>8} {'env steps/s':>12}")
    for r in results:
        print(f"{r['env']:<11} {r['mode']:<7} {r['num_envs']:>8} {r['env_steps_per_s']:>12.0f}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=2)
            f.write("\n")


if __name__ == "__main__":
    main()
