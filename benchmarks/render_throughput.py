"""Frames per second of the in-graph renderers (84 x 84 thesis camera) under jit + vmap.

For each backend and batch size ``E`` the batched render of ``E`` reset states of
FetchPushBarrier is compiled (compile time recorded), run once to warm up, and timed over
``--repeats`` calls (best and median wall time; frames/s = E / time). Backends:

- ``jax``: :mod:`jaxsafe.render.raycast` (pure JAX);
- ``warp``: MuJoCo Warp via ``mjx.render`` (skipped when warp-lang is missing);
- ``mjx_ray``: a baseline, *not* a renderer: ``mjx.ray`` vmapped over the 7,056 pixel
  rays, distances only (no shading, no goal marker).

``--env-steps`` also times a ``lax.scan`` of pixel-env steps (``PixelObsWrapper``,
FetchPushBarrier, 2 renders per step for the auto-reset) against the plain env, to show
what pixels add to a step. Results go to JSON naming the device.

    python benchmarks/render_throughput.py --json runs/render_throughput_cpu.json
    python benchmarks/render_throughput.py --batch-sizes 1 16 64 256 1024 4096 --env-steps
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np
from bench_utils import device_info, write_json

import jaxsafe.envs as E
from jaxsafe.render import camera as camera_lib
from jaxsafe.render import make_renderer
from jaxsafe.render.warp_backend import warp_available

ENV = "FetchPushBarrier"


def _time(fn, arg, repeats: int) -> tuple[float, float]:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(arg))
        times.append(time.perf_counter() - t0)
    return min(times), float(np.median(times))


def mjx_ray_fn(env, width: int, height: int):
    """Distances of the pixel rays with ``mjx.ray`` (baseline; no shading)."""
    from mujoco import mjx

    cam = camera_lib.thesis_camera(env)
    origin = jnp.asarray(camera_lib.basis(cam)[0], jnp.float32)
    dirs = jnp.asarray(camera_lib.pixel_rays(cam, width, height).reshape(-1, 3), jnp.float32)

    def one(data):
        dist, _ = jax.vmap(lambda v: mjx.ray(env.mjx_model, data, origin, v))(dirs)
        return dist.reshape(height, width)

    return lambda states: jax.vmap(one)(states.data)


def bench_render(env, backend: str, states, num_envs: int, repeats: int, samples: int) -> dict:
    if backend == "mjx_ray":
        fn = mjx_ray_fn(env, 84, 84)
        keep = None
    else:
        renderer = make_renderer(
            env, backend, samples=samples, num_worlds=num_envs if backend == "warp" else None
        )
        fn = renderer.render
        keep = renderer  # the warp context must outlive the compiled function
    jitted = jax.jit(fn)
    t0 = time.perf_counter()
    compiled = jitted.lower(states).compile()
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    jax.block_until_ready(compiled(states))
    first_s = time.perf_counter() - t0
    best, median = _time(compiled, states, repeats)
    del keep
    return {
        "backend": backend,
        "num_envs": num_envs,
        "samples": samples,
        "compile_s": compile_s,
        "first_call_s": first_s,
        "best_s": best,
        "median_s": median,
        "frames_per_s": num_envs / best,
        "frames_per_s_median": num_envs / median,
    }


def bench_env_steps(num_envs: int, steps: int, repeats: int) -> list[dict]:
    from jaxsafe.envs.pixels import PixelObsWrapper

    base = E.make(ENV)
    out = []
    for label, env in (("plain", base), ("pixels_jax", PixelObsWrapper(base))):

        def rollout(keys, env=env):
            s = jax.vmap(env.reset)(keys)

            def body(s, k):
                a = jax.random.uniform(k, (num_envs, env.action_size), minval=-1.0, maxval=1.0)
                return jax.vmap(env.step)(s, a), ()

            s, _ = jax.lax.scan(body, s, jax.random.split(keys[0], steps))
            return s.reward

        keys = jax.random.split(jax.random.PRNGKey(0), num_envs)
        t0 = time.perf_counter()
        compiled = jax.jit(rollout).lower(keys).compile()
        compile_s = time.perf_counter() - t0
        jax.block_until_ready(compiled(keys))
        best, median = _time(compiled, keys, repeats)
        out.append(
            {
                "env": label,
                "num_envs": num_envs,
                "steps": steps,
                "compile_s": compile_s,
                "best_s": best,
                "env_steps_per_s": num_envs * steps / best,
                "env_steps_per_s_median": num_envs * steps / median,
            }
        )
        print(
            f"  env steps {label:11s} E={num_envs:5d}: {out[-1]['env_steps_per_s']:10.0f} steps/s "
            f"(compile {compile_s:.1f} s)",
            flush=True,
        )
    return out


def main() -> None:
    on_cpu = jax.devices()[0].platform == "cpu"
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument(
        "--batch-sizes",
        type=int,
        nargs="+",
        default=[1, 16, 64] if on_cpu else [1, 16, 64, 256, 1024, 4096],
    )
    ap.add_argument("--backends", nargs="+", default=["jax", "warp", "mjx_ray"])
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--samples", type=int, default=1, help="sub-pixel samples per axis")
    ap.add_argument("--env-steps", action="store_true", help="also time pixel-env steps")
    ap.add_argument("--env-steps-envs", type=int, default=16 if on_cpu else 1024)
    ap.add_argument("--env-steps-length", type=int, default=10 if on_cpu else 100)
    ap.add_argument("--json", default=None)
    args = ap.parse_args()

    info = device_info()
    print(f"device: {info['device_kind']} ({info['platform']}), jax {info['jax']}", flush=True)
    env = E.make(ENV)
    reset = jax.jit(jax.vmap(env.reset))
    results = []
    for backend in args.backends:
        if backend == "warp" and not warp_available():
            print("warp: skipped (pip install warp-lang)", flush=True)
            continue
        for n in args.batch_sizes:
            states = reset(jax.random.split(jax.random.PRNGKey(n), n))
            r = bench_render(env, backend, states, n, args.repeats, args.samples)
            results.append(r)
            print(
                f"  {backend:8s} E={n:5d}: {r['frames_per_s']:10.0f} frames/s best, "
                f"{r['frames_per_s_median']:10.0f} median, compile {r['compile_s']:.2f} s",
                flush=True,
            )
    env_steps = (
        bench_env_steps(args.env_steps_envs, args.env_steps_length, max(args.repeats // 3, 2))
        if args.env_steps
        else []
    )

    print(f"\nrender throughput, {info['device_kind']} (84 x 84, {ENV}, samples={args.samples})")
    print(f"{'backend':10s}{'E':>7s}{'frames/s':>12s}{'median':>12s}{'compile s':>11s}")
    for r in results:
        print(
            f"{r['backend']:10s}{r['num_envs']:7d}{r['frames_per_s']:12.0f}"
            f"{r['frames_per_s_median']:12.0f}{r['compile_s']:11.2f}"
        )
    if args.json:
        write_json(
            args.json,
            {
                "benchmark": "render_throughput",
                "env": ENV,
                "device": info,
                "results": results,
                "env_steps": env_steps,
            },
        )


if __name__ == "__main__":
    main()
