"""Pixel agents at thesis size: update and replay throughput, replay memory. NOT a test.

    python benchmarks/pixel_throughput.py --algo drq sac_ae sac --batch-size 256 --seeds 1
    python benchmarks/pixel_throughput.py --algo drq --size reach --cnn-dtype float32 bfloat16
    python benchmarks/pixel_throughput.py --algo drq --size reach --cnn-dtype bfloat16 \
        --cnn-conv xla slices --seeds 1 4 --run-map vmap sequential --skip-replay

Measures, on the default JAX device:

- one compiled gradient update of each ``--algo`` and ``--cnn-dtype`` (84 x 84 x 9 pixels
  + robot vector; ``--size barrier``: the FetchPushBarrier pixel networks of SPEC C.5,
  feature 1024, hidden 1024 512 256, robot 64 128; ``--size reach``: the FetchReach ones,
  feature 128, hidden 256 256, robot 32 64), vmapped over ``--seeds`` agents (several
  values: one measurement each): updates per second per agent;
- with ``--also-unrolled``, the same updates with the ``lax.scan`` unrolled: XLA's CPU
  backend runs convolution gradients inside loops far slower than outside
  (jax-ml/jax#12868), and the training program runs its updates inside a scan;
- with ``--run-map vmap sequential``, several agents batched into one update (vmap) or
  updated one after the other in the same compiled step (``jaxsafe.sweep.sequential_map``,
  as ``--run-map sequential`` trains them); each result also counts the update's
  convolutions and their ``feature_group_count`` in the lowered program (a vmapped
  convolution of agents with their own kernels is a grouped one);
- with ``--cnn-conv xla slices``, both ways of convolving (``auto``, the default, is
  ``slices`` on the CPU and ``xla`` elsewhere: ``jaxsafe.pixel_networks.sliced_conv``);
- the frame-once pixel replay (``--capacity`` transitions, ``--num-envs`` envs, 150-step
  episodes): bytes per transition (computed, and measured from the device's memory
  stats), ``add`` and ``sample`` times inside a compiled ``lax.scan``.

Prints one JSON object.
"""

from __future__ import annotations

import argparse
import importlib.util
import itertools
import json
import os
import re
import sys
import time
import types

import jax
import jax.numpy as jnp
import numpy as np
from bench_utils import device_info, write_json

if importlib.util.find_spec("mujoco") is None:
    # A GPU image without MuJoCo: the agents need only jaxsafe.envs.base, so skip the env
    # registry (jaxsafe/envs/__init__.py imports the MJX tasks).
    import jaxsafe

    _envs = types.ModuleType("jaxsafe.envs")
    _envs.__path__ = [os.path.join(os.path.dirname(jaxsafe.__file__), "envs")]
    sys.modules["jaxsafe.envs"] = _envs

from jaxsafe.algos.hyperparams import pixel_default_hyperparams as default_hyperparams
from jaxsafe.algos.pixel_sac import PixelSACConfig, make_pixel_sac
from jaxsafe.config_checks import RUN_MAPS
from jaxsafe.pixel_networks import CNN_CONVS, resolve_cnn_conv
from jaxsafe.pixel_replay import make_pixel_replay
from jaxsafe.sweep import sequential_map
from jaxsafe.types import Transition

IMAGE = (84, 84, 9)
ROBOT, ACTION = 10, 4


def example(lead=()):
    obs = {"pixels": jnp.zeros(lead + IMAGE, jnp.uint8), "robot": jnp.zeros(lead + (ROBOT,))}
    zeros = jnp.zeros(lead, jnp.float32)
    flags = jnp.zeros(lead, bool)
    return Transition(obs, jnp.zeros(lead + (ACTION,)), zeros, zeros, zeros, flags, flags, obs)


SIZES = {
    "barrier": dict(feature_dim=1024, hidden_dims=(1024, 512, 256), robot_hidden_dims=(64, 128)),
    "reach": dict(feature_dim=128, hidden_dims=(256, 256), robot_hidden_dims=(32, 64)),
}


def config_for(algo: str, cost: str, size: str = "barrier",
               cnn_dtype: str = "float32", cnn_conv: str = "auto") -> PixelSACConfig:
    common = dict(robot_dim=ROBOT, cost_mode=cost, cnn_dtype=cnn_dtype, cnn_conv=cnn_conv,
                  **SIZES[size])
    if algo == "drq":
        return PixelSACConfig.drq(IMAGE, ACTION, **common)
    if algo == "sac_ae":
        return PixelSACConfig.sac_ae(IMAGE, ACTION, **common)
    return PixelSACConfig(IMAGE, ACTION, **common)


def bench_update(algo, cost, batch_size, seeds, steps, size="barrier", cnn_dtype="float32",
                 unroll=False, cnn_conv="auto", run_map="vmap"):
    agent = make_pixel_sac(config_for(algo, cost, size, cnn_dtype, cnn_conv))
    hparams = jax.tree.map(lambda x: jnp.stack([x] * seeds), default_hyperparams())
    keys = jax.random.split(jax.random.PRNGKey(0), seeds)
    state = jax.jit(jax.vmap(agent.init))(keys, hparams)
    rng = np.random.default_rng(0)
    batch = example((seeds, batch_size))
    pixels = jnp.asarray(rng.integers(0, 256, (seeds, batch_size) + IMAGE, dtype=np.uint8))
    batch = batch._replace(obs={**batch.obs, "pixels": pixels},
                           next_obs={**batch.next_obs, "pixels": pixels})

    update = (jax.vmap if run_map == "vmap" else sequential_map)(agent.update)

    def many(state, key):
        def body(state, key):
            state, metrics = update(state, batch, hparams, jax.random.split(key, seeds))
            return state, metrics["loss/critic"]

        return jax.lax.scan(body, state, jax.random.split(key, steps), unroll=unroll)

    run = jax.jit(many, donate_argnums=0)
    start = time.perf_counter()
    lowered = run.lower(state, keys[0])
    compiled = lowered.compile()
    compile_s = time.perf_counter() - start
    structure = conv_structure(lowered.as_text())  # outside the compile time
    state, _ = compiled(state, keys[0])
    jax.block_until_ready(state)
    start = time.perf_counter()
    state, losses = compiled(state, keys[0])
    jax.block_until_ready(losses)
    elapsed = time.perf_counter() - start
    return {"algo": algo, "cost": cost, "size": size, "cnn_dtype": cnn_dtype,
            "cnn_conv": resolve_cnn_conv(cnn_conv), "unrolled": unroll, "run_map": run_map,
            "batch_size": batch_size, "seeds": seeds, "compile_s": compile_s, "updates_per_s_per_seed": steps / elapsed,
            "final_critic_loss": float(losses[-1].mean()), **structure}


def conv_structure(stablehlo: str) -> dict:
    """The convolutions of a lowered program and their group counts (vmapping a
    convolution over agents, each with its own kernels, makes it a grouped one)."""
    convs = re.findall(r"stablehlo\.convolution.*", stablehlo)
    groups = sorted({int(g) for c in convs for g in re.findall(r"feature_group_count = (\d+)", c)})
    return {"convolutions": len(convs), "feature_group_counts": groups,
            "dot_generals": stablehlo.count("stablehlo.dot_general")}


def bench_replay(capacity, num_envs, steps, batch_size):
    one = jax.tree.map(lambda x: x[0], example((1,)))
    replay = make_pixel_replay(capacity, one, num_envs=num_envs, min_episode_length=150)
    device = jax.devices()[0]
    before = (device.memory_stats() or {}).get("bytes_in_use", 0)
    state = jax.jit(replay.init)()
    jax.block_until_ready(state)
    after = (device.memory_stats() or {}).get("bytes_in_use", 0)
    transitions = example((num_envs,))

    def adds(state, _):
        def body(state, i):
            done = (i % 150) == 149
            t = transitions._replace(truncated=jnp.full((num_envs,), done))
            return replay.add(state, t), None

        state, _ = jax.lax.scan(body, state, jnp.arange(steps))
        return state

    def samples(state, key):
        def body(total, key):
            batch = replay.sample(state, key, batch_size)
            return total + jnp.sum(batch.obs["pixels"][:, 0, 0, 0].astype(jnp.int32)), None

        return jax.lax.scan(body, jnp.zeros((), jnp.int32), jax.random.split(key, steps))[0]

    add_many = jax.jit(adds, donate_argnums=0).lower(state, None).compile()
    sample_many = jax.jit(samples).lower(state, jax.random.PRNGKey(0)).compile()
    state = add_many(state, None)
    jax.block_until_ready(state)
    start = time.perf_counter()
    state = add_many(state, None)
    jax.block_until_ready(state)
    add_s = (time.perf_counter() - start) / steps
    jax.block_until_ready(sample_many(state, jax.random.PRNGKey(1)))
    start = time.perf_counter()
    jax.block_until_ready(sample_many(state, jax.random.PRNGKey(2)))
    sample_s = (time.perf_counter() - start) / steps
    return {"capacity": replay.capacity, "num_envs": num_envs, "frame_slots": replay.frame_slots,
            "nbytes": replay.nbytes, "bytes_per_transition": replay.nbytes / replay.capacity,
            "measured_bytes": after - before, "capacity_in_80GB": 80e9 * replay.capacity / replay.nbytes,
            "add_ms": 1e3 * add_s, "sample_ms_batch": 1e3 * sample_s,
            "overflow": bool(state.frame_overflow)}


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--algo", nargs="+", default=["drq"], choices=["sac", "drq", "sac_ae"])
    parser.add_argument("--cost", default="safety_training")
    parser.add_argument("--size", default="barrier", choices=sorted(SIZES))
    parser.add_argument("--cnn-dtype", nargs="+", default=["float32"],
                        choices=["float32", "bfloat16"])
    parser.add_argument("--cnn-conv", nargs="+", default=["auto"], choices=list(CNN_CONVS),
                        help="how the CNN convolves (auto: slices on the CPU, xla elsewhere)")
    parser.add_argument("--batch-size", type=int, default=256)
    parser.add_argument("--seeds", type=int, nargs="+", default=[1],
                        help="agents vmapped in one update (several: one measurement each)")
    parser.add_argument("--run-map", nargs="+", default=["vmap"], choices=list(RUN_MAPS),
                        help="how several agents share an update (as --run-map of training): "
                        "vmap (batched) or sequential (one after the other)")
    parser.add_argument("--steps", type=int, default=50)
    parser.add_argument("--capacity", type=int, default=300_000)
    parser.add_argument("--num-envs", type=int, default=16)
    parser.add_argument("--skip-replay", action="store_true")
    parser.add_argument("--also-unrolled", action="store_true",
                        help="also time the updates with the scan unrolled (no XLA loop)")
    parser.add_argument("--out", default=None, help="also write the JSON here")
    args = parser.parse_args()
    result = {"device": jax.devices()[0].device_kind, "device_info": device_info()}
    if not args.skip_replay:
        result["replay"] = bench_replay(args.capacity, args.num_envs, 300, args.batch_size)
        print(json.dumps(result["replay"]), flush=True)
    settings = itertools.product(
        args.algo, args.cnn_dtype, args.cnn_conv, args.seeds,
        [False, True] if args.also_unrolled else [False], args.run_map,
    )  # fmt: skip
    for algo, dtype, conv, seeds, unroll, run_map in settings:
        if run_map == "sequential" and seeds == 1 and "vmap" in args.run_map:
            continue  # one agent: the same program
        name = f"update_{algo}" + ("" if dtype == "float32" else f"_{dtype}")
        name += "" if conv == "auto" else f"_{conv}"
        name += "" if len(args.seeds) == 1 else f"_seeds{seeds}"
        name += "_unrolled" if unroll else ""
        name += "" if run_map == "vmap" else f"_{run_map}"
        result[name] = bench_update(algo, args.cost, args.batch_size, seeds, args.steps,
                                    args.size, dtype, unroll, conv, run_map)  # fmt: skip
        print(json.dumps(result[name]), flush=True)
    print(json.dumps(result, indent=1))
    if args.out:
        write_json(args.out, result)


if __name__ == "__main__":
    main()
