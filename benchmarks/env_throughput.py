"""Env steps per second of the jaxsafe Fetch tasks under jit + vmap.

One env step is one 0.04 s control step (``n_substeps`` physics substeps). Each
measurement compiles a ``lax.scan`` of ``--steps`` batched steps with in-graph random
actions, runs it once to warm up, then times ``--repeats`` runs. Auto-reset is on, so
resets are part of the cost. Compile time and peak memory are recorded, and the results
go to JSON that names the device.

If the reference venv exists (``bash tests/reference/setup_refvenv.sh``), the same
invocation also times gymnasium-robotics' single env and 2-env vector env on this
machine and prints the ratio.

    python benchmarks/env_throughput.py --json runs/env_throughput_cpu.json
    python benchmarks/env_throughput.py --num-envs 1024 4096 16384 65536 --steps 100
    python benchmarks/env_throughput.py --envs FetchPushBarrier --finger-condim 3 4
    python benchmarks/env_throughput.py --envs FetchPush --physics-impl jax warp  # warp-lang
    python benchmarks/env_throughput.py --envs FetchPush --solver-loop while fixed
    XLA_FLAGS=--xla_force_host_platform_device_count=2 \
        python benchmarks/env_throughput.py --envs FetchPush --num-envs 128 256 --devices 1 2

``--devices N`` splits each batch of envs over the first N local devices (on a CPU, XLA
makes one device per core with ``--xla_force_host_platform_device_count``; the envs of
each device then step on their own thread).
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import subprocess
import tempfile
import time

import jax
import jax.numpy as jnp
from bench_utils import device_info, peak_memory_bytes, write_json
from jax.sharding import Mesh, NamedSharding, PartitionSpec

import jaxsafe.envs as E
from jaxsafe.envs.physics import PHYSICS_IMPLS
from jaxsafe.envs.solver_loop import SOLVER_LOOPS, check_solver_loop

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
REFERENCE_PYTHON = os.path.join(ROOT, ".refvenv", "bin", "python")


def bench(
    name: str,
    num_envs: int,
    steps: int,
    repeats: int,
    n_substeps: int,
    finger_condim: int = 3,
    solver_iterations: int = 4,
    physics_impl: str = "jax",
    devices: int = 1,
    solver_loop: str = "while",
) -> dict:
    env = E.make(
        name,
        n_substeps=n_substeps,
        finger_condim=finger_condim,
        solver_iterations=solver_iterations,
        physics_impl=physics_impl,
        solver_loop=solver_loop,
        # MuJoCo Warp's contact list is one buffer for the whole batch: size it to it
        **({"warp_max_worlds": num_envs} if physics_impl == "warp" else {}),
    )

    sharding = env_sharding(devices, num_envs)

    def rollout(state, key):
        def body(s, k):
            a = jax.random.uniform(k, (num_envs, env.action_size), minval=-1.0, maxval=1.0)
            if sharding is not None:
                a = jax.lax.with_sharding_constraint(a, sharding)
            return jax.vmap(env.step)(s, a), ()

        state, _ = jax.lax.scan(body, state, jax.random.split(key, steps))
        return state

    def key(seed: int) -> jax.Array:  # on every device of the mesh
        k = jax.random.PRNGKey(seed)
        return (
            k
            if sharding is None
            else jax.device_put(k, NamedSharding(sharding.mesh, PartitionSpec()))
        )

    reset = jax.jit(jax.vmap(env.reset), out_shardings=sharding)
    state = reset(jax.random.split(jax.random.PRNGKey(0), num_envs))
    if sharding is not None:
        state = jax.device_put(state, sharding)
    jax.block_until_ready(state)
    t0 = time.perf_counter()
    shardings = {}
    if sharding is not None:  # pinned: XLA leaves empty leaves (ctrl of the mocap arm) unsplit
        shardings = {"in_shardings": (sharding, key(1).sharding), "out_shardings": sharding}
    compiled = jax.jit(rollout, donate_argnums=0, **shardings).lower(state, key(1)).compile()
    compile_s = time.perf_counter() - t0
    state = compiled(state, key(1))  # warm-up
    jax.block_until_ready(state)
    times = []
    for r in range(repeats):
        t0 = time.perf_counter()
        state = compiled(state, key(2 + r))
        jax.block_until_ready(state)
        times.append(time.perf_counter() - t0)
    best = min(times)
    median = sorted(times)[len(times) // 2]
    assert bool(jnp.all(jnp.isfinite(state.obs["observation"]))), "NaN in observations"
    return {
        "env": name,
        "num_envs": num_envs,
        "n_substeps": n_substeps,
        "finger_condim": finger_condim,
        "solver_iterations": solver_iterations,
        "physics_impl": physics_impl,
        "solver_loop": solver_loop,
        "devices": devices,
        "steps_per_run": steps,
        "compile_s": compile_s,
        "median_run_s": median,
        "env_steps_per_s": num_envs * steps / median,
        "env_steps_per_s_best": num_envs * steps / best,
        "peak_memory_bytes": peak_memory_bytes(),
    }


def env_sharding(devices: int, num_envs: int) -> NamedSharding | None:
    """The envs' batch axis split over the first ``devices`` local devices (None: one).

    Raises:
        ValueError: fewer local devices, or ``num_envs`` not a multiple of ``devices``.
    """
    if devices == 1:
        return None
    local = jax.local_devices()
    if devices < 1 or devices > len(local):
        raise ValueError(
            f"--devices {devices}: this process has {len(local)} local device(s); on a CPU, "
            f"XLA_FLAGS=--xla_force_host_platform_device_count={max(devices, 1)} makes more"
        )
    if num_envs % devices:
        raise ValueError(f"--num-envs {num_envs} is not a multiple of --devices {devices}")
    return NamedSharding(Mesh(local[:devices], ("envs",)), PartitionSpec("envs"))


def run_reference(seconds: float) -> dict | None:
    if not os.path.exists(REFERENCE_PYTHON):
        print(
            "(no .refvenv: skipping the gymnasium-robotics reference; "
            "bash tests/reference/setup_refvenv.sh creates it)"
        )
        return None
    script = os.path.join(ROOT, "benchmarks", "gymnasium_reference_throughput.py")
    with tempfile.TemporaryDirectory() as tmp:
        out = os.path.join(tmp, "ref.json")
        subprocess.run(
            [REFERENCE_PYTHON, script, "--seconds", str(seconds), "--json", out], check=True
        )
        with open(out) as f:
            return json.load(f)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--envs", nargs="+", default=list(E.ENVS), choices=list(E.ENVS))
    ap.add_argument("--num-envs", nargs="+", type=int, default=[1, 64, 256, 1024, 4096, 16384])
    ap.add_argument("--steps", type=int, default=50, help="batched steps per timed run")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--n-substeps", nargs="+", type=int, default=[20])
    ap.add_argument(
        "--finger-condim",
        nargs="+",
        type=int,
        default=[E.FetchConfig.finger_condim],
        help="finger contact condim(s) to time (FetchConfig.finger_condim: 3 or 4)",
    )
    ap.add_argument(
        "--solver-iterations",
        nargs="+",
        type=int,
        default=[E.FetchConfig.solver_iterations],
        help="Newton iterations per substep to time (FetchConfig.solver_iterations)",
    )
    ap.add_argument(
        "--physics-impl",
        nargs="+",
        default=[E.FetchConfig.physics_impl],
        choices=list(PHYSICS_IMPLS),
        help="physics implementation(s) to time (jaxsafe.envs.physics; warp needs warp-lang)",
    )
    ap.add_argument(
        "--solver-loop",
        nargs="+",
        default=[E.FetchConfig.solver_loop],
        choices=list(SOLVER_LOOPS),
        help="Newton loop(s) to time (FetchConfig.solver_loop; 'fixed' with the jax "
        "implementation only: jaxsafe.envs.solver_loop)",
    )
    ap.add_argument(
        "--devices",
        nargs="+",
        type=int,
        default=[1],
        help="local devices to split each batch of envs over (see the module doc for CPUs)",
    )
    ap.add_argument(
        "--max-seconds",
        type=float,
        default=60.0,
        help="stop growing num_envs once one run takes longer than this",
    )
    ap.add_argument("--reference-seconds", type=float, default=3.0)
    ap.add_argument("--no-reference", action="store_true")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()

    info = device_info()
    print(f"device: {info['device_kind']} ({info['platform']}), jax {info['jax']}", flush=True)
    results = []
    for name in args.envs:
        grid = itertools.product(
            args.physics_impl,
            args.n_substeps,
            args.finger_condim,
            args.solver_iterations,
            args.devices,
            args.solver_loop,
        )
        for impl, n_substeps, condim, iterations, devices, loop in grid:
            try:
                check_solver_loop(loop, impl)
            except ValueError:
                continue  # a pair the env refuses (fixed: MJX's JAX solver only)
            for num_envs in sorted(args.num_envs):
                if devices > 1 and num_envs % devices:
                    continue  # a batch that does not split evenly
                try:
                    r = bench(
                        name,
                        num_envs,
                        args.steps,
                        args.repeats,
                        n_substeps,
                        condim,
                        iterations,
                        impl,
                        devices,
                        loop,
                    )
                except Exception as e:  # out of memory: record it and stop growing
                    msg = str(e).splitlines()[0][:200]
                    print(f"{name} num_envs={num_envs}: failed ({msg})", flush=True)
                    results.append(
                        {
                            "env": name,
                            "num_envs": num_envs,
                            "n_substeps": n_substeps,
                            "finger_condim": condim,
                            "solver_iterations": iterations,
                            "physics_impl": impl,
                            "solver_loop": loop,
                            "devices": devices,
                            "error": msg,
                        }
                    )
                    break
                results.append(r)
                print(
                    f"{name:<17} {impl:<4} {loop:<5} substeps {n_substeps:>2} condim {condim} "
                    f"iters {iterations} devices {devices} "
                    f"envs {num_envs:>6}: "
                    f"{r['env_steps_per_s']:>12,.0f} env steps/s  compile {r['compile_s']:5.1f} s"
                    f"  peak {r['peak_memory_bytes'] / 2**20:8.0f} MiB",
                    flush=True,
                )
                if r["median_run_s"] > args.max_seconds:
                    break

    reference = None if args.no_reference else run_reference(args.reference_seconds)
    ratios = []
    if reference:
        for ref in reference["results"]:
            ours = [
                r
                for r in results
                if r.get("env") == ref["env"]
                and "error" not in r
                and r["n_substeps"] == 20
                and r["finger_condim"] == E.FetchConfig.finger_condim
                and r["solver_iterations"] == E.FetchConfig.solver_iterations
                and r["physics_impl"] == E.FetchConfig.physics_impl
                and r["solver_loop"] == E.FetchConfig.solver_loop
            ]
            for devices in sorted({r["devices"] for r in ours}):
                mine = [r for r in ours if r["devices"] == devices]
                single = next((r for r in mine if r["num_envs"] == 1), None)
                best = max(mine, key=lambda r: r["env_steps_per_s"])
                ratios.append(
                    {
                        "env": ref["env"],
                        "reference_mode": ref["mode"],
                        "reference_env_steps_per_s": ref["env_steps_per_s"],
                        "devices": devices,
                        "jaxsafe_single_env_ratio": single["env_steps_per_s"]
                        / ref["env_steps_per_s"]
                        if single
                        else None,
                        "jaxsafe_best": best["env_steps_per_s"],
                        "jaxsafe_best_num_envs": best["num_envs"],
                        "jaxsafe_best_ratio": best["env_steps_per_s"] / ref["env_steps_per_s"],
                    }
                )

    print()
    print(
        f"{'env':<17} {'impl':<4} {'loop':<5} {'substeps':>8} {'condim':>6} {'devices':>7} {'num_envs':>8} "
        f"{'env steps/s':>13} "
        f"{'compile s':>9} {'peak MiB':>9}"
    )
    for r in results:
        head = (
            f"{r['env']:<17} {r['physics_impl']:<4} {r['solver_loop']:<5} {r['n_substeps']:>8} "
            f"{r['finger_condim']:>6} {r['devices']:>7} {r['num_envs']:>8}"
        )
        if "error" in r:
            print(f"{head}  failed: {r['error'][:40]}")
        else:
            print(
                f"{head} "
                f"{r['env_steps_per_s']:>13,.0f} {r['compile_s']:>9.1f} "
                f"{r['peak_memory_bytes'] / 2**20:>9.0f}"
            )
    for q in ratios:
        single = q["jaxsafe_single_env_ratio"]
        print(
            f"{q['env']}: gymnasium-robotics {q['reference_mode']} "
            f"{q['reference_env_steps_per_s']:,.0f}/s; jaxsafe 1 env "
            f"{'n/a' if single is None else f'{single:.2f}x'}, best "
            f"{q['jaxsafe_best_ratio']:.2f}x ({q['jaxsafe_best_num_envs']} envs on "
            f"{q['devices']} device(s))"
        )
    if args.json:
        write_json(
            args.json,
            {
                "benchmark": "env_throughput",
                "device": info,
                "results": results,
                "reference": reference,
                "ratios": ratios,
            },
        )


if __name__ == "__main__":
    main()
