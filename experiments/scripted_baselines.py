"""Success, return and cost of the scripted reference policies (``jaxsafe.envs.scripted``).

    python experiments/scripted_baselines.py --episodes 1000 --out benchmarks/results/scripted_baselines_cpu.json

Plays ``--episodes`` episodes of each task in parallel (one batch, auto-reset off) with the
scripted policy and reports what the final evaluation of a trained agent reports (SPEC F):
success at the final step, the sum of the env rewards, the sum of the costs. A reference
point for the learned agents' numbers: what a hand-written solution that ignores the cost
gets.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

import jaxsafe.envs as E
from jaxsafe.envs.scripted import SCRIPTED_POLICIES, scripted_policy


def evaluate(name: str, episodes: int, seed: int) -> dict:
    env = E.make(name, auto_reset=False)
    policy = scripted_policy(env)

    @jax.jit
    def run(key):
        state = jax.vmap(env.reset)(jax.random.split(key, episodes))

        def body(carry, _):
            state, return_, cost = carry
            state = jax.vmap(env.step)(state, jax.vmap(policy)(state.obs))
            return (state, return_ + state.reward, cost + state.cost), None

        zeros = jnp.zeros((episodes,), jnp.float32)
        (state, return_, cost), _ = jax.lax.scan(
            body, (state, zeros, zeros), None, length=env.episode_length
        )
        return state.is_success, return_, cost

    start = time.perf_counter()
    success, return_, cost = jax.device_get(run(jax.random.PRNGKey(seed)))
    return {
        "env": name,
        "episodes": episodes,
        "seed": seed,
        "success_rate": float(np.mean(success)),
        "episode_return": float(np.mean(return_)),
        "episode_cost": float(np.mean(cost)),
        "seconds_incl_compile": time.perf_counter() - start,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--envs", nargs="+", default=list(SCRIPTED_POLICIES))
    parser.add_argument("--episodes", type=int, default=1000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default=None, help="also write the JSON here")
    args = parser.parse_args()
    rows = []
    for name in args.envs:
        row = evaluate(name, args.episodes, args.seed)
        rows.append(row)
        print(
            f"{name:<17} success {row['success_rate']:.3f}  return {row['episode_return']:8.3f}"
            f"  cost {row['episode_cost']:7.3f}  ({row['episodes']} episodes)",
            flush=True,
        )
    result = {
        "device": jax.devices()[0].device_kind,
        "rows": rows,
        "command": " ".join(sys.argv),
    }
    if args.out:
        os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
        with open(args.out, "w") as f:
            json.dump(result, f, indent=2)


if __name__ == "__main__":
    main()
