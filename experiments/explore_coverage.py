"""How far do the agents get the object? Coverage of the replay's achieved goals.

A discovery diagnostic for the push tasks (``--explore-goals``, ``--init-policy``):
trains a ``python -m jaxsafe.train`` configuration for a wall-clock budget and, after
every ``--every`` chunks, measures on each run's replay buffer (not on evaluation
episodes):

* ``moved``: the share of stored steps whose object is more than 5 cm from where its
  episode started;
* ``cells``: how many 2 cm x 2 cm cells of the table the stored object positions
  occupy (relative to the barrier's centre on FetchPushBarrier, absolute otherwise);
* ``far_side`` (FetchPushBarrier): the share of stored steps whose object is on the
  other side of the barrier (in y) than where its episode started, i.e. has been
  taken round it (the task's goal always lies on that other side).

Episode starts are found through ``episode_step`` (the replay must store it: ``--her``
or ``--n-step``), only while the buffer has not wrapped. Example (2-core CPU)::

    python experiments/explore_coverage.py --seconds 1500 --every 4 \\
        --out benchmarks/results/explore_coverage_cpu/frontier.json -- \\
        --env FetchPushBarrier --env-options reward_type=sparse --her future \\
        --explore-goals frontier --num-envs 32 --seed 211755
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import jax
import numpy as np

from jaxsafe import program as program_lib
from jaxsafe import train
from jaxsafe.her import GOAL_DIM

CELL = 0.02
MOVED = 0.05


def coverage(replay_state, num_envs: int, barrier_slice: slice | None) -> dict:
    """The coverage figures of one run's replay (host arrays)."""
    size = int(replay_state.size)
    data = replay_state.data
    capacity = np.asarray(data.episode_step).shape[0]
    steps = np.asarray(data.episode_step)[:size]
    obs = np.asarray(data.obs)[:size]
    achieved = np.asarray(data.next_obs)[:size, -2 * GOAL_DIM : -GOAL_DIM]
    start = np.arange(size) - steps * num_envs
    if size >= capacity or (start < 0).any():
        raise ValueError("the buffer has wrapped: episode starts are lost (raise the capacity)")
    origin = obs[start, -2 * GOAL_DIM : -GOAL_DIM]  # achieved goal at the episode's step 0
    out = {"stored": size, "moved": float(np.mean(np.linalg.norm(achieved - origin, axis=-1) > MOVED))}
    if barrier_slice is not None:
        barrier = obs[:, barrier_slice]
        rel = achieved[:, :2] - barrier[:, :2]
        start_side = np.sign(origin[:, 1] - barrier[:, 1])
        out["far_side"] = float(np.mean(np.sign(rel[:, 1]) != start_side))
    else:
        rel = achieved[:, :2]
    out["cells"] = int(len({tuple(c) for c in np.floor(rel / CELL).astype(int)}))
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seconds", type=float, required=True, help="training wall-clock budget")
    parser.add_argument("--every", type=int, default=4, help="chunks between measurements")
    parser.add_argument("--out", required=True, help="JSON file to write")
    parser.add_argument("train_args", nargs="*", help="after --: flags of jaxsafe.train")
    args = parser.parse_args(argv)
    if os.path.exists(args.out):
        raise SystemExit(f"{args.out} exists; choose another --out (nothing is overwritten)")
    config = train.parse_args([*args.train_args, "--out", "unused"]).config
    if not config.replay.episode_replay:
        raise SystemExit("the replay must store episode steps: pass --her or --n-step > 1")
    program = program_lib.build(config)
    env = program.env
    observation = env.observation_shapes["observation"][0]
    barrier_slice = slice(observation - 6, observation - 3) if env.name == "FetchPushBarrier" else None
    state = program.sweep.init(program.keys, program.hparams)
    rows, start, chunk = [], time.perf_counter(), 0
    while time.perf_counter() - start < args.seconds:
        state, metrics = program.sweep.train_chunk(state)
        chunk += 1
        if chunk % args.every:
            continue
        replay = jax.device_get(state.replay)
        runs = [
            coverage(jax.tree.map(lambda x, i=i: x[i], replay), config.env.num_envs, barrier_slice)
            for i in range(len(program.runs))
        ]
        row = {
            "env_steps": int(np.asarray(state.env_steps.value()).max()),
            "seconds": round(time.perf_counter() - start, 1),
            "train/success_rate": np.asarray(metrics["train/success_rate"]).tolist(),
            "runs": runs,
        }
        rows.append(row)
        print(json.dumps(row), flush=True)
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out, "w") as f:
        json.dump(
            {"command": sys.argv, "device": jax.devices()[0].device_kind, "rows": rows}, f, indent=1
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
