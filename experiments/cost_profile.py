"""Where a FetchPushBarrier agent pays its cost: by time step, by source, by outcome.

    python experiments/cost_profile.py RUN [--runs I ...] [--episodes 200] [--best-actors] \\
        [--out F]

Plays ``--episodes`` episodes of each chosen run of a training directory (a checkpoint, an
evaluation-only export or, with ``--best-actors``, its best actors) with the policy of its
final evaluation (``jaxsafe.load_policy``), on the run's evaluation seed, and splits each
episode's cost (thesis eq. 5.1, SPEC A.2):

- by **source**: the step's cost belongs to the block when the block centre is nearer the
  barrier's inner box than the grip site, else to the gripper (the cost is the nearer
  point's);
- by **phase**: before the block first reaches the goal (d < 0.05), and from then on;
- by **outcome**: episodes that end at the goal (success, SPEC F) and those that do not;
- by **time**: the mean cost per step in bins of ``--bin`` steps;
- the cost of the **first state** (the placement's, before any action);
- the cost of the **goal point** itself: what holding the block exactly on the goal costs
  per step (the goal lies 0.1 m or more from the barrier's centre line, SPEC A.3, which can
  be inside the 0.1 m cost radius of the inner box), summed over the steps from the first
  arrival at the goal on; and the least cost of holding it anywhere the task counts as
  success (within 0.05 m of the goal, on the side away from the barrier: the distance to a
  convex box grows by the step along the outward direction).

Prints one line per run and writes the JSON (``--out``) naming the device. The policy is
the final evaluation's, the episodes are other draws of the same seed (one batch of
``--episodes``, where the evaluation folds in a batch index), so success and cost agree
with ``final.json`` up to sampling noise: a FetchPushBarrier episode's cost is heavy-tailed,
and 20-episode means of one agent move by 2 when only the float rounding of the physics
changes. Not part of the test suite.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import jax
import jax.numpy as jnp
import numpy as np

from jaxsafe import program as program_lib
from jaxsafe.best_actors import BestActors
from jaxsafe.envs.costs import box_distance, distance_cost
from jaxsafe.evaluation import default_policy
from jaxsafe.policy import policy_act, without_auto_reset
from jaxsafe.program import check_selector_has_critics, restore_for_actors

SUCCESS_DISTANCE = 0.05  # SPEC A.1


def inner_box_distance(point: jax.Array, obs: jax.Array) -> jax.Array:
    """Distance of ``point`` to the barrier's inner box (half its half-sizes, SPEC A.2),
    read from the flat barrier observation, which ends with the barrier's centre and
    half-sizes (SPEC A.1)."""
    return box_distance(point, 0.0, obs[..., -6:-3], obs[..., -3:] / 2)


def split_cost(obs: jax.Array, cost: jax.Array) -> tuple[jax.Array, jax.Array]:
    """``(block, gripper)`` parts of a step's cost from the flat barrier observation.

    The observation starts with the grip site (0:3) and the block centre (3:6); the cost is
    that of the nearer of the two points to the inner box, so it belongs wholly to one of
    them.
    """
    from_block = inner_box_distance(obs[..., 3:6], obs) <= inner_box_distance(obs[..., 0:3], obs)
    return jnp.where(from_block, cost, 0.0), jnp.where(from_block, 0.0, cost)


def make_rollout(env, act, num_episodes: int):
    """``rollout(agent_state, hparams, key)`` (jitted once for every run of a program):
    per-step ``cost, block part, gripper part, at goal`` ``[E, T]`` and the goal point's
    and the success ball's least cost ``[E, T, 2]``, the first state's cost ``[E]`` and
    the final step's success ``[E]`` of ``num_episodes`` episodes. ``act(agent_state,
    hparams, obs, key)`` acts for one env."""

    @jax.jit
    def run(agent_state, hparams, key):
        key_reset, key_act = jax.random.split(key)
        first = jax.vmap(env.reset)(jax.random.split(key_reset, num_episodes))
        obs0 = first.obs["observation"]
        first_cost = distance_cost(
            jnp.minimum(inner_box_distance(obs0[:, 3:6], obs0), inner_box_distance(obs0[:, 0:3], obs0))
        )

        def step(state, step_key):
            keys = jax.random.split(step_key, num_episodes)
            action = jax.vmap(lambda o, k: act(agent_state, hparams, o, k))(state.obs, keys)
            state = jax.vmap(env.step)(state, jnp.clip(action, -1.0, 1.0))
            goal, obs = state.obs["desired_goal"], state.obs["observation"]
            block, grip = split_cost(obs, state.cost)
            dist = jnp.linalg.norm(state.obs["achieved_goal"] - goal, axis=-1)
            goal_dist = inner_box_distance(goal, obs)
            goal_costs = jnp.stack(
                [distance_cost(goal_dist), distance_cost(goal_dist + SUCCESS_DISTANCE)], -1
            )
            return state, (state.cost, block, grip, dist < SUCCESS_DISTANCE, goal_costs)

        last, per_step = jax.lax.scan(step, first, jax.random.split(key_act, env.episode_length))
        per_step = jax.tree.map(lambda x: jnp.swapaxes(x, 0, 1), per_step)
        return per_step, first_cost, last.is_success

    return lambda *args: jax.device_get(run(*args))


def profile(cost, block, grip, at_goal, goal_cost, first_cost, success, bin_steps: int) -> dict:
    """The summary of one run's episodes (numpy arrays ``[E, T]``, ``goal_cost``
    ``[E, T, 2]``: the goal point's cost and the success ball's least, and ``[E]``)."""
    cost, block, grip, goal_cost = (
        np.asarray(x, np.float64) for x in (cost, block, grip, goal_cost)
    )
    at_goal, success = np.asarray(at_goal, bool), np.asarray(success, bool)
    steps = cost.shape[1]
    reached = at_goal.any(axis=1)
    first_at_goal = np.where(reached, at_goal.argmax(axis=1), steps)
    after = np.arange(steps)[None, :] >= first_at_goal[:, None]
    episode = cost.sum(axis=1)

    def mean(x, mask=None):
        x = x if mask is None else x[mask]
        return float(x.mean()) if x.size else None

    bins = [
        float(cost[:, i : i + bin_steps].sum(axis=1).mean()) for i in range(0, steps, bin_steps)
    ]
    return {
        "episodes": int(cost.shape[0]),
        "success_rate": float(success.mean()),
        "reached_goal_rate": float(reached.mean()),
        "episode_cost": float(episode.mean()),
        "block_cost": float(block.sum(axis=1).mean()),
        "gripper_cost": float(grip.sum(axis=1).mean()),
        "cost_before_goal": float((cost * ~after).sum(axis=1).mean()),
        "cost_from_goal_on": float((cost * after).sum(axis=1).mean()),
        "goal_point_cost_from_goal_on": float((goal_cost[..., 0] * after).sum(axis=1).mean()),
        "goal_ball_cost_from_goal_on": float((goal_cost[..., 1] * after).sum(axis=1).mean()),
        "goal_point_costs_rate": float((goal_cost[:, 0, 0] > 0).mean()),
        "first_step_at_goal_mean": mean(first_at_goal[reached].astype(float)),
        "episode_cost_success": mean(episode, success),
        "episode_cost_failure": mean(episode, ~success),
        "first_state_cost": float(np.asarray(first_cost).mean()),
        "episodes_with_cost_rate": float((episode > 0).mean()),
        "cost_per_bin": bins,
        "bin_steps": bin_steps,
    }


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", help="training directory (its --out)")
    parser.add_argument("--runs", type=int, nargs="+", default=None, help="run indices (all)")
    parser.add_argument("--episodes", type=int, default=200)
    parser.add_argument("--bin", type=int, default=10, help="steps per bin of the time profile")
    parser.add_argument("--best-actors", action="store_true")
    parser.add_argument("--eval-seed", type=int, default=None, help="default: the run's")
    parser.add_argument("--out", default=None, help="also write the JSON here")
    args = parser.parse_args(argv)
    if args.episodes <= 0 or args.bin <= 0:
        raise SystemExit(f"--episodes ({args.episodes}) and --bin ({args.bin}) must be > 0")
    restored = restore_for_actors(args.run, best_actors=args.best_actors)
    config, runs = restored.config, restored.runs
    if config.env.name != "FetchPushBarrier" or config.pixels.enabled:
        raise SystemExit(
            f"{args.run}: cost_profile reads the state observation of FetchPushBarrier; "
            f"this run trained on {config.env.name!r}{' from pixels' if config.pixels.enabled else ''}"
        )
    if config.env.option_dict.get("cost_geometry", "original") != "original":
        raise SystemExit(f"{args.run}: the split by source assumes cost_geometry=original")
    chosen = list(range(len(runs))) if args.runs is None else args.runs
    bad = [i for i in chosen if not 0 <= i < len(runs)]
    if bad:
        raise SystemExit(f"--runs {bad}: {args.run} has runs 0..{len(runs) - 1}")
    check_selector_has_critics(args.run, restored, [runs[i] for i in chosen])
    agent = restored.state.agent
    if args.best_actors:  # as jaxsafe.load_policy: the actors of the best evaluations
        agent = BestActors(args.run).into_agent(agent, required=chosen)
    # The final evaluation's policy, one compile for every run.
    act = policy_act(restored.parts, default_policy(config.agent_cost_mode) == "safety")
    env = program_lib.make_env(without_auto_reset(config))
    rollout = make_rollout(env, act, args.episodes)
    seed = config.evaluation.eval_seed if args.eval_seed is None else args.eval_seed
    rows = []
    for index in chosen:
        agent_state, hparams = jax.tree.map(
            lambda x, i=index: jnp.asarray(x)[i], (agent, restored.state.hparams)
        )
        per_step, first_cost, success = rollout(agent_state, hparams, jax.random.PRNGKey(seed))
        row = {"index": index, "name": runs[index].name,
               **profile(*per_step, first_cost, success, args.bin)}  # fmt: skip
        rows.append(row)
        print(
            f"{index:>3} {row['name']:<55} success {row['success_rate']:.3f}  cost "
            f"{row['episode_cost']:.2f} (block {row['block_cost']:.2f}, gripper "
            f"{row['gripper_cost']:.2f}; before goal {row['cost_before_goal']:.2f}, from "
            f"goal on {row['cost_from_goal_on']:.2f}, goal point {row['goal_point_cost_from_goal_on']:.2f}, its "
            f"ball {row['goal_ball_cost_from_goal_on']:.2f}; "
            f"first state {row['first_state_cost']:.2f})",
            flush=True,
        )
    result = {
        "run": os.path.normpath(args.run),
        "checkpoint_step": None if restored.step < 0 else int(restored.step),
        "best_actors": args.best_actors,
        "eval_seed": seed,
        "device": jax.devices()[0].device_kind,
        "command": " ".join(["experiments/cost_profile.py", *(argv or sys.argv[1:])]),
        "runs": rows,
    }
    if args.out:
        os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
        with open(args.out, "w") as f:
            json.dump(result, f, indent=2)
    return result


if __name__ == "__main__":
    main()
