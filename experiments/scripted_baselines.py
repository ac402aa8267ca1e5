"""Success, return and cost of the scripted reference policies (``jaxsafe.envs.scripted``).

    python experiments/scripted_baselines.py --episodes 1000 --out benchmarks/results/scripted_baselines_cpu.json

Runs the final evaluation of a trained agent (``jaxsafe.evaluation.make_evaluate``, SPEC F)
with the scripted policy acting: ``--episodes`` episodes of each task, ``--num-envs`` at a
time; success at the final step, the sum of the env rewards, the sum of the costs. A reference
point for the learned agents' numbers: what a hand-written solution that ignores the cost
gets. ``--policy still`` acts with zero actions instead (the gripper holds its place, the
block is not touched): the cost an agent pays for doing nothing, from the placements alone.

    python experiments/scripted_baselines.py --policy still --envs FetchPushBarrier --seed 837355 --out benchmarks/results/still_policy_barrier_cpu.json
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections.abc import Callable
from typing import NamedTuple

import jax

import jaxsafe.envs as E
from jaxsafe.envs.scripted import SCRIPTED_POLICIES, scripted_policy
from jaxsafe.evaluation import make_evaluate


class ScriptedAgent(NamedTuple):
    """The ``act``/``eval_act`` interface of :func:`jaxsafe.evaluation.make_evaluate`
    around a scripted policy (no state, no randomness)."""

    policy: Callable

    def act(self, agent_state, obs, key, deterministic):
        return self.policy(obs)

    def eval_act(self, agent_state, obs, key, hparams):
        return self.policy(obs)


def still_policy(obs: dict[str, jax.Array]) -> jax.Array:
    """Zero actions: the gripper holds its place and stays open."""
    return jax.numpy.zeros(obs["observation"].shape[:-1] + (4,))


POLICIES = ("scripted", "still")


def evaluate(name: str, episodes: int, num_envs: int, seed: int, policy: str = "scripted") -> dict:
    """The final evaluation of a trained agent (SPEC F), with the scripted policy acting."""
    env = E.make(name)
    act = scripted_policy(env) if policy == "scripted" else still_policy
    run = jax.jit(
        make_evaluate(
            env,
            ScriptedAgent(act),
            num_episodes=episodes,
            num_envs=num_envs,
            observation_fn=lambda obs: obs,
        )
    )
    start = time.perf_counter()
    metrics = jax.device_get(run(None, None, jax.random.PRNGKey(seed)))
    return {
        "env": name,
        "policy": policy,
        "episodes": episodes,
        "seed": seed,
        "success_rate": float(metrics["eval/success_rate"]),
        "episode_return": float(metrics["eval/episode_return"]),
        "episode_cost": float(metrics["eval/episode_cost"]),
        "seconds_incl_compile": time.perf_counter() - start,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--envs", nargs="+", default=list(SCRIPTED_POLICIES))
    parser.add_argument("--episodes", type=int, default=1000)
    parser.add_argument("--num-envs", type=int, default=1000, help="episodes in parallel")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--policy", choices=POLICIES, default="scripted",
                        help="scripted: the task's hand-written policy; still: zero actions")
    parser.add_argument("--out", default=None, help="also write the JSON here")
    args = parser.parse_args()
    rows = []
    for name in args.envs:
        row = evaluate(name, args.episodes, args.num_envs, args.seed, args.policy)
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
